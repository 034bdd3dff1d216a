"""The linear code (catok.lincode): fitting, the grid, the model that uses it, and its saved state."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from catok import CATokTokenizer, get_preset
from catok.config import CATokConfig, QuantizerConfig
from catok.lincode import LinearCodeState, fit_linear_code
from catok.lincode.fit import COMPAND
from catok.lincode.grid import compand
from catok.model import CATokModel


def _lincode_config(num_tokens=6, numbers=3, codebook_size=256, action_dim=3, horizon=10):
    cfg = get_preset("small-lin").model.replace(action_dim=action_dim, horizon=horizon, num_tokens=num_tokens)
    q = dataclasses.replace(cfg.quantizer, code_dim=numbers, codebook_size=codebook_size)
    return cfg.replace(quantizer=q)


def _smooth_chunks(n=600, seed=1, horizon=10, dims=3):
    gen = np.random.default_rng(seed)
    t = np.linspace(0, 1, horizon)[None, :, None]
    return np.tanh(gen.normal(size=(n, 1, dims)) + gen.normal(size=(n, 1, dims)) * t
                   + 0.3 * gen.normal(size=(n, horizon, dims)) * 0.2).astype(np.float32)


def _fitted(cfg, x, discrete_dims=(), margin=0.0):
    q = cfg.quantizer
    state = fit_linear_code(torch.from_numpy(x), cfg.num_tokens, q.code_dim, q.codebook_size, discrete_dims,
                            margin)
    torch.manual_seed(0)
    return state, CATokModel(cfg, state)


def _linear_grid_code(x, levels, groups, stages, tail=1e-3, margin=0.0, compand=COMPAND):
    """The linear code by hand (numpy, float64): principal components, the ones of most variance on
    the numbers with most levels, each on a uniform grid of L^S cells over its [q_tail, q_1-tail]
    (widened by the margin), the grid's number s companded into (-1, 1): s up to ``start``, beyond
    it start + (1 - start) tanh((|s| - start) / scale) (None: clipped).
    ``levels``: the d levels of every latent, or (token_levels) one tuple per latent."""
    import numpy as np

    def squash(s):
        if compand is None:
            return np.clip(s, -1, 1)
        start, scale = compand
        a = np.abs(s)
        return np.where(a <= start, s, np.sign(s) * (start + (1 - start) * np.tanh((a - start) / scale)))

    def unsquash(z):
        if compand is None:
            return z
        start, scale = compand
        a = np.abs(z)
        return np.where(a <= start, z, np.sign(z) * (start + scale * np.arctanh(np.clip((a - start) / (1 - start), 0, 1 - 1e-12))))

    flat = x.reshape(len(x), -1).astype(np.float64)
    mean = flat.mean(0)
    _, _, vt = np.linalg.svd(flat - mean, full_matrices=False)
    per_slot = [n for row in levels for n in row] if isinstance(levels[0], tuple) else list(levels) * groups
    slots = sorted((s for s in range(len(per_slot)) if per_slot[s] > 1), key=lambda s: (-per_slot[s], s))
    out = np.tile(mean, (len(x), 1))
    for rank, slot in enumerate(slots[: len(vt)]):
        c = (flat - mean) @ vt[rank]
        lo, hi = np.quantile(c, tail), np.quantile(c, 1 - tail)
        lo, hi = lo - margin * (hi - lo), hi + margin * (hi - lo)
        z = squash(2 * (c - lo) / (hi - lo) - 1)
        cells = per_slot[slot] ** stages
        j = np.minimum(np.floor((z + 1) / 2 * cells), cells - 1)
        zq = unsquash(2 * (j + 0.5) / cells - 1)
        out += np.outer(zq * (hi - lo) / 2 + (hi + lo) / 2, vt[rank])
    return out.reshape(x.shape)


def test_linear_code_starts_as_the_linear_grid_code_by_hand():
    """Before any training step the tokenizer encodes and decodes (1 step, plain and lean) exactly as
    the principal components on the allocated per-token grid, computed here independently."""
    x = _smooth_chunks()
    cfg = _lincode_config()
    state, model = _fitted(cfg, x)
    levels = state.token_levels
    assert len(levels) == 6 and all(math.prod(row) <= 256 for row in levels)
    assert state.info["components"] == sum(n > 1 for row in levels for n in row)
    want = _linear_grid_code(x, levels, groups=6, stages=1)
    model.eval()
    with torch.no_grad():
        ids = model.encode(torch.from_numpy(x))
        for lean in (False, True):
            got = model._decode(ids, 1, None, None, lean).numpy()  # before the clamp and projection
            assert np.abs(got - want).max() < 1e-4, lean
            # decode() clamps and moves into the cells: no chunk farther from x than the clipped read
            out = model.decode(ids, 1, lean=lean).numpy()
            far = np.linalg.norm((out - x).reshape(len(x), -1), axis=1)
            assert (far <= np.linalg.norm((np.clip(want, -1, 1) - x).reshape(len(x), -1), axis=1) + 1e-5).all()
    # The allocated code is finer than the same bits as fixed levels (8, 8, 4) on every token.
    fixed = _linear_grid_code(x, (8, 8, 4), groups=6, stages=1)
    assert ((want - x) ** 2).mean() < ((fixed - x) ** 2).mean()
    # A margin widens every component's grid: the start is the by-hand code on the wider ranges.
    wide_state, wide = _fitted(cfg, x, margin=0.25)
    wide.eval()
    with torch.no_grad():
        got = wide._decode(wide.encode(torch.from_numpy(x)), 1, None, None, False).numpy()
    want_wide = _linear_grid_code(x, wide_state.token_levels, groups=6, stages=1, margin=0.25)
    assert np.abs(got - want_wide).max() < 1e-4
    assert np.abs(want_wide - want).max() > 1e-3  # a different grid
    with pytest.raises(ValueError, match=r"margin must be in \[0, 1\], got 2"):
        fit_linear_code(torch.from_numpy(x), 6, 3, 256, margin=2)


def test_grid_ids_and_midpoints_by_hand_and_every_id_decodes():
    """Each token is its own latent with its own levels; a number of one level is always 0."""
    from catok.lincode.grid import grid_ids, value_tables

    values, book, levels, place = value_tables(((8, 2), (4, 1)), codebook_size=16)
    z = torch.tensor([[[0.3, -0.9], [-0.6, 0.8]]])  # (B=1, K=2, d=2)
    ids = grid_ids(z, levels, place)
    # token 0: u = (0.65, 0.05) -> digits (5, 0) of levels (8, 2) -> 5 + 8 * 0; token 1: u = 0.2 -> 0.
    assert ids.tolist() == [[5, 0]]
    got = values[book, ids]
    want = torch.tensor([[[2 * 5.5 / 8 - 1, 2 * 0.5 / 2 - 1], [2 * 0.5 / 4 - 1, 0.0]]], dtype=torch.float64)
    assert torch.allclose(got, want)
    every = torch.arange(16)[:, None].repeat(1, 2)  # ids 0..15 on both tokens (beyond 4: wraps)
    v = values[book, every]
    assert torch.isfinite(v).all() and bool((v[:, 1, 1] == 0).all()) and float(v.abs().max()) < 1


def test_fitted_layers_are_buffers_and_only_the_networks_train():
    """The encoding map and the read are buffers built from the fitted state (not parameters held
    still): a training step moves phi and the flow decoder, never the ids; the fitted layers are
    not in the weights file; there is no encoder."""
    x = _smooth_chunks(n=200)
    cfg = _lincode_config()
    state, model = _fitted(cfg, x)
    names = {n for n, _ in model.named_parameters()}
    assert model.encoder is None and not any(n.startswith("encoder.") for n in names)
    assert {n for n in names if n.startswith("quantizer.")} == {"quantizer.proj_out.weight",
                                                                 "quantizer.proj_out.bias"}
    fitted = ("enc_w", "enc_b", "read_w", "read_b", "codebook", "levels", "token_book", "place")
    assert not any(f"quantizer.{b}" in model.state_dict() for b in fitted)
    xt = torch.from_numpy(x)
    ids_before = model.encode(xt)
    buffers = {b: getattr(model.quantizer, b).clone() for b in fitted}
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    model.train()
    for _ in range(3):
        opt.zero_grad()
        model.loss(xt[:64]).loss.backward()
        opt.step()
    assert all(torch.equal(getattr(model.quantizer, b), v) for b, v in buffers.items())
    assert torch.equal(model.encode(xt), ids_before)
    assert float(model.quantizer.proj_out.weight.grad.abs().sum()) > 0


def test_linear_code_configs_and_states_are_checked():
    x = _smooth_chunks(n=100)
    cfg = _lincode_config()
    state, _ = _fitted(cfg, x)
    with pytest.raises(ValueError, match="built from its fitted state"):
        CATokModel(cfg)
    with pytest.raises(ValueError, match="decoder.prediction must be 'data', got 'velocity'"):
        CATokModel(cfg.replace(decoder=dataclasses.replace(cfg.decoder, prediction="velocity")), state)
    with pytest.raises(ValueError, match="has 6 tokens of 3 numbers; the config has K = 8"):
        CATokModel(cfg.replace(num_tokens=8), state)
    with pytest.raises(ValueError, match="kind='linear' quantizes each number on a fixed grid"):
        QuantizerConfig(kind="linear")
    with pytest.raises(ValueError, match="lincode is the fitted state of quantizer.kind='linear'"):
        CATokModel(get_preset("tiny").model, state)
    with pytest.raises(ValueError, match=r"chunks \(N >= 2, H, D\), got shape \(1, 10, 3\)"):
        fit_linear_code(torch.from_numpy(x[:1]), 6, 3, 256)
    with pytest.raises(ValueError, match=r"discrete_dims \[3\] must be below the 3 action dims"):
        fit_linear_code(torch.from_numpy(x), 6, 3, 256, discrete_dims=[3])
    assert CATokConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    assert cfg.with_num_tokens(9).num_tokens == 9  # fitted again for the new K by catok train


def test_old_small_lin_folders_are_refused_with_what_to_do():
    """Before its fitted state moved beside the normalizer, a linear code kept it in config.json: such
    a folder is refused; the fields at their off values (every other old folder) load."""
    old = get_preset("small-rvq").model.to_dict()
    off = {"linear_code": False, "linear_code_margin": 0.0, "token_levels": [], "allocate_levels": False,
           "discrete_patterns": False, "discrete_dims": []}
    loaded = CATokConfig.from_dict({**old, "quantizer": {**old["quantizer"], **off}})
    assert loaded == get_preset("small-rvq").model
    lin = {**off, "linear_code": True, "allocate_levels": True, "token_levels": [[4096, 1, 1, 1, 1]] * 16}
    with pytest.raises(ValueError, match=r"quantizer.linear_code: .*older catok.*Retrain the tokenizer"):
        CATokConfig.from_dict({**old, "quantizer": {**old["quantizer"], **lin}})


def test_allocate_token_levels_matches_the_exhaustive_optimum_and_fills_every_token():
    """On uniform coefficients (convex errors) the greedy allocation of one 6-bit token is the best
    of every split of the bits; levels are powers of two, most first, within the vocabulary."""
    import itertools

    import numpy as np

    from catok.lincode.allocation import allocate_token_levels, grid_errors

    gen = np.random.default_rng(0)
    coef = gen.uniform(-1, 1, size=(4000, 3)) * np.array([4.0, 1.5, 0.7])
    lo, hi = coef.min(0), coef.max(0)
    levels = allocate_token_levels(coef, lo, hi, num_tokens=1, slots=3, codebook_size=64)
    err = grid_errors(coef, lo, hi, 6)
    best = min((b for b in itertools.product(range(7), repeat=3) if sum(b) == 6),
               key=lambda b: sum(err[i, bi] for i, bi in enumerate(b)))
    assert levels == (tuple(sorted((2**b for b in best), reverse=True)),)
    assert math.prod(levels[0]) == 64
    # More tokens: every token's bits are spent, on at most `slots` numbers each.
    coef = gen.normal(size=(4000, 40)) * np.geomspace(3.0, 0.01, 40)
    lo, hi = np.quantile(coef, 1e-3, 0), np.quantile(coef, 1 - 1e-3, 0)
    levels = allocate_token_levels(coef, lo, hi, num_tokens=6, slots=4, codebook_size=4096)
    assert len(levels) == 6 and all(len(row) == 4 for row in levels)
    assert all(math.prod(row) == 4096 and list(row) == sorted(row, reverse=True) for row in levels)
    assert all(n & (n - 1) == 0 for row in levels for n in row)
    # Too few numbers per token for the bits: at most 2 components of at most 12 bits each per token.
    levels = allocate_token_levels(coef[:, :1].repeat(8, 1), lo[:1].repeat(8), hi[:1].repeat(8),
                                   num_tokens=2, slots=2, codebook_size=4096)
    assert all(sum(n > 1 for n in row) <= 2 for row in levels)
    with pytest.raises(ValueError, match=r"coefficients \(N >= 2, n >= 1\), got shape \(5,\)"):
        allocate_token_levels(np.zeros(5), lo, hi, 2, 2, 4096)
    with pytest.raises(ValueError, match="codebook_size must be >= 2"):
        allocate_token_levels(coef, lo, hi, 2, 2, 1)


def _pattern_chunks(n=400, seed=0):
    """(n, 10, 3) normalized chunks: 2 smooth dims and a binary gripper (dim 2) that switches at most
    once, at a random step."""
    import numpy as np

    gen = np.random.default_rng(seed)
    t = np.linspace(0, 1, 10)[None, :]
    smooth = np.tanh(gen.normal(size=(n, 1, 2)) + gen.normal(size=(n, 1, 2)) * t[..., None])
    start = gen.choice([-1.0, 1.0], size=(n, 1))
    switch = gen.integers(1, 20, size=(n, 1))  # >= 10: no switch in the chunk
    grip = np.where(np.arange(10)[None, :] < switch, start, -start)
    return np.concatenate([smooth, grip[..., None]], axis=2).astype(np.float32)


def test_pattern_token_codes_the_discrete_dims_exactly_and_the_rest_linearly():
    """Token 0 is the index of the chunk's gripper pattern in the table (most frequent first), and
    decoding writes it back exactly; the other tokens are the linear code of the other dims."""
    x = _pattern_chunks()
    cfg = _lincode_config(num_tokens=4)
    state, model = _fitted(cfg, x, discrete_dims=[2])
    assert state.discrete_dims == (2,) and state.token_levels[0] == (256, 1, 1)
    assert len(state.token_levels) == 4
    # Patterns: 2 starts x (9 switch steps + no switch) = 20 distinct, all kept.
    info = state.info
    assert (info["patterns"], info["patterns_kept"], info["pattern_coverage"]) == (20, 20, 1.0)
    grips = x[:, :, 2]
    uniq, counts = np.unique(grips, axis=0, return_counts=True)
    assert np.array_equal(state.patterns[0, :, 0].numpy(), uniq[counts.argmax()])
    assert float(model.quantizer.enc_w.view(-1, 10, 3)[:, :, 2].abs().max()) < 1e-6
    model.eval()
    with torch.no_grad():
        ids = model.encode(torch.from_numpy(x))
        table = state.patterns[:, :, 0].numpy()
        assert np.array_equal(table[ids[:, 0].numpy()], grips)
        for lean in (False, True):
            got = model.decode(ids, 1, lean=lean).numpy()
            assert np.array_equal(got[:, :, 2], grips), lean
        # The other dims are the linear code of those dims alone (their principal components).
        other = x.copy()
        other[:, :, 2] = 0
        want = _linear_grid_code(other, state.token_levels[1:], groups=3, stages=1)
        got = model._decode(ids, 1, None, None, False).numpy()  # before the clamp and projection
        assert np.abs(got[:, :, :2] - want[:, :, :2]).max() < 1e-4
        # Token 0 left out (prefix decoding): the dims are the network's, not a pattern.
        keep = torch.ones_like(ids, dtype=torch.bool)
        keep[:, 0] = False
        masked = model.decode(ids, 1, keep=keep).numpy()
        assert not np.array_equal(masked[:, :, 2], grips)
        # Every id decodes.
        assert torch.isfinite(model.decode(torch.full((2, 4), 255), 1)).all()


def test_a_token_left_out_reads_as_the_middle_of_its_grid():
    """Prefix decoding and annealing: a masked token's numbers read as 0, its components' midpoints,
    so the linear read of a prefix is the code of the kept tokens alone."""
    x = _smooth_chunks(n=300)
    cfg = _lincode_config()
    state, model = _fitted(cfg, x)
    model.eval()
    ids = model.encode(torch.from_numpy(x[:8]))
    values = model.quantizer.values(ids)
    keep = torch.zeros_like(ids, dtype=torch.bool)
    keep[:, :2] = True
    prefix = model.quantizer.read(values, keep).double()
    half, mid = (state.hi - state.lo) / 2, (state.hi + state.lo) / 2
    want = state.mean.clone() + (state.components * mid[:, None]).sum(0)
    want = want.repeat(8, 1)
    for j, slot in enumerate(state.slots):
        if slot // cfg.quantizer.code_dim < 2:
            v = values[:, slot // 3, slot % 3].double()
            want += (v * half[j])[:, None] * state.components[j]
    torch.testing.assert_close(prefix.flatten(1), want, atol=1e-5, rtol=0)


def _tiny_small_lin(action_dim, num_tokens, steps):
    """``small-lin`` at width 32 with 1 decoder layer, for a few training steps."""
    preset = get_preset("small-lin")
    cfg = preset.model.replace(action_dim=action_dim, width=32).with_num_tokens(num_tokens)
    cfg = cfg.replace(decoder=dataclasses.replace(cfg.decoder, depth=1))
    tcfg = preset.train.replace(steps=steps, eval_every=steps, save_every=steps, log_every=1, warmup_steps=1)
    return cfg, tcfg


def test_small_lin_trains_saves_the_state_beside_the_normalizer_and_round_trips(mt10, tmp_path):
    """train() fits the linear code before step 1 (its first loss and held-out error are already far
    below the learned path's), saves it in lincode.json / lincode.safetensors (not config.json), and the saved
    tokenizer encodes and decodes as the trained one; K = 15 (odd) is fine."""
    from catok.data.episodes import ChunkDataset
    from catok.train import train

    cfg, tcfg = _tiny_small_lin(mt10.action_dim, 15, steps=6)
    res = train(mt10, cfg, tcfg, tmp_path / "lin", progress=False)
    for folder in (res.out_dir, res.out_dir / "checkpoint"):
        assert (folder / "lincode.json").is_file() and (folder / "lincode.safetensors").is_file()
    saved = json.loads((res.out_dir / "lincode.json").read_text())
    assert len(saved["token_levels"]) == 15
    assert sum(round(np.log2(math.prod(row))) for row in saved["token_levels"]) == 15 * 12
    assert "token_levels" not in json.loads((res.out_dir / "config.json").read_text())["quantizer"]
    rvq = get_preset("small-rvq").model.replace(action_dim=mt10.action_dim, width=32)
    learned = train(mt10, rvq, tcfg, tmp_path / "rvq", progress=False)
    assert res.history[0]["l_fm"] < learned.history[0]["l_fm"]
    assert res.history[-1]["val_mse_steps1"] < 0.25 * learned.history[-1]["val_mse_steps1"]
    tok = CATokTokenizer.from_pretrained(res.out_dir)
    a, b = tok.model.lincode, res.tokenizer.model.lincode
    assert (a.token_levels, a.discrete_dims, a.slots, a.refine) == (b.token_levels, b.discrete_dims, b.slots,
                                                                    b.refine)
    assert a.refine and a.info["coarse_tokens"] == 8  # the preset's first 8 tokens are a code of their own
    assert all(torch.equal(getattr(a, n), getattr(b, n)) for n in ("mean", "components", "lo", "hi"))
    chunks = ChunkDataset(mt10, np.arange(3), 20).chunks()[:16]
    ids = tok.encode(chunks)
    assert ids.shape == (16, 15) and np.array_equal(ids, res.tokenizer.encode(chunks))
    np.testing.assert_allclose(tok.decode(ids), res.tokenizer.decode(ids), atol=1e-5)
    (res.out_dir / "lincode.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="without its fitted state: lincode.safetensors missing"):
        CATokTokenizer.from_pretrained(res.out_dir)


def test_pattern_token_trains_saves_and_round_trips(tmp_path):
    """train() finds the discrete dims (discrete_levels), makes token 0 their pattern, saves the
    table beside the normalizer; the reloaded tokenizer decodes the gripper of held-in chunks
    exactly; resuming reads the state back from the checkpoint."""
    from catok.card import model_card
    from catok.data.episodes import ChunkDataset
    from catok.data.synthetic import generate
    from catok.train import train

    data = generate("joint", num_episodes=6, seed=0, mean_length=80)
    cfg, tcfg = _tiny_small_lin(data.action_dim, 9, steps=4)
    res = train(data, cfg, tcfg.replace(steps=4), tmp_path / "pat", progress=False, stop_after=2)
    res = train(data, cfg, tcfg, tmp_path / "pat", progress=False, resume=True)
    saved = LinearCodeState.load(res.out_dir)
    assert saved.discrete_dims == (7,) and saved.token_levels[0] == (4096, 1, 1, 1, 1)
    tok = CATokTokenizer.from_pretrained(res.out_dir)
    chunks = ChunkDataset(data, np.asarray(res.split["train"]), 20).chunks()[::7]  # their patterns are kept
    ids = tok.encode(chunks)
    assert np.array_equal(ids, res.tokenizer.encode(chunks))
    out = tok.decode(ids)
    np.testing.assert_allclose(out, res.tokenizer.decode(ids), atol=1e-5)
    np.testing.assert_allclose(out[:, :, 7], chunks[:, :, 7], atol=1e-5)
    card = model_card(tok)
    assert "token 0 the pattern of the discrete dims [7]" in card and "in 8 tokens" in card


@pytest.mark.parametrize("num_steps", [1, 10])
def test_lean_decoding_equals_plain_with_the_fixed_read(num_steps):
    """The lean path adds the linear read at every Euler step as the plain one does, with the
    annealing mask and a keep mask (prefix decoding), on random network weights."""
    x = _pattern_chunks(n=200)
    cfg = _lincode_config(num_tokens=4)
    _, model = _fitted(cfg, x, discrete_dims=[2])
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.1 * torch.randn_like(p))
    model.eval()
    ids = torch.randint(0, 256, (6, 4), generator=torch.Generator().manual_seed(1))
    keep = torch.arange(4)[None] < (1 + torch.arange(6) % 4)[:, None]
    with torch.no_grad():
        for kw in ({}, {"keep": keep}):
            plain = model.decode(ids, num_steps, lean=False, **kw)
            lean = model.decode(ids, num_steps, lean=True, **kw)
            assert float(plain.abs().max()) > 0.05
            assert float((plain - lean).abs().max()) <= 1e-5, kw


def test_more_euler_steps_keep_the_linear_decode():
    """Multi-step decoding: a token that conditional annealing masks at t reads the numbers of the
    chunk the flow state implies, so with the network's own output zero (as at init) every Euler
    step's estimate is the whole linear decode and 10 steps return what 1 step does. Reading the
    masked tokens as their grid's middle instead (no estimate) loses the first tokens by t = 0.9."""
    x = _smooth_chunks(n=300)
    cfg = _lincode_config(num_tokens=6)
    _, model = _fitted(cfg, x)
    model.eval()
    ids = model.encode(torch.from_numpy(x[:16]))
    with torch.no_grad():
        one = model.decode(ids, 1, lean=False)
        for lean in (False, True):
            torch.testing.assert_close(model.decode(ids, 10, lean=lean), one, atol=1e-5, rtol=0)
        middle = model.fixed_read(ids)
        full = middle(None)  # the linear decode of every token (before the clamp)
        late = torch.full((1,), 0.9)
        x_t = late * full  # the state at t = 0.9 on the straight path from x_0 = 0
        anchored = model.fixed_read(ids, None, model.anchor(x_t, late, torch.zeros_like(full)))
        active = model.decoder.active_tokens(late)
        assert int(active.sum()) < cfg.num_tokens
        torch.testing.assert_close(anchored(active), full, atol=1e-5, rtol=0)
        assert float((middle(active) - full).abs().max()) > 0.05


def test_chunks_beyond_the_training_range_are_counted_and_warned(caplog):
    """A chunk whose principal components leave their grid (the training range plus the margin) is
    coded on the grid's outer cells: encode counts it and warns; chunks inside the range raise
    nothing."""
    from catok.normalize import QuantileNormalizer

    x = 0.5 * _smooth_chunks(n=300)
    cfg = _lincode_config()
    _, model = _fitted(cfg, x, margin=0.1)
    tok = CATokTokenizer(cfg, QuantileNormalizer.fit(x.reshape(-1, 3)), model)
    raw = tok.normalizer.unnormalize(torch.from_numpy(x[:64])).numpy()
    with caplog.at_level("WARNING", logger="catok.tokenizer"):
        tok.encode(raw)
    assert tok.beyond_grid == {"chunks": 64, "beyond": 0} and not caplog.records
    far = torch.from_numpy(x[:8]).clone()
    far[:3] = 0.98  # every dim near the clip bound: far beyond where the training chunks go
    assert tok.beyond_grid_count(far) == 3
    with caplog.at_level("WARNING", logger="catok.tokenizer"):
        tok.encode(tok.normalizer.unnormalize(far).numpy())
    assert tok.beyond_grid == {"chunks": 72, "beyond": 3}
    assert "3 of 8 chunks lie beyond the training range of the linear code" in caplog.text


def test_a_chunk_beyond_the_grid_is_coded_on_outer_cells_rather_than_clipped(tmp_path):
    """With ``compand`` (the default fit) a component beyond its grid falls on outer cells that grow
    with the distance: chunks pushed beyond the training range read back nearer to themselves than
    the clipped code of the same fit reads them, chunks whose components stay within the linear part
    get the same ids from both, and a state saved without ``compand`` loads as the clipped code."""
    from catok.lincode.grid import expand

    s = torch.linspace(-3, 3, 601, dtype=torch.float64)
    z = compand(s, *COMPAND)
    assert (z.diff() > 0).all() and z.abs().max() < 1.0
    torch.testing.assert_close(expand(z, *COMPAND), s)
    assert expand(torch.tensor([-1.0, 1.0]), *COMPAND).isinf().all()
    x = torch.from_numpy(_smooth_chunks(n=600))
    cfg = _lincode_config()
    q = cfg.quantizer
    codes = {}
    for name, comp in (("compand", COMPAND), ("clip", None)):
        state = fit_linear_code(x, cfg.num_tokens, q.code_dim, q.codebook_size, (), 0.1, compand=comp)
        codes[name] = CATokModel(cfg, state).eval().quantizer
    wide, clip = codes["compand"], codes["clip"]
    assert wide.state.compand == COMPAND and clip.state.compand is None
    st = wide.state
    step = (st.hi[0] - st.lo[0]).float() * st.components[0].float().view(x.shape[1:])
    far = x[:50] + 0.6 * step  # component 0 moved by 0.6 of its range
    with torch.no_grad():
        s0 = F.linear(far.flatten(1).float(), wide.comp_enc_w, wide.comp_enc_b)[:, 0]
        out = s0 > 1.2  # well beyond its grid (1 = the training range plus the margin)
        assert out.sum() >= 15 and wide.beyond_grid(far)[out].all()

        def error(code, chunks):
            ids = code.ids(chunks)
            return (code.read(code.values(ids), None) - chunks).flatten(1).norm(dim=1)

        assert (error(wide, far[out]) < error(clip, far[out]) - 1e-3).all()
        s_all = F.linear(x.flatten(1).float(), wide.comp_enc_w, wide.comp_enc_b).abs().amax(1)
        inner = s_all <= COMPAND[0]
        assert inner.sum() > 100
        assert torch.equal(wide.ids(x[inner]), clip.ids(x[inner]))
    clip.state.save(tmp_path)
    assert "compand" not in json.loads((tmp_path / "lincode.json").read_text())
    assert LinearCodeState.load(tmp_path).compand is None
    st.save(tmp_path)
    assert LinearCodeState.load(tmp_path).compand == COMPAND
    for bad in ((1.5, 0.5), (0.9, "wide"), (0.9,)):
        with pytest.raises(ValueError, match="compand must be"):
            dataclasses.replace(st, compand=bad)


def test_a_decoder_that_does_not_beat_the_linear_start_is_not_published(mt10, tmp_path):
    """keep_best counts step 0, the linear start: a destructive learning rate makes every trained
    step worse on the validation chunks, so the start is published and decodes as a fresh model's
    linear read."""
    from catok.data.episodes import ChunkDataset
    from catok.train import train

    cfg, tcfg = _tiny_small_lin(mt10.action_dim, 12, steps=4)
    broken = tcfg.replace(eval_every=2, lr=30.0, warmup_steps=0)
    res = train(mt10, cfg, broken, tmp_path / "broken", progress=False)
    assert res.best_step == 0
    fresh = CATokModel(cfg, res.tokenizer.model.lincode).eval()
    ids = torch.from_numpy(res.tokenizer.encode(ChunkDataset(mt10, np.arange(3), 20).chunks()[:16]))
    with torch.no_grad():
        np.testing.assert_allclose(res.tokenizer.model.decode(ids).numpy(), fresh.decode(ids).numpy(), atol=1e-6)


def test_encode_in_eval_mode_gives_the_bottleneck_ids_and_tracks_no_usage():
    """The eval-mode encode skips the embeddings and the usage statistics: the same ids as the
    bottleneck's forward; training-mode encodes still count code usage."""
    cfg, _ = _tiny_small_lin(4, 8, steps=1)
    x = torch.rand(64, cfg.horizon, 4) * 2 - 1
    state = fit_linear_code(x, 8, cfg.quantizer.code_dim, cfg.quantizer.codebook_size, (), 0.1)
    model = CATokModel(cfg, state).eval()
    ids = model.encode(x)
    assert torch.equal(ids, model.quantizer(x).indices)
    assert float(model.quantizer.ema_count.sum()) == 0.0
    model.train()
    assert torch.equal(model.encode(x), ids) and float(model.quantizer.ema_count.sum()) > 0


def _read_error(model, x, k=None):
    """Mean squared error of the linear read of the first k tokens (all: None) of chunks x."""
    ids = model.encode(x)
    keep = None if k is None else (torch.arange(ids.shape[1])[None] < k).expand_as(ids)
    return float((model.quantizer.read(model.quantizer.values(ids), keep) - x).pow(2).mean())


def test_a_refined_code_starts_with_a_code_of_its_own_and_each_token_refines_it():
    """coarse_tokens = 3 of K = 8: the first 3 tokens read as well as a code of 3 tokens alone, the
    whole as well as a code of 8 in one allocation, and the error falls with every token kept."""
    x = torch.from_numpy(_smooth_chunks(n=800, dims=4))
    train, held = x[:600], x[600:]

    def model(k, coarse):
        cfg = _lincode_config(num_tokens=k, numbers=3, codebook_size=256, action_dim=4)
        state = fit_linear_code(train, k, 3, 256, coarse_tokens=coarse)
        return state, CATokModel(cfg, state).eval()

    state, refined = model(8, 3)
    assert state.refine and state.info["coarse_tokens"] == 3
    errors = [_read_error(refined, held, k) for k in range(1, 9)]
    assert all(b < a for a, b in zip(errors, errors[1:])), errors
    assert errors[2] <= 1.05 * _read_error(model(3, 0)[1], held)
    assert errors[-1] <= 1.05 * _read_error(model(8, 0)[1], held)
    with pytest.raises(ValueError, match="coarse_tokens must be an int >= 0"):
        fit_linear_code(train, 8, 3, 256, coarse_tokens=-1)
    with pytest.raises(ValueError, match="coarse_tokens=4 needs kind='linear'"):
        QuantizerConfig(coarse_tokens=4)


def test_the_digits_of_a_refined_component_are_one_nested_grid():
    """A component coded by a coarse digit of L1 levels and a further one of L2 reads as the
    midpoint of its cell on one grid of L1 x L2 levels (of the companded value); without the further digit, as the middle
    of its coarse cell."""
    x = torch.from_numpy(_smooth_chunks(n=600, dims=4))
    cfg = _lincode_config(num_tokens=8, numbers=3, codebook_size=256, action_dim=4)
    state = fit_linear_code(x, 8, 3, 256, coarse_tokens=3)
    code = CATokModel(cfg, state).eval().quantizer
    j, fine = state.refine[0]
    coarse = state.slots[j]
    l1, l2 = (state.token_levels[s // 3][s % 3] for s in (coarse, fine))
    half, mid = (state.hi[j] - state.lo[j]) / 2, (state.hi[j] + state.lo[j]) / 2
    u = compand(((x.double().flatten(1) - state.mean) @ state.components[j] - mid) / half, *state.compand)
    with torch.no_grad():
        values = code.values(code.ids(x)).flatten(1).double()
    both = values[:, coarse] + values[:, fine] / l1
    cells = l1 * l2
    want = 2 * (torch.minimum(((u + 1) / 2 * cells).floor(), torch.tensor(cells - 1.0)) + 0.5) / cells - 1
    torch.testing.assert_close(both, want, atol=1e-5, rtol=0)
    want1 = 2 * (torch.minimum(((u + 1) / 2 * l1).floor(), torch.tensor(l1 - 1.0)) + 0.5) / l1 - 1
    torch.testing.assert_close(values[:, coarse], want1, atol=1e-5, rtol=0)


def test_more_euler_steps_keep_the_linear_decode_of_a_refined_code():
    """The fixed read with refinement: an annealed digit carries what the kept digits of its
    component leave of the estimate, so 10 Euler steps still return what 1 step does."""
    x = _smooth_chunks(n=300)
    cfg = _lincode_config(num_tokens=8)
    q = cfg.quantizer
    state = fit_linear_code(torch.from_numpy(x), 8, q.code_dim, q.codebook_size, coarse_tokens=3)
    assert state.refine
    torch.manual_seed(0)
    model = CATokModel(cfg, state).eval()
    ids = model.encode(torch.from_numpy(x[:16]))
    with torch.no_grad():
        one = model.decode(ids, 1, lean=False)
        for lean in (False, True):
            torch.testing.assert_close(model.decode(ids, 10, lean=lean), one, atol=1e-5, rtol=0)


def test_the_prefix_view_is_a_tokenizer_of_the_first_tokens(tmp_path):
    """CATokTokenizer.prefix(k): k ids per chunk, decoded as prefix_decode decodes them, saved as the
    folder plus prefix.json and loaded back as the view by load_tokenizer."""
    from catok.baselines import load_tokenizer
    from catok.normalize import QuantileNormalizer

    x = _smooth_chunks(n=300)
    cfg = _lincode_config(num_tokens=8)
    q = cfg.quantizer
    norm = QuantileNormalizer.fit(x.reshape(-1, 3))
    state = fit_linear_code(norm.normalize(torch.from_numpy(x)), 8, q.code_dim, q.codebook_size, coarse_tokens=3)
    tok = CATokTokenizer(cfg.replace(quantizer=dataclasses.replace(q, coarse_tokens=3)), norm,
                         CATokModel(cfg, state).eval())
    assert tok.coarse_tokens == 3
    view = tok.prefix()
    ids = view.encode(x[:6])
    assert ids.shape == (6, 3) and view.num_tokens == 3 and view.vocab_size == tok.vocab_size
    np.testing.assert_array_equal(ids, tok.encode(x[:6])[:, :3])
    np.testing.assert_allclose(view.decode(ids), tok.prefix_decode(tok.encode(x[:6]), 3), atol=1e-6)
    loaded = load_tokenizer(view.save_pretrained(tmp_path / "view"))
    assert loaded.num_tokens == 3
    np.testing.assert_allclose(loaded.decode(ids), view.decode(ids), atol=1e-6)
    assert CATokTokenizer.from_pretrained(tmp_path / "view").num_tokens == 8
    with pytest.raises(ValueError, match="expected 3 tokens per chunk, got 8"):
        view.decode(tok.encode(x[:2]))
    with pytest.raises(ValueError, match=r"k in \[1, 8\] tokens, got 9"):
        tok.prefix(9)
    # The processor (and so AutoProcessor, LeRobot's step) takes the view as it takes any tokenizer.
    from catok.processor import CATokProcessor

    proc = CATokProcessor(view)
    out = CATokProcessor.from_pretrained(proc.save_pretrained(tmp_path / "proc"))
    assert out.num_tokens == 3 and out(x[:6], return_tensors="np").tolist() == ids.tolist()
    np.testing.assert_allclose(out.decode(ids), view.decode(ids), atol=1e-6)


def test_decoding_moves_into_the_ids_cells_and_no_chunk_gets_farther_from_its_truth():
    """LinearCode.project: every chunk with the ids (its truth too, beyond the grid or not, with any
    prefix kept) is left where it is; a decoder whose output strays from the cells is brought back,
    each chunk no farther from its truth than the plain decode (1 and 10 steps), most nearer."""
    x = torch.from_numpy(_smooth_chunks(n=400, dims=4))
    cfg = _lincode_config(num_tokens=8, numbers=3, codebook_size=256, action_dim=4)
    state = fit_linear_code(x[:300], 8, 3, 256, margin=0.0, coarse_tokens=3)
    torch.manual_seed(0)
    model = CATokModel(cfg, state).eval()
    held = torch.cat([x[300:], (1.5 * x[300:320]).clamp(-1, 1)])  # the last 20 partly beyond the grid
    code = model.quantizer
    assert bool(code.beyond_grid(held[-20:]).any())
    ids = model.encode(held)
    for k in (None, 1, 3, 5):
        keep = None if k is None else (torch.arange(8)[None] < k).expand_as(ids)
        torch.testing.assert_close(code.project(held, code.cell_bounds(ids, keep)), held, atol=1e-5, rtol=0)
    with torch.no_grad():
        for p in model.decoder.parameters():  # a decoder whose correction leaves the cells
            p.add_(0.05 * torch.randn_like(p))
        for steps in (1, 10):
            raw = code.write_patterns(model._decode(ids, steps, None, None, False), ids, None).clamp(-1, 1)
            out = model.decode(ids, steps, lean=False)
            before = (raw - held).flatten(1).norm(dim=1)
            after = (out - held).flatten(1).norm(dim=1)
            assert bool((after <= before + 1e-5).all()), (after - before).max()
            assert float((after < before - 1e-6).float().mean()) > 0.5
            assert out.abs().max() <= 1.0
