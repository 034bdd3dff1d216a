"""The lean generation path: the same ids as ``backbone.generate``, only allowed ids, any LM head."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from catok import CATokTokenizer
from catok.baselines import make_tokenizer
from catok.normalize import QuantileNormalizer
from catok.policy.config import BACKBONES
from catok.policy.generation import action_head
from catok.policy.model import VLAPolicy
from catok.presets import get_preset

H, D = 20, 4
INSTRUCTIONS = ["reach the goal", "push the puck to the goal", "open the drawer", "pick up the block"]


@pytest.fixture(scope="module")
def chunks():
    """Smooth random chunks (N, H, D): sines of random frequency and phase, a little noise."""
    rng = np.random.default_rng(0)
    t = np.linspace(0, 1, H)[None, :, None]
    freq, phase = rng.uniform(0.5, 2, (300, 1, D)), rng.uniform(0, 1, (300, 1, D))
    return (np.sin(2 * np.pi * (t * freq + phase)) + 0.05 * rng.normal(size=(300, H, D))).astype(np.float32)


@pytest.fixture(scope="module")
def tokenizers(chunks):
    torch.set_num_threads(1)
    torch.manual_seed(0)
    catok = CATokTokenizer(get_preset("tiny").model, QuantileNormalizer.fit(chunks))  # untrained, K=8
    return {
        "bin": make_tokenizer("bin", H, D).fit(chunks),
        "catok": catok,
        "fast": make_tokenizer("fast", H, D, vocab_size=256).fit(chunks),
    }


def _states(n: int = len(INSTRUCTIONS), seed: int = 1) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(n, 39)).astype(np.float32)


def _policy(tok, backbone="llama-test", seed: int = 0) -> VLAPolicy:
    return VLAPolicy.build(backbone, tok, seed=seed)


def _both(pol: VLAPolicy, **kw) -> tuple[torch.Tensor, torch.Tensor]:
    lean = pol.generate_ids(INSTRUCTIONS, _states(), lean=True, **kw)
    ref = pol.generate_ids(INSTRUCTIONS, _states(), lean=False, **kw)
    return lean, ref


def _with_bias(pol: VLAPolicy, bias: dict[int, float]) -> None:
    """Give the LM head a bias (zeros but for ``bias``), keeping its weight."""
    head = pol.model.backbone.lm_head
    new = nn.Linear(head.in_features, head.out_features, bias=True)
    with torch.no_grad():
        new.weight.copy_(head.weight)
        new.bias.zero_()
        for i, v in bias.items():
            new.bias[i] = v
    pol.model.backbone.lm_head = new


def _check_allowed(pol: VLAPolicy, ids: torch.Tensor) -> None:
    c = pol.config
    action = (ids >= c.action_offset) & (ids < c.action_offset + c.action_vocab_size)
    if c.fixed_length:
        assert action.all()
        return
    assert action[:, 0].all()  # never EOS first
    for row, ok in zip(ids, action, strict=True):
        eos = torch.nonzero(row == c.eos_id)
        end = int(eos[0]) if len(eos) else len(row)
        assert ok[:end].all() and (row[end + 1 :] == c.pad_id).all()


@pytest.mark.parametrize("name", ["bin", "catok"])
def test_fixed_length_same_ids_as_generate(tokenizers, name):
    pol = _policy(tokenizers[name])
    lean, ref = _both(pol)
    assert lean.shape == (len(INSTRUCTIONS), pol.config.num_action_tokens)
    assert torch.equal(lean, ref)
    assert len({tuple(r.tolist()) for r in lean}) > 1  # the prefixes differ, and so do the ids
    if name == "catok":  # anytime decoding: the first k ids
        lean_k, ref_k = _both(pol, prefix_tokens=5)
        assert lean_k.shape == (len(INSTRUCTIONS), 5) and torch.equal(lean_k, ref_k)
        assert torch.equal(lean_k, lean[:, :5])


def test_variable_length_same_ids_as_generate_with_eos(tokenizers):
    pol = _policy(tokenizers["fast"])
    c = pol.config
    lean, ref = _both(pol)
    assert torch.equal(lean, ref)
    # Make EOS win wherever the most frequent action id would: rows then stop at different steps.
    body = lean[:, 1:]
    common = int(torch.mode(body[body < c.eos_id]).values)
    with torch.no_grad():
        pol.model.backbone.lm_head.weight[c.eos_id] = pol.model.backbone.lm_head.weight[common]
    _with_bias(pol, {c.eos_id: 1e-2})
    lean, ref = _both(pol)
    assert torch.equal(lean, ref)
    ends = [int(torch.nonzero(r == c.eos_id)[0]) for r in lean if (r == c.eos_id).any()]
    assert len(ends) >= 2 and len(set(ends)) >= 2, ends  # EOS at different steps, then PAD
    assert lean.shape[1] < c.max_new_tokens or len(ends) < len(INSTRUCTIONS)
    _check_allowed(pol, lean)
    out = pol.generate_actions(INSTRUCTIONS, _states())
    assert out.new_tokens == lean.shape[1] and out.prefill_s > 0 and out.per_token_s > 0
    assert out.prefill_s + out.new_tokens * out.per_token_s == pytest.approx(out.generate_s, rel=1e-6)


@pytest.mark.parametrize("tied", [False, True])
def test_tied_or_untied_head_bias_and_padded_rows(tokenizers, tied):
    spec = {**BACKBONES["llama-test"], "tie_word_embeddings": tied}
    pol = _policy(tokenizers["bin"], backbone=spec)
    c, lm = pol.config, pol.model.backbone
    assert (lm.lm_head.weight is lm.get_input_embeddings().weight) == tied
    lm.resize_token_embeddings(c.lm_vocab_size + 13)  # rows past the id layout, as some checkpoints have
    assert (lm.lm_head.weight is lm.get_input_embeddings().weight) == tied
    with torch.no_grad():  # tempt the model with the padded rows, PAD and a text id
        lm.lm_head.weight[c.lm_vocab_size :] = 3 * lm.lm_head.weight[c.action_offset]
    lean, ref = _both(pol)
    assert torch.equal(lean, ref)
    _check_allowed(pol, lean)
    if not tied:
        _with_bias(pol, {c.lm_vocab_size + 1: 50.0, c.pad_id: 50.0, 3: 50.0, c.action_offset + 7: 0.05})
        head = action_head(pol.model.backbone, c)
        assert head.bias is not None and float(head.bias[7].detach()) == pytest.approx(0.05)
        lean, ref = _both(pol)
        assert torch.equal(lean, ref)
        _check_allowed(pol, lean)
    # The head rows are views: a weight change (training) is seen by the next call.
    with torch.no_grad():
        lm.get_input_embeddings().weight.mul_(1.5)
        lm.lm_head.weight[c.action_offset + 2] += 0.5
    lean, ref = _both(pol)
    assert torch.equal(lean, ref)


@pytest.mark.parametrize("name", ["catok", "fast"])
def test_never_an_id_outside_the_allowed_set(tokenizers, name):
    pol = _policy(tokenizers[name])
    c = pol.config
    tempt = {0: 80.0, 5: 80.0, c.pad_id: 90.0}
    if c.fixed_length:
        tempt[c.eos_id] = 90.0  # EOS is not allowed for fixed length
    _with_bias(pol, tempt)
    greedy = pol.generate_ids(INSTRUCTIONS, _states())
    _check_allowed(pol, greedy)
    a = pol.generate_ids(INSTRUCTIONS, _states(), do_sample=True, temperature=5.0, seed=3)
    b = pol.generate_ids(INSTRUCTIONS, _states(), do_sample=True, temperature=5.0, seed=3)
    assert torch.equal(a, b)  # seeded
    _check_allowed(pol, a)
    if c.fixed_length:
        assert a.shape == (len(INSTRUCTIONS), c.num_action_tokens) and not torch.equal(a, greedy)
    with pytest.raises(ValueError, match="temperature must be positive"):
        pol.generate_ids(INSTRUCTIONS[:1], _states(1), do_sample=True, temperature=0.0)


def test_switch_and_latency_breakdown(tokenizers):
    pol = _policy(tokenizers["catok"])
    default = pol.generate_actions(INSTRUCTIONS[:1], _states(1))
    pol.lean_generation = False
    ref = pol.generate_actions(INSTRUCTIONS[:1], _states(1))
    np.testing.assert_array_equal(default.tokens, ref.tokens)
    np.testing.assert_array_equal(default.actions, ref.actions)
    for out in (default, ref):
        assert out.new_tokens == pol.config.num_action_tokens
        assert 0 < out.prefill_s < out.generate_s and out.per_token_s > 0 and out.decode_s >= 0


TINY = {
    "hidden_size": 32,
    "num_hidden_layers": 2,
    "num_attention_heads": 2,
    "num_key_value_heads": 1,
    "intermediate_size": 64,
    "max_position_embeddings": 512,
}
OTHER_BACKBONES = {
    "qwen2-tied": {"model_type": "qwen2", **TINY, "tie_word_embeddings": True},
    # sliding-window layers in the cache, and logits soft-capped after the head
    "gemma2-softcap": {
        "model_type": "gemma2",
        **TINY,
        "head_dim": 16,
        "sliding_window": 8,
        "final_logit_softcapping": 0.5,
    },
}


@pytest.mark.parametrize("backbone", list(OTHER_BACKBONES))
def test_other_backbones_same_ids_and_logits(tokenizers, backbone):
    pol = _policy(tokenizers["fast"], backbone=OTHER_BACKBONES[backbone])
    c, lm = pol.config, pol.model.backbone
    lean, ref = _both(pol)
    assert torch.equal(lean, ref)
    # the restricted logits are the full model's logits of the allowed ids (what sampling draws from)
    with torch.inference_mode():
        embeds = pol.model.embed_prefix(
            pol.encode_instructions(INSTRUCTIONS), torch.from_numpy(_states()), pol.suffix_ids
        )
        full = lm(inputs_embeds=embeds).logits[:, -1, c.action_offset : c.eos_id + 1].float()
        hidden = lm.base_model(inputs_embeds=embeds).last_hidden_state[:, -1]
        restricted = action_head(lm, c).logits(hidden, c.action_vocab_size + 1)
    torch.testing.assert_close(restricted, full, rtol=1e-5, atol=1e-6)
    if backbone == "gemma2-softcap":
        assert float(full.abs().max()) <= 0.5  # the soft-capping was applied


def test_latency_breakdown_in_measurements_and_markdown(tokenizers):
    from catok.policy.latency import interleaved_latency
    from catok.policy.report import format_results
    from catok.policy.rollout import Sample, format_eval, measure_latency

    pol = _policy(tokenizers["fast"])
    samples = [Sample(t, s) for t, s in zip(INSTRUCTIONS[:2], _states(2), strict=True)]
    inter = interleaved_latency({"fast": pol, "fast-ref": pol}, samples, lean={"fast-ref": False})
    assert inter["fast"]["generation"] == "lean" and inter["fast-ref"]["generation"] == "generate()"
    for v in inter.values():
        assert 0 < v["prefill"] < v["generate"] and v["per_token"] > 0 and v["decode"] > 0
    lat = measure_latency(pol, samples, warmup=1)
    assert {"prefill", "per_token", "generate", "decode", "total"} <= set(lat) and lat["prefill"] > 0
    assert "per token" in format_eval(
        {
            "success": {
                "mean": 0.0,
                "ci95": [0.0, 1.0],
                "successes": 0,
                "episodes": 1,
                "per_task": {"t": 0.0},
            },
            "episode_steps": {"t": 1.0},
            "robustness": {
                "undecodable": 0,
                "chunks": 1,
                "undecodable_fraction": 0.0,
                "nonfinite_chunks": 0,
                "nonfinite_actions_replaced": 0,
                "fallback": "-",
            },
            "latency_ms": lat,
        }
    )
    final = {
        "success": {"mean": 0.5, "ci95": [0.0, 1.0], "per_task": {"reach-v3": 0.5}},
        "robustness": {"undecodable": 0, "chunks": 1},
        "latency_ms": lat,
    }
    results = {
        "setup": {
            "data": "d",
            "tasks": ["reach-v3"],
            "backbone": "llama-test",
            "horizon": H,
            "n_execute": 10,
            "train": {"steps": 1, "batch_size": 1, "seed": 0},
            "eval_steps": [1],
            "episodes_per_task_curve": 1,
            "episodes_per_task_final": 1,
        },
        "tokenizers": {
            "fast": {
                "name": "fast",
                "tokens_per_chunk_train": 9.0,
                "train_seconds": 1.0,
                "final_loss": 1.0,
                "curve": [{"step": 1, "success": 0.5}],
                "final": final,
            }
        },
        "latency_interleaved": inter,
    }
    md = format_results(results)
    assert md.count("| prefill | per token |") == 2
    assert f"| fast-ref | {inter['fast-ref']['tokens_per_chunk']:.1f} |" in md
