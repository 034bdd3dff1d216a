"""Numbers checked by hand: metrics, the loss, ablation C's masking, the MMDiT block, conditional
annealing and a golden regression of a seeded tiny model.

Each test is built so that a plausible wrong formula (an RMS instead of /H, L2 instead of L1, an
unnormalized DCT, swapped streams, ...) gives a different number.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.fft
import torch

from catok import get_preset
from catok import metrics as M
from catok.mmdit import JointBlock
from catok.model import CATokModel, dct_matrix
from catok.presets import ablation_config

GOLDEN_DIR = Path(__file__).with_name("golden")


def _randomize(module: torch.nn.Module, scale: float = 0.1, seed: int = 0) -> None:
    """Move every parameter by seeded noise: adaLN-Zero and zero-init output layers would otherwise
    make the networks constant and the comparisons vacuous."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(torch.randn(p.shape, generator=gen, dtype=p.dtype) * scale)


def _tiny_model(variant: str = "a", **loss_kw) -> CATokModel:
    cfg = ablation_config(get_preset("tiny").model, variant)
    if loss_kw:
        cfg = cfg.replace(loss=dataclasses.replace(cfg.loss, **loss_kw))
    if "prediction" in {f.name for f in dataclasses.fields(cfg.decoder)}:
        # the paper's parametrization, whatever a preset's default: the network outputs the velocity
        cfg = cfg.replace(decoder=dataclasses.replace(cfg.decoder, prediction="velocity"))
    torch.manual_seed(0)
    model = CATokModel(cfg)
    _randomize(model)
    return model.eval()


# ---- metrics -------------------------------------------------------------------------------------
def _metric_example() -> tuple[np.ndarray, np.ndarray]:
    """4 chunks, H = 4, D = 2; pred - gt is
    A: one row [0.03, -0.04] (||.||_2 = 0.05), the rest 0 -> ||.||_2 / H = 0.0125
    B: every entry +-0.01                                 -> sqrt(8) * 0.01 / 4 = 0.00707
    C: 0                                                   -> 0
    D: every entry +-0.02                                 -> sqrt(8) * 0.02 / 4 = 0.01414
    """
    diff = np.zeros((4, 4, 2))
    diff[0, 1] = [0.03, -0.04]
    signs = np.array([[1, -1], [-1, 1], [1, 1], [-1, -1]], float)
    diff[1] = 0.01 * signs
    diff[3] = 0.02 * signs
    gt = np.random.default_rng(0).uniform(-1, 1, size=diff.shape)
    return gt + diff, gt


def test_chunk_errors_are_l2_over_the_whole_chunk_divided_by_h():
    pred, gt = _metric_example()
    expected = [0.0125, math.sqrt(8) * 0.01 / 4, 0.0, math.sqrt(8) * 0.02 / 4]
    np.testing.assert_allclose(M.chunk_errors(pred, gt), expected, rtol=1e-9, atol=1e-12)
    # the variants this rules out: RMS over H*D and l2 / (H * D)
    assert M.chunk_errors(pred, gt)[1] != pytest.approx(0.01)  # RMS of chunk B
    assert M.chunk_errors(pred, gt)[1] != pytest.approx(math.sqrt(8) * 0.01 / 8)


def test_vrr_on_a_constructed_example():
    pred, gt = _metric_example()
    # sigma = 0.013: A (0.0125), B (0.00707) and C pass, D (0.01414) fails -> 0.75. An RMS variant
    # gives 0.5 (A: 0.0177, B: 0.01, D: 0.02), l2 / (H * D) gives 1.0, a fraction of rows with
    # ||row||_2 < sigma gives 7/16, and a mean of row norms gives 0.5 (B: 0.0141).
    assert M.vrr(pred, gt, sigmas=(0.013,)) == {"0.013": 0.75}
    out = M.vrr(pred, gt, sigmas=(0.005, 0.01, 0.02))
    assert out == {"0.005": 0.25, "0.01": 0.5, "0.02": 1.0}


def test_vrr_threshold_is_strict():
    gt = np.zeros((1, 4, 2))
    pred = gt.copy()
    pred[0, 0] = [0.375, 0.5]  # ||.||_2 = 0.625 exactly, / H = 0.15625 exactly
    assert M.chunk_errors(pred, gt).tolist() == [0.15625]
    assert M.vrr(pred, gt, sigmas=(0.15625, 0.15626)) == {"0.15625": 0.0, "0.15626": 1.0}


