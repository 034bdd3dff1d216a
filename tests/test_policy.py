"""VLA policies: id mapping, constrained generation, frozen tokenizer, train + resume, folders, rollouts."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import torch
from torch import nn

from catok.baselines import make_tokenizer
from catok.baselines.oat import OATConfig, OATTrainConfig
from catok.policy import add_policy_parser
from catok.policy import rollout as rollout_mod
from catok.policy.model import ActionRangeProcessor, VLAPolicy, tokenizer_modules
from catok.policy.rollout import ChunkGuard, evaluate_policy, run_episodes, safe_action, wilson_interval
from catok.policy.train import PolicyTrainConfig, build_training_set, train_policy, training_chunks
from catok.presets import get_preset

H, D = 20, 4
NAMES = ("bin", "fast", "oat", "catok")


@pytest.fixture(scope="module")
def data(mt10):
    return mt10


@pytest.fixture(scope="module")
def chunks(data):
    return training_chunks(data, H).chunks()


@pytest.fixture(scope="module")
def tokenizers(chunks):
    """Every tokenizer, fitted briefly (BIN/FAST fully; OAT/CATok tiny configs, a few steps)."""
    torch.set_num_threads(1)
    tiny = get_preset("tiny")
    sub = chunks[::7]
    return {
        "bin": make_tokenizer("bin", H, D).fit(chunks),
        "fast": make_tokenizer("fast", H, D).fit(chunks),
        "oat": make_tokenizer(
            "oat",
            H,
            D,
            config=OATConfig(width=32, encoder_depth=1, decoder_depth=1, num_heads=2, num_tokens=8),
            train_config=OATTrainConfig(batch_size=32, warmup_steps=2),
        ).fit(sub, steps=5),
        "catok": make_tokenizer("catok", H, D, model_config=tiny.model, train_config=tiny.train).fit(
            sub, steps=5
        ),
    }


def make_policy(tok, data, seed: int = 0) -> VLAPolicy:
    obs = np.asarray(data.observations, np.float32)
    return VLAPolicy.build("llama-test", tok, state_mean=obs.mean(0), state_std=obs.std(0), seed=seed)


@pytest.fixture(scope="module")
def policies(tokenizers, data):
    return {name: make_policy(tok, data) for name, tok in tokenizers.items()}


def _obs(data, n):
    return np.asarray(data.observations[:n], np.float32)


# ---- id mapping ----------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_id_mapping_round_trip(name, tokenizers, policies, chunks):
    tok, pol = tokenizers[name], policies[name]
    c = pol.config
    tokens = tok.encode(chunks[:64])
    lm = pol.to_lm_ids(tokens)
    body = lm[(lm != c.pad_id) & (lm != c.eos_id)]
    assert ((body >= c.action_offset) & (body < c.action_offset + c.action_vocab_size)).all()
    assert (body >= c.text_vocab_size).all()  # never collides with text ids
    back, ok = pol.from_lm_ids(lm)
    assert ok.all()
    if tok.fixed_length:
        np.testing.assert_array_equal(back, tokens)
        assert lm.shape == (64, tok.num_tokens)
    else:
        assert all(np.array_equal(a, b) for a, b in zip(back, tokens, strict=True))
        assert (lm == c.eos_id).sum(1).eq(1).all()  # exactly one EOS per row
    np.testing.assert_array_equal(tok.decode(back), tok.decode(tokens))


def test_id_mapping_rejects_out_of_range(policies):
    pol = policies["bin"]
    with pytest.raises(ValueError, match="action ids must lie in"):
        pol.to_lm_ids(np.full((1, pol.config.num_action_tokens), pol.config.action_vocab_size))


# ---- constrained generation -------------------------------------------------------------------
def _bias_head(pol: VLAPolicy, boost: dict[int, float]) -> None:
    """Replace lm_head by one with a bias that strongly prefers the given ids (to test the constraints)."""
    head = pol.model.backbone.lm_head
    new = nn.Linear(head.in_features, head.out_features, bias=True)
    with torch.no_grad():
        new.weight.copy_(head.weight)
        new.bias.zero_()
        for i, v in boost.items():
            new.bias[i] = v
    pol.model.backbone.lm_head = new


@pytest.mark.parametrize("name", NAMES)
def test_constrained_generation_only_action_ids(name, tokenizers, data):
    pol = make_policy(tokenizers[name], data)
    c = pol.config
    # Tempt the model with text ids, EOS and PAD: the constraint must still hold.
    _bias_head(pol, {0: 50.0, 5: 50.0, c.pad_id: 60.0, **({} if not c.fixed_length else {c.eos_id: 60.0})})
    ids = pol.generate_ids(["reach the goal position"] * 3, _obs(data, 3))
    if c.fixed_length:
        assert ids.shape == (3, c.num_action_tokens)  # exactly K tokens
        assert ((ids >= c.action_offset) & (ids < c.action_offset + c.action_vocab_size)).all()
        out = pol.generate_actions(["reach the goal position"] * 3, _obs(data, 3))
        assert out.actions.shape == (3, H, D) and out.valid.all()
    else:
        assert ids.shape[1] <= c.max_new_tokens
        for row in ids:
            eos = torch.nonzero(row == c.eos_id)
            end = int(eos[0]) if len(eos) else len(row)
            assert (
                (row[:end] >= c.action_offset) & (row[:end] < c.action_offset + c.action_vocab_size)
            ).all()
            assert (row[end + 1 :] == c.pad_id).all()


def test_fast_generation_is_eos_terminated(tokenizers, data):
    pol = make_policy(tokenizers["fast"], data)
    c = pol.config
    _bias_head(pol, {c.eos_id: 100.0})
    ids = pol.generate_ids(["push the puck to the goal"] * 2, _obs(data, 2))
    assert ids.shape == (2, 2)  # min_new_tokens=1, then EOS stops generation
    assert (ids[:, 1] == c.eos_id).all() and (ids[:, 0] >= c.action_offset).all()
    out = pol.generate_actions(["push the puck to the goal"] * 2, _obs(data, 2))
    assert not out.valid.any()  # one coefficient is not H x D: undecodable (strict)
    assert np.isfinite(out.actions).all()


def test_processor_masks_outside_range(policies):
    c = policies["fast"].config
    scores = torch.zeros(2, c.lm_vocab_size)
    masked = ActionRangeProcessor(c)(torch.zeros(2, 0, dtype=torch.long), scores)
    finite = torch.isfinite(masked[0])
    assert finite[c.action_offset : c.action_offset + c.action_vocab_size].all() and finite[c.eos_id]
    assert finite.sum() == c.action_vocab_size + 1


# ---- frozen tokenizer, training, resume ----------------------------------------------------------
@pytest.mark.parametrize("name", ["catok", "oat"])
def test_tokenizer_frozen_no_gradient(name, tokenizers, data, tmp_path):
    tok = tokenizers[name]
    pol = make_policy(tok, data)
    params = [p for m in tokenizer_modules(tok) for p in m.parameters()]
    assert params, "the learned tokenizer must expose its modules"
    before = [p.detach().clone() for p in params]
    policy_before = [p.detach().clone() for p in pol.model.parameters()]
    ts = build_training_set(pol, data, episodes=np.arange(4))
    cfg = PolicyTrainConfig(steps=2, batch_size=8, warmup_steps=1, log_every=1, save_every=2)
    train_policy(pol, ts, cfg, tmp_path / "run", progress=False)
    assert all(not p.requires_grad for p in params)
    assert all(p.grad is None for p in params)  # no gradient ever reached the tokenizer
    assert all(torch.equal(a, b) for a, b in zip(before, params, strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(policy_before, pol.model.parameters(), strict=True))
    tok_ids = {id(p) for p in params}
    assert not tok_ids & {id(p) for p in pol.trainable_parameters()}


def test_train_and_resume_is_exact(tokenizers, data, tmp_path):
    tok = tokenizers["fast"]
    eps = np.arange(6)
    cfg = PolicyTrainConfig(steps=4, batch_size=8, warmup_steps=2, log_every=1, save_every=2)
    full = make_policy(tok, data)
    train_policy(full, build_training_set(full, data, eps), cfg, tmp_path / "full", progress=False)

    part = make_policy(tok, data)
    res = train_policy(
        part, build_training_set(part, data, eps), cfg, tmp_path / "part", progress=False, stop_after=2
    )
    assert res.steps == 2
    resumed = VLAPolicy.from_pretrained(tmp_path / "part" / "checkpoint")
    res = train_policy(
        resumed, build_training_set(resumed, data, eps), cfg, tmp_path / "part", resume=True, progress=False
    )
    assert res.steps == 4
    a, b = full.model.state_dict(), resumed.model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    steps = [json.loads(line)["step"] for line in (tmp_path / "part" / "log.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4]


# ---- policy folders ---------------------------------------------------------------------------
def test_save_load_bit_exact_and_mismatch_refused(tokenizers, policies, data, tmp_path, chunks):
    pol = policies["catok"]
    pol.save_pretrained(tmp_path / "pol")
    loaded = VLAPolicy.from_pretrained(tmp_path / "pol")
    a, b = pol.model.state_dict(), loaded.model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    ids = pol.generate_ids(["open the door"] * 2, _obs(data, 2))
    assert torch.equal(ids, loaded.generate_ids(["open the door"] * 2, _obs(data, 2)))
    # A tokenizer that does not match: other vocabulary / horizon / action dim.
    with pytest.raises(ValueError, match="does not match"):
        VLAPolicy.from_pretrained(tmp_path / "pol", tokenizer=tokenizers["bin"])
    other_h = make_tokenizer("bin", 10, D).fit(chunks[:, :10])
    with pytest.raises(ValueError, match="horizon"):
        VLAPolicy.from_pretrained(tmp_path / "pol", tokenizer=other_h)
    fast_small = make_tokenizer("fast", H, D, vocab_size=300).fit(chunks)
    fast_pol = make_policy(tokenizers["fast"], data)
    fast_pol.save_pretrained(tmp_path / "fast_pol")
    fast_small.save_pretrained(tmp_path / "fast_pol" / "tokenizer")  # the folder's copy replaced
    with pytest.raises(ValueError, match="vocab_size"):
        VLAPolicy.from_pretrained(tmp_path / "fast_pol")


# ---- closed loop and robustness -----------------------------------------------------------------
def test_closed_loop_episode_end_to_end(policies):
    pol = policies["catok"]
    result = evaluate_policy(pol, ["reach-v3"], 1, max_steps=15, latency_chunks=2)
    json.dumps(result)  # JSON-serializable
    assert set(result["success"]) >= {"mean", "ci95", "per_task"}
    assert set(result["latency_ms"]) >= {"generate", "decode", "total"}
    assert result["latency_ms"]["total"] >= result["latency_ms"]["generate"] > 0
    assert result["episode_steps"]["reach-v3"] <= 15
    assert result["robustness"]["chunks"] >= 2  # 15 steps at n_execute=10


def test_chunk_guard_fallbacks():
    fallback = np.zeros((H, D), np.float32) + 0.5
    g = ChunkGuard(fallback, n_execute=10)
    good = np.ones((H, D), np.float32)
    np.testing.assert_array_equal(g.check(good, True, None), good)
    np.testing.assert_array_equal(g.check(good, False, None), fallback)  # nothing to repeat: midpoint
    prev = np.arange(H * D, dtype=np.float32).reshape(H, D)
    out = g.check(np.full((H, D), np.nan, np.float32), True, prev)
    np.testing.assert_array_equal(out[:10], prev[10:])  # the previous chunk's unexecuted actions
    np.testing.assert_array_equal(out[10:], np.repeat(prev[-1:], 10, axis=0))
    assert (g.chunks, g.undecodable, g.nonfinite, g.fallback_used) == (3, 1, 1, 2)
    a, bad = safe_action(np.array([np.nan, 2.0, -3.0, 0.1]), -np.ones(4), np.ones(4), np.zeros(4))
    assert bad and np.array_equal(a, np.array([0.0, 1.0, -1.0, 0.1], np.float32))


def test_nan_actions_never_reach_the_simulator(tokenizers, data, monkeypatch):
    pol = make_policy(tokenizers["bin"], data)
    real_decode = pol.action_tokenizer.decode_with_validity

    def nan_decode(tokens, **kw):
        out = real_decode(tokens, **kw)
        actions = out.actions.copy()
        actions[:, 3, 1] = np.nan
        return type(out)(actions, np.ones(len(actions), bool))  # claims valid: the guard must catch it

    monkeypatch.setattr(pol.action_tokenizer, "decode_with_validity", nan_decode)
    seen = []
    real_make = rollout_mod.make_envs

    def make_envs(task, episodes, seed=0):
        envs = real_make(task, episodes, seed)
        for env in envs:
            step = env.step

            def checked(a, step=step):
                seen.append(np.asarray(a))
                return step(a)

            env.step = checked
        return envs

    monkeypatch.setattr(rollout_mod, "make_envs", make_envs)
    run = run_episodes(pol, ["reach-v3"], 1, max_steps=12)
    assert len(seen) == 12 and all(np.isfinite(a).all() for a in seen)
    assert run["guard"].nonfinite == run["guard"].chunks == 2


def test_fast_undecodable_counted_not_crashing(tokenizers, data):
    pol = make_policy(tokenizers["fast"], data)
    _bias_head(pol, {pol.config.eos_id: 100.0})  # every sequence is one token + EOS: undecodable
    result = evaluate_policy(pol, ["reach-v3"], 1, max_steps=12, latency_chunks=0)
    rob = result["robustness"]
    assert rob["undecodable"] == rob["chunks"] == 2 and rob["undecodable_fraction"] == 1.0


def test_wilson_interval():
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and 0.25 < hi < 0.35
    lo, hi = wilson_interval(5, 10)
    assert lo < 0.5 < hi


def test_cli_parser():
    p = argparse.ArgumentParser()
    add_policy_parser(p.add_subparsers(dest="command"))
    a = p.parse_args(["policy", "eval", "--policy", "x", "--tasks", "reach-v3", "--episodes", "2"])
    assert a.policy_command == "eval" and a.episodes == 2 and a.fn.__name__ == "cmd_policy_eval"
    a = p.parse_args(["policy", "train", "--tokenizer", "bin", "--out", "o", "--steps", "3"])
    assert a.steps == 3 and a.backbone == "llama-tiny"


def test_cli_train_resume_eval(tmp_path, capsys):
    p = argparse.ArgumentParser()
    add_policy_parser(p.add_subparsers(dest="command"))
    out = tmp_path / "pol"
    base = [
        "policy",
        "train",
        "--tokenizer",
        "bin",
        "--backbone",
        "llama-test",
        "--batch-size",
        "4",
        "--out",
        str(out),
        "--no-progress",
        "--save-every",
        "1",
    ]
    a = p.parse_args([*base, "--steps", "2"])
    assert a.fn(a) == 0
    a = p.parse_args([*base, "--steps", "3", "--resume"])  # resume picks up step 2 of a 3-step run
    assert a.fn(a) == 0
    assert json.loads((out / "checkpoint" / "state.json").read_text())["step"] == 3
    a = p.parse_args(
        [
            "policy",
            "eval",
            "--policy",
            str(out),
            "--tasks",
            "reach",
            "--episodes",
            "1",
            "--max-steps",
            "5",
            "--latency-chunks",
            "1",
            "--out",
            str(tmp_path / "ev"),
        ]
    )
    assert a.fn(a) == 0
    result = json.loads((tmp_path / "ev" / "eval.json").read_text())
    assert result["success"]["per_task"].keys() == {"reach-v3"}
    assert (tmp_path / "ev" / "eval.md").is_file() and (tmp_path / "ev" / "latency_vs_success.png").is_file()


def test_local_pretrained_backbone_folder(tokenizers, data, tmp_path):
    """A local model folder (here a random tiny Qwen2 with tied embeddings, no download) as the backbone."""
    from transformers import AutoConfig, AutoModelForCausalLM

    from catok.policy.model import default_instructions, train_text_tokenizer

    text = train_text_tokenizer(default_instructions(), 400)
    cfg = AutoConfig.for_model(
        "qwen2",
        vocab_size=len(text) + 7,
        hidden_size=32,
        num_hidden_layers=1,
        num_attention_heads=2,
        num_key_value_heads=1,
        intermediate_size=64,
        tie_word_embeddings=True,
    )
    AutoModelForCausalLM.from_config(cfg).save_pretrained(tmp_path / "lm")
    text.save_pretrained(tmp_path / "lm")
    pol = VLAPolicy.build(tmp_path / "lm", tokenizers["oat"])
    c = pol.config
    assert c.action_offset == len(text) + 7  # after every existing embedding row
    ids = pol.generate_ids(["open the door"], _obs(data, 1))
    assert ids.shape == (1, c.num_action_tokens) and (ids >= c.action_offset).all()
    pol.save_pretrained(tmp_path / "pol")
    assert torch.equal(
        ids, VLAPolicy.from_pretrained(tmp_path / "pol").generate_ids(["open the door"], _obs(data, 1))
    )


def test_anytime_prefix_generation(tokenizers, policies, data):
    """prefix_tokens=k: only k ids generated, decoded with the tail masked (ordered tokenizers only)."""
    pol = policies["catok"]
    obs = _obs(data, 2)
    ids = pol.generate_ids(["reach", "push"], obs, prefix_tokens=4)
    full = pol.generate_ids(["reach", "push"], obs)
    assert ids.shape == (2, 4) and torch.equal(ids, full[:, :4])  # greedy: the same first tokens
    out = pol.generate_actions(["reach", "push"], obs, prefix_tokens=4)
    padded = np.zeros((2, pol.config.num_action_tokens), np.int64)
    padded[:, :4] = ids.numpy() - pol.config.action_offset
    np.testing.assert_allclose(out.actions, tokenizers["catok"].prefix_decode(padded, 4), atol=1e-6)
    assert out.valid.all() and out.tokens.shape == (2, 4)
    assert not np.allclose(out.actions, pol.generate_actions(["reach", "push"], obs).actions)
    r = evaluate_policy(pol, ["reach-v3"], 1, max_steps=12, latency_chunks=2, prefix_tokens=4)
    assert r["settings"]["prefix_tokens"] == 4 and r["latency_ms"]["tokens_per_chunk"] == 4
    with pytest.raises(ValueError, match="ordered fixed-length tokenizer"):
        policies["bin"].generate_ids(["reach"], obs[:1], prefix_tokens=4)
    with pytest.raises(ValueError, match=r"prefix_tokens must be an int in \[1, "):
        pol.generate_ids(["reach"], obs[:1], prefix_tokens=99)


@pytest.mark.parametrize("name", ["catok-b", "catok-c", "catok-d"])
def test_policy_with_catok_ablations(name, chunks, data, tmp_path):
    """The ablations behind the same interface: id round trip, constrained generation, folder round trip."""
    tiny = get_preset("tiny")
    tok = make_tokenizer(name, H, D, model_config=tiny.model, train_config=tiny.train).fit(
        chunks[::50], steps=3
    )
    pol = make_policy(tok, data)
    ids = tok.encode(chunks[:3])
    back, ok = pol.from_lm_ids(pol.to_lm_ids(ids))
    assert ok.all() and np.array_equal(back, ids)
    out = pol.generate_actions(["reach", "push"], _obs(data, 2))
    assert out.actions.shape == (2, H, D) and out.valid.all()
    pol.save_pretrained(tmp_path / "p")
    again = VLAPolicy.from_pretrained(tmp_path / "p")
    assert again.config.tokenizer_name == name
    assert torch.equal(
        again.generate_ids(["reach"], _obs(data, 1)), pol.generate_ids(["reach"], _obs(data, 1))
    )


def test_policy_presets_hold_the_papers_settings():
    import argparse

    from catok.policy.cli import _train_config
    from catok.policy.presets import get_policy_preset

    libero = get_policy_preset("libero").train
    assert (libero.steps, libero.batch_size, libero.lr, libero.weight_decay) == (30_000, 32, 2.5e-5, 1e-10)
    bridge = get_policy_preset("bridge").train
    assert (bridge.steps, bridge.batch_size, bridge.lr, bridge.weight_decay) == (60_000, 64, 1e-5, 1e-8)
    robotwin = get_policy_preset("robotwin").train
    assert (robotwin.steps, robotwin.batch_size, robotwin.lr) == (40_000, 32, 1e-5)
    with pytest.raises(ValueError, match="Did you mean 'libero'"):
        get_policy_preset("libro")
    args = argparse.Namespace(preset="bridge", steps=10, batch_size=None, lr=None, seed=3)
    cfg = _train_config(args, 500)  # flags override the preset, the rest comes from it
    assert (cfg.steps, cfg.batch_size, cfg.lr, cfg.weight_decay, cfg.seed) == (10, 64, 1e-5, 1e-8, 3)
    plain = _train_config(argparse.Namespace(preset=None, steps=None, batch_size=None, lr=None, seed=0), 500)
    assert (plain.steps, plain.batch_size, plain.lr) == (2000, 64, 1e-3)
