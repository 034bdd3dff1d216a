"""The lean CATok decode: the plain path's outputs (1 and 10 flow steps, masked tails, x_0 given,
every decoder variant), the switch back, and tables that follow every weight change."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from catok import CATokTokenizer
from catok.model import CATokModel
from catok.normalize import QuantileNormalizer
from catok.presets import ablation_config, get_preset

TOL = 1e-5


def _max_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max())


def _scrambled(config=None, seed: int = 0) -> CATokModel:
    """A tiny model whose weights are all random (the zero-initialized output layers too), in eval mode."""
    torch.manual_seed(seed)
    model = CATokModel(config or get_preset("tiny").model)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.1 * torch.randn_like(p))
        model.quantizer.codebook.normal_()
    return model.eval()


def _ids(model: CATokModel, b: int, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, model.config.vocab_size, (b, model.config.num_tokens), generator=g)


def _prefix_keep(model: CATokModel, b: int) -> torch.Tensor:
    """(B, K) keep masks of prefix (anytime) decoding: row i keeps its first 1 + i % K tokens."""
    k = model.config.num_tokens
    lengths = 1 + torch.arange(b) % k
    return torch.arange(k)[None] < lengths[:, None]


def _check_same(model: CATokModel, ids: torch.Tensor, num_steps: int, **kw) -> None:
    with torch.inference_mode():
        plain = model.decode(ids, num_steps, lean=False, **kw)
        lean = model.decode(ids, num_steps, lean=True, **kw)
    assert plain.abs().max() > 0.05  # a real output, not the zero-initialized one
    assert _max_diff(plain, lean) <= TOL, (num_steps, _max_diff(plain, lean))


VARIANTS = {
    "catok": lambda c: c,
    "catok-b": lambda c: ablation_config(c, "b"),
    "catok-c": lambda c: ablation_config(c, "c"),
    "catok-d": lambda c: ablation_config(c, "d"),
    "x-prediction": lambda c: c.replace(decoder=dataclasses.replace(c.decoder, prediction="data")),
    "linear-read": lambda c: c.replace(decoder=dataclasses.replace(c.decoder, linear_read=True)),
    "residual-scalar": lambda c: c.replace(  # the read, x-prediction and residual scalar digits
        decoder=dataclasses.replace(c.decoder, linear_read=True, prediction="data"),
        quantizer=dataclasses.replace(c.quantizer, kind="rfsq", l2_normalize=False, fsq_levels=(8, 8, 8, 8),
                                      code_dim=4, codebook_size=4096, rvq_groups=2),
    ),
}


@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize("num_steps", [1, 10])
def test_lean_equals_plain(variant, num_steps):
    model = _scrambled(VARIANTS[variant](get_preset("tiny").model))
    ids = _ids(model, 6)
    _check_same(model, ids, num_steps)
    _check_same(model, ids, num_steps, keep=_prefix_keep(model, 6))  # masked tail tokens
    x0 = torch.randn(
        6, model.config.horizon, model.config.action_dim, generator=torch.Generator().manual_seed(2)
    )
    _check_same(model, ids, num_steps, x0=x0)
    with torch.inference_mode():  # batch 1 runs the same shapes as the plain path (bit for bit here)
        one = ids[:1]
        assert _max_diff(model.decode(one, num_steps, lean=False), model.decode(one, num_steps)) <= 1e-6


@pytest.mark.parametrize("name", ["metaworld-mt10", "metaworld-mt10-k8"])
def test_shipped_tokenizer_lean_equals_plain(name):
    tok = CATokTokenizer.from_pretrained(name)
    ids = _ids(tok.model, 8).numpy()
    for num_steps in (1, 10):
        plain = tok.decode(ids, num_steps=num_steps, lean=False)
        assert (
            _max_diff(torch.from_numpy(plain), torch.from_numpy(tok.decode(ids, num_steps=num_steps))) <= TOL
        )
        for row in ids[:2]:  # batch 1, as a policy decodes
            plain_one = tok.decode(row, num_steps=num_steps, lean=False)
            np.testing.assert_allclose(tok.decode(row, num_steps=num_steps), plain_one, rtol=0, atol=TOL)
        for k in (1, 5, tok.num_tokens - 1):  # anytime decoding, the tail masked
            lean = tok.prefix_decode(ids, k, num_steps=num_steps)
            tok.model.lean_decode = False
            try:
                plain = tok.prefix_decode(ids, k, num_steps=num_steps)
            finally:
                tok.model.lean_decode = True
            assert np.abs(lean - plain).max() <= TOL


def test_switch_back_to_plain(monkeypatch):
    tok = CATokTokenizer(
        get_preset("tiny").model, QuantileNormalizer.fit(np.random.default_rng(0).normal(size=(100, 4)))
    )
    tok.model = _scrambled()
    calls = []
    monkeypatch.setattr(CATokModel, "_decode_lean", lambda self, *a: calls.append(1) or torch.zeros(0))
    ids = _ids(tok.model, 2).numpy()
    tok.decode(ids, lean=False)
    tok.model.lean_decode = False
    tok.decode(ids)
    assert not calls
    tok.model.lean_decode = True
    tok.decode_normalized(torch.from_numpy(ids))
    assert calls == [1]


def test_plain_path_where_lean_does_not_apply():
    model = _scrambled()
    ids = _ids(model, 3)
    out = model.decode(ids, 1)  # autograd on: the plain path, with a graph
    assert out.requires_grad
    assert model._lean is None
    model.train()
    with torch.no_grad():
        model.decode(ids, 1)
    assert model._lean is None  # training mode: no tables built
    model.eval()
    with torch.no_grad():
        model.decode(ids, 1)
    assert model._lean is not None


def _lean_after(model: CATokModel, ids: torch.Tensor, change) -> None:
    """Build the tables, change the weights with ``change(model)``, then check lean == plain again."""
    with torch.inference_mode():
        before = model.decode(ids, 10)
    assert model._lean is not None
    change(model)
    with torch.inference_mode():
        plain = model.decode(ids, 10, lean=False)
        lean = model.decode(ids, 10)
    assert _max_diff(before, plain) > 1e-4  # the weights did change the output
    assert _max_diff(plain, lean) <= TOL


def _training_step(model: CATokModel) -> None:
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    x = torch.randn(16, model.config.horizon, model.config.action_dim).clamp(-1, 1)
    model.loss(x).loss.backward()
    opt.step()
    model.eval()


def _eval_mode_step(model: CATokModel) -> None:
    """An optimizer step without leaving eval mode: only version counters can tell."""
    opt = torch.optim.SGD(model.parameters(), lr=0.5)
    x = torch.randn(16, model.config.horizon, model.config.action_dim).clamp(-1, 1)
    model.loss(x).loss.backward()
    opt.step()


def _load_other(model: CATokModel) -> None:
    model.load_state_dict(_scrambled(seed=5).state_dict())


def _ema_update(model: CATokModel) -> None:
    q = model.quantizer
    z = torch.nn.functional.normalize(torch.randn(64, q.config.code_dim), dim=-1)
    q.ema_update(z, q.nearest(z))


def _edit_in_place(model: CATokModel) -> None:
    with torch.no_grad():
        model.decoder.t_embed.mlp[0].weight.mul_(-1.5)
        model.quantizer.proj_out.bias.add_(0.5)


def _edit_folded_layers(model: CATokModel) -> None:
    """Layers only the folded step constants read: the MLP, attention output and the output layer."""
    with torch.no_grad():
        model.decoder.blocks[-1].x_stream.mlp[2].weight.mul_(-2.0)
        model.decoder.blocks[0].x_stream.proj.bias.add_(0.5)
        model.decoder.out.bias.add_(0.3)


def _new_parameter_then_eval(model: CATokModel) -> None:
    mod = model.decoder.blocks[0].x_stream.modulation
    mod.bias = torch.nn.Parameter(mod.bias.detach() + 0.5)
    model.eval()


def _edit_data_then_clear(model: CATokModel) -> None:
    model.decoder.final_mod.weight.data.mul_(3.0)  # .data bypasses the version counter
    model.clear_decode_cache()


@pytest.mark.parametrize(
    "change",
    [
        _training_step,
        _eval_mode_step,
        _load_other,
        _ema_update,
        _edit_in_place,
        _edit_folded_layers,
        _new_parameter_then_eval,
        _edit_data_then_clear,
    ],
)
def test_tables_follow_weight_changes(change):
    model = _scrambled()
    _lean_after(model, _ids(model, 4), change)


def _convert(model: CATokModel) -> None:
    """A conversion that gives every tensor new storage, as ``to(device)`` or a cast does."""
    model._apply(lambda t: t * 1.5 if t.is_floating_point() else t)


def test_tables_follow_a_conversion():
    model = _scrambled()
    _lean_after(model, _ids(model, 4), _convert)