def test_mse_mae_and_compression_rate():
    pred, gt = _metric_example()
    rec = M.reconstruction_metrics(pred, gt, sigmas=(0.013,))
    # squares: A 0.0009 + 0.0016, B 8e-4, C 0, D 8 * 4e-4 -> 0.0065 / 32 entries
    assert rec["mse"] == pytest.approx(0.0065 / 32, rel=1e-9)
    # absolute values: A 0.07, B 0.08, C 0, D 0.16 -> 0.31 / 32
    assert rec["mae"] == pytest.approx(0.31 / 32, rel=1e-9)
    assert rec["vrr"] == {"0.013": 0.75}
    assert M.compression_rate(20, 7, 16) == 8.75
    assert M.compression_rate(10, 7, 17.5) == 4.0


def test_codebook_stats_on_known_counts():
    # counts [2, 2, 0, 0] of a 4-entry codebook: 2 used, usage 0.5, perplexity exp(log 2) = 2
    assert M.codebook_stats(np.array([[0, 1], [1, 0]]), 4) == pytest.approx(
        {"codes_used": 2, "usage": 0.5, "perplexity": 2.0}
    )
    # counts [3, 1]: perplexity exp(-(3/4 log 3/4 + 1/4 log 1/4))
    p = np.array([0.75, 0.25])
    assert M.codebook_stats(np.array([0, 0, 0, 1]), 2)["perplexity"] == pytest.approx(
        float(np.exp(-(p * np.log(p)).sum()))
    )


# ---- the loss ------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [10, 20])
def test_dct_buffer_is_scipy_orthonormal_dct2(n):
    eye = np.eye(n)
    np.testing.assert_allclose(
        dct_matrix(n).double().numpy(), scipy.fft.dct(eye, type=2, norm="ortho", axis=0), atol=1e-6
    )
    model = _tiny_model()
    np.testing.assert_allclose(
        model.dct.double().numpy(), scipy.fft.dct(np.eye(20), type=2, norm="ortho", axis=0), atol=1e-6
    )


def _commitment_by_hand(model: CATokModel, x1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """-> (phi(e_c) (B, K, W), mean squared commitment) from the weights, by brute force in float64."""
    vq = model.quantizer
    latent = model.encoder(x1).double()  # (B, K, W)
    z = latent @ vq.proj_in.weight.double().T + vq.proj_in.bias.double()  # (B, K, D')
    if vq.config.l2_normalize:
        z = z / z.norm(dim=-1, keepdim=True)
    book = vq.codebook.double()
    dist = ((z[:, :, None, :] - book[None, None]) ** 2).sum(-1)  # (B, K, C)
    codes = book[dist.argmin(-1)]  # (B, K, D')
    quantized = codes @ vq.proj_out.weight.double().T + vq.proj_out.bias.double()
    return quantized, ((z - codes) ** 2).mean()


def _loss_batch(model: CATokModel) -> torch.Tensor:
    b, h, d = 6, model.config.horizon, model.config.action_dim
    g = torch.Generator().manual_seed(3)
    return torch.rand(b, h, d, generator=g) * 2 - 1


def _spy_decoder(model: CATokModel, monkeypatch) -> list:
    """Record every call of the decoder as (x_t, t, tokens, v)."""
    seen: list = []
    forward = model.decoder.forward

    def spy(x_t, t, tokens):
        v = forward(x_t, t, tokens)
        seen.append((x_t.detach(), t.detach(), tokens.detach(), v.detach()))
        return v

    monkeypatch.setattr(model.decoder, "forward", spy)
    return seen


def test_loss_terms_by_hand(monkeypatch):
    """L = mean|v - (x1 - x0)| + alpha * mean|DCT_t(v - (x1 - x0))| + beta * mean (psi - sg(e))^2.

    The flow times are fixed by patching ``sample_t``; x_0 is recovered from the decoder's input
    x_t = (1 - t) x_0 + t x_1, so the check does not depend on how the noise is drawn. alpha and beta
    are not the defaults, so a hard-coded or swapped weight fails. The model runs in float32, the
    hand computation in float64."""
    alpha, beta = 0.7, 1.3
    model = _tiny_model(alpha=alpha, beta=beta)
    x1 = _loss_batch(model)
    t_fixed = torch.tensor([0.0, 0.1, 0.3, 0.5, 0.62, 0.9])
    monkeypatch.setattr(model, "sample_t", lambda batch, device: t_fixed.clone())
    seen = _spy_decoder(model, monkeypatch)
    with torch.no_grad():
        out = model.loss(x1)
    assert len(seen) == 1, "one velocity evaluation per loss"
    x_t, t, tokens, v = seen[0]
    assert torch.equal(t, t_fixed)
    tt = t.double()[:, None, None]
    x0 = (x_t.double() - tt * x1.double()) / (1 - tt)  # from x_t = (1 - t) x_0 + t x_1
    assert torch.equal(x_t[0].double(), x0[0])  # t = 0 is pure noise
    assert abs(float(x0.std()) - 1.0) < 0.15, "x_0 should be standard normal noise"
    with torch.no_grad():
        quantized, commit = _commitment_by_hand(model, x1)
        torch.testing.assert_close(tokens.double(), quantized, rtol=0, atol=1e-5)
        again = type(model.decoder).forward(model.decoder, x_t, t, quantized.float())
        torch.testing.assert_close(v, again, rtol=0, atol=1e-5)
    err = (v.double() - (x1.double() - x0)).numpy()  # (B, H, D)
    l_fm = np.abs(err).mean()
    l_smooth = np.abs(scipy.fft.dct(err, type=2, norm="ortho", axis=1)).mean()
    expected = l_fm + alpha * l_smooth + beta * float(commit)
    assert float(out.loss) == pytest.approx(expected, rel=1e-5)
    # the variants the numbers tell apart: L2 instead of L1, an unnormalized DCT, the DCT over dims
    assert abs((err**2).mean() + alpha * l_smooth + beta * float(commit) - expected) > 1e-3
    l_unnorm = np.abs(scipy.fft.dct(err, type=2, axis=1)).mean()
    assert abs(l_fm + alpha * l_unnorm + beta * float(commit) - expected) > 1e-3
    l_dims = np.abs(scipy.fft.dct(err, type=2, norm="ortho", axis=2)).mean()
    assert abs(l_fm + alpha * l_dims + beta * float(commit) - expected) > 1e-4
    for name, value in (("l_fm", l_fm), ("l_smooth", l_smooth), ("l_vq", float(commit))):
        if name in out.metrics:
            assert float(out.metrics[name]) == pytest.approx(value, rel=1e-5, abs=1e-7), name


def test_loss_of_the_direct_ablation_by_hand(monkeypatch):
    """Ablation D (VQ-VAE): the same terms on the one-pass reconstruction, target x_1, no noise."""
    alpha, beta = 0.4, 2.0
    model = _tiny_model("d", alpha=alpha, beta=beta)
    x1 = _loss_batch(model)
    seen = _spy_decoder(model, monkeypatch)
    with torch.no_grad():
        torch.manual_seed(1)
        first = float(model.loss(x1).loss)
        torch.manual_seed(2)
        again = float(model.loss(x1).loss)
        quantized, commit = _commitment_by_hand(model, x1)
    assert first == again, "the VQ-VAE loss draws nothing at random in eval mode"
    x_in, t, _, v = seen[0]
    assert torch.equal(x_in, torch.zeros_like(x1)) and torch.equal(t, torch.zeros(len(x1), dtype=t.dtype))
    err = (v.double() - x1.double()).numpy()
    expected = (
        np.abs(err).mean()
        + alpha * np.abs(scipy.fft.dct(err, type=2, norm="ortho", axis=1)).mean()
        + beta * float(commit)
    )
    assert first == pytest.approx(expected, rel=1e-5)


def test_sample_t_is_uniform_on_the_unit_interval():
    model = CATokModel(get_preset("tiny").model)
    torch.manual_seed(0)
    t = model.sample_t(4000, torch.device("cpu"))
    assert t.shape == (4000,) and float(t.min()) >= 0.0 and float(t.max()) < 1.0
    assert abs(float(t.mean()) - 0.5) < 0.02 and abs(float((t < 0.25).float().mean()) - 0.25) < 0.03


def test_zero_start_rows_train_one_step_decoding(monkeypatch):
    """``zero_start_fraction``: the last round(f B) rows enter the decoder at t = 0 with x_t = 0
    (one-step decoding's start), and their target is x_1 itself; the other rows are ordinary
    flow samples with noise."""
    alpha, beta = 0.3, 0.9
    model = _tiny_model(alpha=alpha, beta=beta, zero_start_fraction=0.5)
    x1 = _loss_batch(model)  # 6 rows: rows 3..5 start at zero
    seen = _spy_decoder(model, monkeypatch)
    with torch.no_grad():
        torch.manual_seed(3)
        out = model.loss(x1)
        _, commit = _commitment_by_hand(model, x1)
    x_t, t, _, v = seen[0]
    n = round(0.5 * len(x1))
    assert torch.equal(t[-n:], torch.zeros(n)) and bool((t[:-n] > 0).all())
    assert torch.equal(x_t[-n:], torch.zeros_like(x_t[-n:]))
    assert float(x_t[:-n].abs().min()) > 0  # noisy rows keep their noise
    tt = t.double()[:, None, None]
    x0 = (x_t.double() - tt * x1.double()) / (1 - tt)
    target = x1.double() - x0
    torch.testing.assert_close(target[-n:], x1[-n:].double())  # velocity target x_1 - 0
    err = (v.double() - target).numpy()
    expected = (
        np.abs(err).mean()
        + alpha * np.abs(scipy.fft.dct(err, type=2, norm="ortho", axis=1)).mean()
        + beta * float(commit)
    )
    assert float(out.loss) == pytest.approx(expected, rel=1e-5)


@pytest.mark.parametrize("bad", [-0.1, 1.0])
def test_zero_start_fraction_is_validated(bad):
    cfg = get_preset("tiny").model
    with pytest.raises(ValueError, match="zero_start_fraction"):
        dataclasses.replace(cfg.loss, zero_start_fraction=bad)


def test_joint_attention_matches_pytorch_sdpa():
    """The CPU form of the joint attention is PyTorch's scaled-dot-product attention, values and
    gradients (float64, so that any difference beyond rounding shows)."""
    from catok.mmdit import joint_attention

    gen = torch.Generator().manual_seed(0)
    q, k, v = (
        torch.randn(3, 2, 7, 5, generator=gen, dtype=torch.float64, requires_grad=True) for _ in range(3)
    )
    got = joint_attention(q, k, v)
    ref = torch.nn.functional.scaled_dot_product_attention(q, k, v)
    torch.testing.assert_close(got, ref, rtol=1e-12, atol=1e-12)
    g_got = torch.autograd.grad(got.square().sum(), (q, k, v))
    g_ref = torch.autograd.grad(ref.square().sum(), (q, k, v))
    for a, b in zip(g_got, g_ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    # a plausible slip (scaling by 1/d instead of 1/sqrt(d)) differs
    wrong = (q @ k.transpose(-2, -1) / q.shape[-1]).softmax(-1) @ v
    assert not torch.allclose(wrong, ref)


# ---- ablation C: random token masking ------------------------------------------------------------
def test_ablation_c_masks_tokens_in_training_only():
    model = _tiny_model("c")
    dec = model.decoder
    assert dec.random_token_mask_prob == 0.5 and not dec.conditional_annealing
    t = torch.zeros(4000)
    dec.train()
    torch.manual_seed(0)
    m1, m2 = dec.active_tokens(t), dec.active_tokens(t)
    assert m1.shape == (4000, model.config.num_tokens) and m1.dtype == torch.bool
    assert abs(float(m1.float().mean()) - 0.5) < 0.02 and not torch.equal(m1, m2)
    dec.eval()
    assert bool(dec.active_tokens(t).all())


def test_ablation_c_training_forward_uses_the_mask(monkeypatch):
    """In training mode the decoder equals the eval-mode decoder fed the masked tokens as zeros."""
    model = _tiny_model("c")
    dec = model.decoder.train()
    masks: list[torch.Tensor] = []
    active = dec.active_tokens
    monkeypatch.setattr(dec, "active_tokens", lambda t: masks.append(active(t)) or masks[-1])
    b, k, w = 16, model.config.num_tokens, model.config.width
    x_t, t, tokens = torch.randn(b, 20, 4), torch.zeros(b), torch.randn(b, k, w)
    with torch.no_grad():
        torch.manual_seed(0)
        v_train = dec(x_t, t, tokens)
        (mask,) = masks
        assert not bool(mask.all()) and bool(mask.any())
        dec.eval()
        v_ref = dec(x_t, t, torch.where(mask[..., None], tokens, torch.zeros(())))
    assert torch.equal(v_train, v_ref)


def test_ablation_c_eval_outputs_do_not_depend_on_the_random_state():
    model = _tiny_model("c")
    x = torch.rand(5, 20, 4) * 2 - 1
    outs = []
    for seed in (0, 1, 2):
        torch.manual_seed(seed)
        ids = model.encode(x)
        outs.append((ids, model.decode(ids, num_steps=1)))
    for ids, dec in outs[1:]:
        assert torch.equal(ids, outs[0][0]) and torch.equal(dec, outs[0][1])


# ---- the MMDiT joint block -----------------------------------------------------------------------
def _layer_norm(x, ln):
    y = (x - x.mean(-1, keepdim=True)) / torch.sqrt(x.var(-1, unbiased=False, keepdim=True) + ln.eps)
    return y * ln.weight + ln.bias if ln.weight is not None else y


def _rms_norm(x, rms):
    return x / torch.sqrt((x**2).mean(-1, keepdim=True) + rms.eps) * rms.weight


def _linear(x, layer):
    return x @ layer.weight.T + layer.bias


def _gelu_tanh(x):
    return 0.5 * x * (1 + torch.tanh(math.sqrt(2 / math.pi) * (x + 0.044715 * x**3)))


def _split_heads(a, heads):
    """(B, N, W) -> (B, heads, N, W / heads)."""
    return a.reshape(a.shape[0], a.shape[1], heads, a.shape[2] // heads).transpose(1, 2)


def _reference_block(block: JointBlock, x, c, temb):
    """The block written out by hand from its weights: returns (x, c)."""
    heads = block.num_heads
    streams = []
    for s, h in ((block.x_stream, x), (block.c_stream, c)):
        mod = None
        if s.modulation is not None:
            silu = temb * torch.sigmoid(temb)
            mod = _linear(silu, s.modulation).chunk(2 if s.pre_only else 6, dim=-1)
        y = _layer_norm(h, s.norm1)
        if mod is not None:  # shift, scale
            y = y * (1 + mod[1][:, None]) + mod[0][:, None]
        qkv = _linear(y, s.qkv)
        q, k, v = (_split_heads(part, heads) for part in qkv.chunk(3, dim=-1))  # (B, heads, N, d) each
        streams.append((s, h, mod, _rms_norm(q, s.q_norm), _rms_norm(k, s.k_norm), v))
    q = torch.cat([streams[0][3], streams[1][3]], dim=2)
    k = torch.cat([streams[0][4], streams[1][4]], dim=2)
    v = torch.cat([streams[0][5], streams[1][5]], dim=2)
    weights = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1]), dim=-1)
    attn = weights @ v  # (B, heads, Nx + Nc, d)
    parts = attn.split([x.shape[1], c.shape[1]], dim=2)
    outs = []
    for (s, h, mod, *_), a in zip(streams, parts, strict=True):
        if s.pre_only:
            outs.append(h)
            continue
        a = a.transpose(1, 2).reshape(h.shape)
        o = _linear(a, s.proj)
        fc1, fc2 = s.mlp[0], s.mlp[2]
        if mod is None:
            h = h + o
            y = _layer_norm(h, s.norm2)
            outs.append(h + _linear(_gelu_tanh(_linear(y, fc1)), fc2))
        else:  # gates mod[2] (attention) and mod[5] (MLP); shift/scale of the MLP input mod[3], mod[4]
            h = h + mod[2][:, None] * o
            y = _layer_norm(h, s.norm2) * (1 + mod[4][:, None]) + mod[3][:, None]
            outs.append(h + mod[5][:, None] * _linear(_gelu_tanh(_linear(y, fc1)), fc2))
    return outs[0], outs[1]


def _block_inputs(width=16, nx=5, nc=3, batch=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    shape = dict(generator=g, dtype=torch.float64)
    return (
        torch.randn(batch, nx, width, **shape),
        torch.randn(batch, nc, width, **shape),
        torch.randn(batch, width, **shape),
    )


@pytest.mark.parametrize("conditioned", [False, True])
@pytest.mark.parametrize("discard", [None, "x", "c"])
def test_joint_block_against_a_hand_written_reference(conditioned, discard):
    torch.manual_seed(0)
    block = JointBlock(16, num_heads=2, mlp_ratio=2.0, conditioned=conditioned, discard=discard).double()
    _randomize(block, scale=0.3)
    x, c, temb = _block_inputs()
    with torch.no_grad():
        got = block(x, c, temb if conditioned else None)
        ref = _reference_block(block, x, c, temb)
    assert got[0].shape == x.shape and got[1].shape == c.shape  # returned in the order given
    torch.testing.assert_close(got[0], ref[0], rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(got[1], ref[1], rtol=1e-10, atol=1e-10)


def test_joint_block_streams_attend_jointly():
    """One attention over [x; c]: c's output depends on x, and x's on c (no per-stream attention)."""
    torch.manual_seed(0)
    block = JointBlock(16, num_heads=2, conditioned=True).double()
    _randomize(block, scale=0.3)
    x, c, temb = _block_inputs()
    with torch.no_grad():
        x_out, c_out = block(x, c, temb)
        # (a constant shift would vanish in the LayerNorm: perturb by noise)
        x2, c2 = block(x, c + torch.randn_like(c), temb)
        x3, c3 = block(x + torch.randn_like(x), c, temb)
    assert not torch.allclose(x_out, x2) and not torch.allclose(c_out, c3)


@pytest.mark.parametrize("discard", ["x", "c"])
def test_joint_block_pre_only_stream(discard):
    """The discarded stream is returned unchanged, owns no output layers and only supplies keys and
    values: its queries do not affect the kept stream, every parameter it has is used."""
    torch.manual_seed(0)
    width = 16
    block = JointBlock(width, num_heads=2, conditioned=True, discard=discard).double()
    _randomize(block, scale=0.3)
    gone, kept = (block.x_stream, block.c_stream) if discard == "x" else (block.c_stream, block.x_stream)
    assert gone.pre_only and not kept.pre_only
    for name in ("proj", "norm2", "mlp"):
        assert not hasattr(gone, name), f"a discarded stream needs no {name}"
    assert gone.modulation.out_features == 2 * width and kept.modulation.out_features == 6 * width
    x, c, temb = _block_inputs(width)
    x_out, c_out = block(x, c, temb)
    gone_in, gone_out, kept_out = (x, x_out, c_out) if discard == "x" else (c, c_out, x_out)
    assert torch.equal(gone_out, gone_in)
    kept_out.square().sum().backward()
    for name, p in block.named_parameters():
        assert p.grad is not None, f"{name} is not used (DDP would need find_unused_parameters)"
    # the discarded stream's queries only form its own (discarded) attention rows
    assert float(gone.q_norm.weight.grad.abs().max()) == 0.0
    with torch.no_grad():
        gone.q_norm.weight.mul_(3.0)
        again = block(x, c, temb)[1 if discard == "x" else 0]
    torch.testing.assert_close(again, kept_out.detach(), rtol=1e-12, atol=1e-12)


# ---- conditional annealing -----------------------------------------------------------------------
def test_masked_tokens_have_no_effect_with_mixed_times():
    """Rows of one batch at different t: changing each row's masked (leading floor(t K)) token
    embeddings, by a lot, leaves the velocity of every row bit-exactly unchanged."""
    model = _tiny_model()
    k, w = model.config.num_tokens, model.config.width
    t = torch.tensor([0.0, 0.124, 0.125, 0.3, 0.5, 0.74, 0.875, 0.999])  # kappa = 0,0,1,2,4,5,7,7
    n_masked = [0, 0, 1, 2, 4, 5, 7, 7]
    g = torch.Generator().manual_seed(0)
    x_t, tokens = torch.randn(8, 20, 4, generator=g), torch.randn(8, k, w, generator=g)
    other = tokens.clone()
    for row, n in enumerate(n_masked):
        other[row, :n] = torch.randn(n, w, generator=g) * 1e3
    with torch.no_grad():
        assert torch.equal(model.decoder(x_t, t, tokens), model.decoder(x_t, t, other))
        # and the first active token of every row does matter
        for row, n in enumerate(n_masked):
            changed = tokens.clone()
            changed[row, n] += 1.0
            v, v2 = model.decoder(x_t, t, tokens), model.decoder(x_t, t, changed)
            assert not torch.equal(v[row], v2[row]), (row, n)
            others = torch.arange(len(t)) != row
            assert torch.equal(v[others], v2[others]), "rows must not mix"


@pytest.mark.parametrize("boundary", [1, 3, 4, 7])
def test_kappa_boundary_at_the_decoder(boundary):
    """kappa(t) = floor(t K): token j (0-indexed) acts just below t = (j + 1) / K and not at it."""
    model = _tiny_model()
    k, w = model.config.num_tokens, model.config.width
    j = boundary - 1
    at = torch.full((3,), boundary / k)
    below = torch.nextafter(at, torch.zeros(()))
    g = torch.Generator().manual_seed(boundary)
    x_t, tokens = torch.randn(3, 20, 4, generator=g), torch.randn(3, k, w, generator=g)
    changed = tokens.clone()
    changed[:, j] += 10.0
    with torch.no_grad():
        assert torch.equal(model.decoder(x_t, at, tokens), model.decoder(x_t, at, changed))
        assert not torch.equal(model.decoder(x_t, below, tokens), model.decoder(x_t, below, changed))
        if j + 1 < k:  # the next token is still active at the boundary
            nxt = tokens.clone()
            nxt[:, j + 1] += 10.0
            assert not torch.equal(model.decoder(x_t, at, tokens), model.decoder(x_t, at, nxt))


def test_decode_keep_mask_zeroes_token_embeddings():
    """decode(..., keep) is the decoder fed exact zeros where keep is False (the annealing value)."""
    model = _tiny_model()
    g = torch.Generator().manual_seed(0)
    ids = torch.randint(0, model.config.vocab_size, (4, model.config.num_tokens), generator=g)
    keep = torch.ones_like(ids, dtype=torch.bool)
    keep[:, 5:] = False
    other = ids.clone()
    other[:, 5:] = (ids[:, 5:] + 17) % model.config.vocab_size
    with torch.no_grad():
        a, b = model.decode(ids, 3, keep=keep), model.decode(other, 3, keep=keep)
        tokens = model.quantizer.lookup(ids)
        tokens[:, 5:] = 0.0
        x = torch.zeros(4, 20, 4)
        for i in range(3):
            x = x + model.decoder(x, torch.full((4,), i / 3), tokens) / 3
    assert torch.equal(a, b)
    torch.testing.assert_close(a, x, rtol=0, atol=1e-6)


# ---- golden regression ---------------------------------------------------------------------------
def _load_make_golden():
    spec = importlib.util.spec_from_file_location("make_golden", GOLDEN_DIR / "make_golden.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _config_changes(old: dict, new: dict, prefix: str = "") -> list[str]:
    """Dotted names of the config fields that differ between two ``to_dict()`` records."""
    changes = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            changes += _config_changes(a, b, f"{prefix}{key}.")
        elif a != b:
            changes.append(f"{prefix}{key}: {a!r} -> {b!r}")
    return changes


def test_golden_tiny_model():
    """ids exactly and decoded values within 1e-5 of the committed outputs of the seeded tiny model.

    A config field added with a default that keeps the numerics does not fail it; a changed default
    does. After an intentional change to the numerics, regenerate: python tests/golden/make_golden.py
    """
    make_golden = _load_make_golden()
    golden = json.loads(make_golden.GOLDEN_PATH.read_text())
    model = make_golden.golden_model()
    changes = _config_changes(golden["config"], model.config.to_dict())
    hint = (
        f"the {golden['preset']!r} preset's config changed since the golden was made ({'; '.join(changes)}); "
        if changes
        else ""
    ) + "if the change is intentional, regenerate with `python tests/golden/make_golden.py`"
    got = make_golden.golden_outputs(model)
    assert got["ids"] == golden["ids"], f"token ids drifted; {hint}"
    for key in golden:
        if key.startswith("decoded_steps"):
            np.testing.assert_allclose(
                np.asarray(got[key]), np.asarray(golden[key]), rtol=0, atol=1e-5, err_msg=f"{key}; {hint}"
            )


def test_golden_input_is_fixed():
    x = _load_make_golden().golden_input(2, 3, 2)
    expected = 0.8 * np.sin(
        0.15 * np.array([1, 2])[None, None] * np.arange(3)[None, :, None]
        + 0.7 * np.arange(2)[:, None, None]
        + 0.3 * np.arange(2)[None, None]
    )
    expected = expected * np.cos(0.05 * np.arange(2)[:, None, None] * np.arange(3)[None, :, None])
    np.testing.assert_allclose(x.numpy(), expected, atol=1e-6)
