import json

import pytest
import torch

from catok.config import QuantizerConfig
from catok.quantizer import FactorizedVQ


def make_vq(l2_normalize=False, **kw) -> FactorizedVQ:
    cfg = QuantizerConfig(
        codebook_size=4,
        code_dim=2,
        ema_decay=0.9,
        dead_code_threshold=0.05,
        dead_code_reset_count=0.5,
        l2_normalize=l2_normalize,
        **kw,
    )
    vq = FactorizedVQ(width=3, config=cfg)
    with torch.no_grad():
        vq.codebook.copy_(torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [5.0, 5.0]]))
        vq.ema_count.copy_(torch.tensor([1.0, 1.0, 1.0, 0.055]))
        vq.ema_sum.copy_(vq.codebook * vq.ema_count[:, None])
    return vq


def test_nearest_is_euclidean():
    vq = make_vq()
    z = torch.tensor([[0.1, 0.1], [0.9, 0.2], [0.2, 2.0], [4.0, 4.2]])
    assert vq.nearest(z).tolist() == [0, 1, 2, 3]


def test_nearest_matches_brute_force_distances():
    """The fused score (z . e - |e|^2 / 2) picks the entry of least Euclidean distance, codes of
    any norm (with and without l2-normalization)."""
    gen = torch.Generator().manual_seed(0)
    for l2 in (True, False):
        vq = FactorizedVQ(width=32, config=QuantizerConfig(codebook_size=512, code_dim=8, l2_normalize=l2))
        with torch.no_grad():
            vq.codebook.copy_(torch.randn(512, 8, generator=gen) * torch.rand(512, 1, generator=gen) * 3)
        z = torch.randn(2000, 8, generator=gen)
        dist = torch.cdist(z.double(), vq.codebook.double())  # (N, C)
        picked = dist.gather(1, vq.nearest(z)[:, None])[:, 0]
        torch.testing.assert_close(picked, dist.min(dim=1).values, atol=1e-5, rtol=0)


def test_one_ema_update_by_hand():
    vq = make_vq()
    z = torch.tensor([[0.2, 0.0], [0.0, 0.2], [1.2, 0.0], [1.0, 0.4]])  # codes 0, 0, 1, 1
    idx = vq.nearest(z)
    assert idx.tolist() == [0, 0, 1, 1]
    vq.ema_update(z, idx)
    # N <- 0.9 N + 0.1 n ; S <- 0.9 S + 0.1 s ; e = S / N
    n0 = 0.9 * 1 + 0.1 * 2
    s0 = 0.9 * torch.tensor([0.0, 0.0]) + 0.1 * torch.tensor([0.2, 0.2])
    s1 = 0.9 * torch.tensor([1.0, 0.0]) + 0.1 * torch.tensor([2.2, 0.4])
    torch.testing.assert_close(vq.ema_count[:3], torch.tensor([n0, n0, 0.9]))
    torch.testing.assert_close(vq.codebook[0], s0 / n0)
    torch.testing.assert_close(vq.codebook[1], s1 / n0)
    torch.testing.assert_close(vq.codebook[2], torch.tensor([0.0, 1.0]))  # unassigned: S/N unchanged
    # code 3: 0.9 * 0.055 = 0.0495 < 0.05 -> dead -> re-initialized from a batch vector
    assert vq.last_num_restarts == 1
    assert any(torch.equal(vq.codebook[3], row) for row in z)
    assert vq.ema_count[3].item() == 0.5
    torch.testing.assert_close(vq.ema_sum[3], vq.codebook[3] * 0.5)


def test_dead_code_reinit_only_below_threshold():
    vq = make_vq()
    with torch.no_grad():
        vq.ema_count[3] = 0.06  # 0.9 * 0.06 = 0.054 >= 0.05: survives
        vq.ema_sum[3] = vq.codebook[3] * 0.06
    z = torch.tensor([[0.2, 0.0]])
    vq.ema_update(z, vq.nearest(z))
    assert vq.last_num_restarts == 0
    torch.testing.assert_close(vq.codebook[3], torch.tensor([5.0, 5.0]))


def test_straight_through_and_commitment():
    torch.manual_seed(0)
    vq = make_vq().eval()
    latent = torch.randn(2, 3, 3, requires_grad=True)
    out = vq(latent)
    codes = vq.codebook[out.indices]
    torch.testing.assert_close(out.quantized, vq.proj_out(codes))  # forward value = phi(e_c)
    torch.testing.assert_close(out.commit_loss, ((out.projected - codes) ** 2).mean())
    out.quantized.sum().backward()
    assert latent.grad is not None and latent.grad.abs().sum() > 0  # gradient passes straight through
    torch.testing.assert_close(vq.lookup(out.indices), out.quantized)


def test_fresh_codebook_initialized_from_first_batch():
    # All EMA counts start at 0: after one update an entry survives only if it got at least
    # threshold / (1 - decay) = 3 assignments; every other entry is re-initialized from the batch.
    vq = FactorizedVQ(8, QuantizerConfig(codebook_size=16, code_dim=4)).train()
    latent = torch.randn(4, 5, 8)
    projected = vq.project(latent).detach().reshape(-1, 4)
    torch.testing.assert_close(projected.norm(dim=-1), torch.ones(20))  # l2-normalized codes
    first = vq.nearest(projected)
    counts = torch.bincount(first, minlength=16)
    vq(latent)
    dead = counts < 3
    assert vq.last_num_restarts == int(dead.sum())
    for j in torch.nonzero(dead).flatten():
        assert (projected - vq.codebook[j]).abs().sum(1).min() < 1e-6
    for j in torch.nonzero(~dead).flatten():
        mean = projected[first == j].mean(0)
        torch.testing.assert_close(vq.codebook[j], mean / mean.norm())  # spherical k-means step


def test_l2_ema_update_renormalizes():
    vq = make_vq(l2_normalize=True)
    z = torch.tensor([[0.6, 0.8], [1.0, 0.0]])  # both nearest to code 1 = (1, 0)
    vq.ema_update(z, torch.tensor([1, 1]))
    s1 = 0.9 * torch.tensor([1.0, 0.0]) + 0.1 * torch.tensor([1.6, 0.8])
    torch.testing.assert_close(vq.codebook[1], s1 / s1.norm())


def test_kind_is_checked():
    with pytest.raises(ValueError, match="kind must be 'vq' or 'rfsq', got 'pq'"):
        QuantizerConfig(kind="pq")


@pytest.mark.parametrize("name", ["small", "small-rvq", "small-lin", "k8"])
def test_cpu_presets_build_train_a_step_and_round_trip_ids(name):
    from catok import get_preset
    from catok.model import CATokModel

    torch.manual_seed(0)
    cfg = get_preset(name).model
    model = CATokModel(cfg)
    x = torch.rand(8, cfg.horizon, cfg.action_dim) * 2 - 1
    out = model.loss(x)
    out.loss.backward()
    assert torch.isfinite(out.loss)
    model.eval()
    with torch.no_grad():
        ids = model.encode(x)
        assert ids.shape == (8, cfg.num_tokens) and int(ids.max()) < cfg.quantizer.codebook_size
        assert model.decode(ids, 1).shape == x.shape
    if name in ("small-rvq", "small-lin"):
        q = cfg.quantizer
        levels, groups = ((8, 8, 8, 8), 8) if name == "small-rvq" else ((8, 8, 4, 4, 4), 16)
        assert (q.kind, q.rvq_groups, q.fsq_levels, q.codebook_size) == ("rfsq", groups, levels, 4096)
        assert q.linear_code == q.allocate_levels == (name == "small-lin")


def make_rfsq(levels=(3, 4), groups=1, num_tokens=2, width=3):
    from catok.quantizer import ResidualFSQ

    cfg = QuantizerConfig(kind="rfsq", l2_normalize=False, fsq_levels=levels, code_dim=len(levels),
                          codebook_size=int(torch.tensor(levels).prod()), rvq_groups=groups)
    return ResidualFSQ(width=width, config=cfg, num_tokens=num_tokens)


def test_rfsq_digits_and_cell_midpoints_by_hand():
    q = make_rfsq()
    zb = torch.tensor([[[0.1, -0.5]]])  # u = (z + 1) / 2 = [0.55, 0.25]
    ids = q.digits(zb)
    # stage 0: floor(3 * 0.55) = 1, floor(4 * 0.25) = 1 -> id 1 + 3 * 1 = 4
    # stage 1: floor(9 * 0.55) mod 3 = 4 mod 3 = 1, floor(16 * 0.25) mod 4 = 0 -> id 1 + 3 * 0 = 1
    assert ids.tolist() == [[4, 1]]
    # the decoder reads phi of the cell midpoints 2 (floor(L^(s+1) u) + 1/2) / L^(s+1) - 1
    mids = torch.tensor([[[2 * 1.5 / 3 - 1, 2 * 1.5 / 4 - 1], [2 * 4.5 / 9 - 1, 2 * 4.5 / 16 - 1]]])
    torch.testing.assert_close(q._partial(q.values(ids)), mids, atol=1e-6, rtol=0)
    torch.testing.assert_close(q.lookup(ids), q.proj_out(mids), atol=1e-6, rtol=0)


def test_rfsq_error_shrinks_by_the_levels_each_stage_and_every_id_decodes():
    torch.manual_seed(0)
    q = make_rfsq(levels=(8, 5, 4), groups=2, num_tokens=6)
    zb = torch.rand(256, 2, 3) * 2 - 1
    ids = q.digits(zb)
    assert ids.shape == (256, 6) and int(ids.min()) >= 0 and int(ids.max()) < 160
    part = q._partial(q.values(ids))
    lv = torch.tensor([8.0, 5.0, 4.0])
    for s in range(3):  # tokens 2s, 2s + 1 are stage s of latents 0, 1: within half a cell of the latent
        err = (part[:, 2 * s:2 * s + 2] - zb).abs()
        assert bool((err <= 1 / lv ** (s + 1) + 1e-6).all())
    table = q.proj_out(q.codebook)  # (S, C, W): the lean decoder's table
    every = torch.randint(0, 160, (64, 6))  # any id sequence is a chunk
    with torch.no_grad():
        torch.testing.assert_close(q.table_lookup(every, table), q.lookup(every), atol=1e-5, rtol=0)
    assert torch.isfinite(q.lookup(every)).all()


def test_rfsq_straight_through_and_no_commitment():
    torch.manual_seed(0)
    q = make_rfsq(levels=(4, 4), groups=2, num_tokens=4).train()
    latent = torch.randn(8, 4, 3, requires_grad=True)
    out = q(latent)
    assert float(out.commit_loss) == 0.0 and float(q.ema_count.sum()) > 0
    torch.testing.assert_close(out.quantized, q.lookup(out.indices), atol=1e-6, rtol=0)
    out.quantized.sum().backward()
    assert latent.grad is not None and float(latent.grad.abs().sum()) > 0
    assert int(q.last_num_restarts) == 0


def test_rfsq_config_is_checked_and_round_trips():
    from catok.config import CATokConfig

    base = dict(kind="rfsq", l2_normalize=False, fsq_levels=(8, 8, 8, 8), code_dim=4, codebook_size=4096)
    with pytest.raises(ValueError, match="kind='rfsq' quantizes each number on a fixed grid"):
        QuantizerConfig(**{**base, "l2_normalize": True})
    with pytest.raises(ValueError, match=r"\(8, 8, 8, 8\) give 4096 codes but codebook_size is 1024"):
        QuantizerConfig(**{**base, "codebook_size": 1024})
    with pytest.raises(ValueError, match=r"= 4 numbers, but code_dim is 16; set code_dim=4"):
        QuantizerConfig(**{**base, "code_dim": 16})
    with pytest.raises(ValueError, match=r"fsq_levels must be ints >= 2 for kind='rfsq', got \(1, 8\)"):
        QuantizerConfig(**{**base, "fsq_levels": (1, 8), "code_dim": 2, "codebook_size": 8})
    with pytest.raises(ValueError, match="num_tokens 16 is not divisible by quantizer.rvq_groups=3"):
        CATokConfig(quantizer=QuantizerConfig(**base, rvq_groups=3))
    cfg = CATokConfig(quantizer=QuantizerConfig(**base, rvq_groups=8))
    assert CATokConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_with_num_tokens_keeps_the_stages_of_a_residual_quantizer():
    """--num-tokens / catok-kN on a residual quantizer: the latents follow K, the stages stay."""
    from catok.presets import get_preset

    cfg = get_preset("small-rvq").model  # K=16, 8 latents x 2 stages
    for k, groups in ((24, 12), (40, 20), (2, 1)):
        new = cfg.with_num_tokens(k)
        assert (new.num_tokens, new.quantizer.rvq_groups) == (k, groups)
        assert new.quantizer.fsq_levels == cfg.quantizer.fsq_levels
    with pytest.raises(ValueError, match=r"num_tokens 25 must be a positive multiple of 2.*e.g. 2, 4, 6"):
        cfg.with_num_tokens(25)
    vq = get_preset("small").model
    assert vq.with_num_tokens(12) == vq.replace(num_tokens=12)


def test_rfsq_tokenizer_trains_saves_loads_decodes_lean_and_refuses_search(mt10, tmp_path):
    import dataclasses

    import numpy as np

    from catok import CATokTokenizer, get_preset
    from catok.data.episodes import ChunkDataset
    from catok.train import train

    preset = get_preset("tiny")
    q = dataclasses.replace(preset.model.quantizer, kind="rfsq", l2_normalize=False, fsq_levels=(4, 4, 4),
                            code_dim=3, codebook_size=64, rvq_groups=2)
    result = train(mt10, preset.model.replace(quantizer=q), preset.train.replace(steps=20, eval_every=20,
                   save_every=20), tmp_path / "run", progress=False)
    tok = CATokTokenizer.from_pretrained(result.out_dir)
    assert tok.config.quantizer.kind == "rfsq" and tok.vocab_size == 64
    chunks = ChunkDataset(mt10, np.arange(3), 20).chunks()[:16]
    ids = tok.encode(chunks)
    assert np.array_equal(ids, result.tokenizer.encode(chunks))
    model = tok.model.eval()
    with torch.no_grad():
        plain = model.decode(torch.as_tensor(ids), 1, lean=False)
        lean = model.decode(torch.as_tensor(ids), 1, lean=True)
    assert float((plain - lean).abs().max()) < 1e-5
    with pytest.raises(ValueError, match="needs the VQ codebook; this tokenizer's quantizer is 'rfsq'"):
        tok.encode(chunks, search=2)


def _lincode_config(levels=(16, 8, 8, 4), groups=4, num_tokens=8, action_dim=3):
    import dataclasses

    from catok.presets import get_preset

    cfg = get_preset("small-rvq").model.replace(action_dim=action_dim, horizon=10)
    q = dataclasses.replace(cfg.quantizer, linear_code=True, fsq_levels=levels, code_dim=len(levels),
                            codebook_size=int(torch.tensor(levels).prod()), rvq_groups=groups)
    return cfg.replace(quantizer=q, num_tokens=num_tokens)


def _linear_grid_code(x, levels, groups, stages, tail=1e-3, margin=0.0):
    """The linear code by hand (numpy, float64): principal components, the ones of most variance on
    the numbers with most levels, each on a uniform grid of L^S cells over its [q_tail, q_1-tail].
    ``levels``: the d levels of every latent, or (token_levels) one tuple per latent."""
    import numpy as np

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
        z = np.clip(2 * (c - lo) / (hi - lo) - 1, -1, 1)
        cells = per_slot[slot] ** stages
        j = np.minimum(np.floor((z + 1) / 2 * cells), cells - 1)
        zq = 2 * (j + 0.5) / cells - 1
        out += np.outer(zq * (hi - lo) / 2 + (hi + lo) / 2, vt[rank])
    return out.reshape(x.shape)


def test_linear_code_starts_as_the_linear_grid_code_by_hand():
    """After init_linear_code the tokenizer encodes and decodes (1 step, plain and lean) exactly as
    the principal components on the grid, computed here independently."""
    import numpy as np

    from catok.model import CATokModel

    cfg = _lincode_config()
    torch.manual_seed(0)
    model = CATokModel(cfg)
    gen = np.random.default_rng(0)
    t = np.linspace(0, 1, 10)[None, :, None]
    x = np.tanh(gen.normal(size=(600, 1, 3)) + gen.normal(size=(600, 1, 3)) * t
                + 0.3 * gen.normal(size=(600, 10, 3)) * 0.2).astype(np.float32)
    info = model.init_linear_code(torch.from_numpy(x))
    assert info["components"] == 16 and 0.0 < info["explained_variance"] <= 1.0
    want = _linear_grid_code(x, (16, 8, 8, 4), groups=4, stages=2)
    model.eval()
    with torch.no_grad():
        ids = model.encode(torch.from_numpy(x))
        for lean in (False, True):
            got = model.decode(ids, 1, lean=lean).numpy()
            inside = np.abs(want) < 1  # decode_clamp clips to the normalized range
            assert np.abs(got - np.clip(want, -1, 1)).max() < 1e-4, lean
            assert inside.mean() > 0.9
    # The numbers with 16 levels (2 stages: 256 cells) took the components of most variance.
    with torch.no_grad():
        z = model.quantizer.latent(model.encoder(torch.from_numpy(x)), torch.from_numpy(x))  # (N, G, d)
    spread = z.std(0)  # (G, d)
    assert torch.all(spread[:, 0] > 0.05)


def test_linear_code_trains_its_map_and_psi_and_refuses_bad_configs():
    import dataclasses

    from catok.config import CATokConfig
    from catok.model import CATokModel

    cfg = _lincode_config()
    model = CATokModel(cfg)
    x = torch.rand(64, 10, 3) * 2 - 1
    model.init_linear_code(x)
    model.loss(x).loss.backward()
    q = model.quantizer
    assert q.skip.weight.grad.abs().sum() > 0 and q.proj_in.weight.grad.abs().sum() > 0
    # A latent pushed past the grid is clipped in value, but its gradient still passes.
    z = torch.tensor([[-3.0, 0.5, 2.0]], requires_grad=True)
    bounded = z + (z.clamp(-1.0, 1.0) - z).detach()
    bounded.sum().backward()
    assert bounded.tolist() == [[-1.0, 0.5, 1.0]] and z.grad.tolist() == [[1.0, 1.0, 1.0]]
    with pytest.raises(ValueError, match="linear_code needs kind='rfsq', got kind='vq'"):
        QuantizerConfig(linear_code=True)
    with pytest.raises(ValueError, match=r"needs decoder.linear_read=True and decoder.prediction='data'"):
        CATokConfig(
            width=64, quantizer=cfg.quantizer, decoder=dataclasses.replace(cfg.decoder, linear_read=False),
            horizon=10, action_dim=3, num_tokens=8,
        )
    with pytest.raises(ValueError, match="init_linear_code needs a model with quantizer.linear_code=True"):
        off = cfg.replace(quantizer=dataclasses.replace(cfg.quantizer, linear_code=False))
        CATokModel(off).init_linear_code(x)
    with pytest.raises(ValueError, match=r"chunks \(N >= 2, 10, 3\), got shape \(4, 10, 2\)"):
        model.init_linear_code(x[:4, :, :2])
    assert CATokConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_linear_code_tokenizer_trains_from_the_linear_code_and_round_trips(mt10, tmp_path):
    """train() starts a linear_code model from the linear code of its training chunks (the first
    logged loss is already low), and the saved tokenizer decodes as the trained one."""
    import dataclasses

    import numpy as np

    from catok import CATokTokenizer, get_preset
    from catok.data.episodes import ChunkDataset
    from catok.train import train

    preset = get_preset("small-rvq")
    cfg = preset.model.replace(action_dim=mt10.action_dim, width=32)
    cfg = cfg.replace(quantizer=dataclasses.replace(cfg.quantizer, linear_code=True),
                      encoder=dataclasses.replace(cfg.encoder, depth=1),
                      decoder=dataclasses.replace(cfg.decoder, depth=1))
    tcfg = preset.train.replace(steps=10, eval_every=10, save_every=10, log_every=1, warmup_steps=2)
    lin = train(mt10, cfg, tcfg, tmp_path / "lin", progress=False)
    plain = train(mt10, cfg.replace(quantizer=dataclasses.replace(cfg.quantizer, linear_code=False)), tcfg,
                  tmp_path / "plain", progress=False)
    assert lin.history[0]["l_fm"] < 0.5 * plain.history[0]["l_fm"]
    tok = CATokTokenizer.from_pretrained(lin.out_dir)
    assert tok.config.quantizer.linear_code
    chunks = ChunkDataset(mt10, np.arange(3), 20).chunks()[:16]
    assert np.array_equal(tok.encode(chunks), lin.tokenizer.encode(chunks))
    ids = tok.encode(chunks)
    np.testing.assert_allclose(tok.decode(ids), lin.tokenizer.decode(ids), atol=1e-5)


def test_linear_code_lr_scale_slows_exactly_the_layers_the_linear_code_sets():
    """param_groups puts psi, phi, the chunk map and the read in groups of their own, whose lr the
    loop scales; every parameter is in exactly one group; other models keep the two groups."""
    import dataclasses

    import numpy as np

    from catok.config import OptimConfig
    from catok.loop import LoopConfig, run_loop
    from catok.model import CATokModel
    from catok.train import LINEAR_CODE_LAYERS, param_groups

    cfg = _lincode_config()
    model = CATokModel(cfg)
    name_of = {id(p): n for n, p in model.named_parameters()}
    groups = param_groups(model, 0.01, linear_code_lr_scale=0.1)
    seen = [name_of[id(p)] for g in groups for p in g["params"]]
    assert sorted(seen) == sorted(name_of.values())
    slow = {name_of[id(p)] for g in groups if g["lr_scale"] == 0.1 for p in g["params"]}
    assert slow == {n for n in name_of.values() if n.startswith(LINEAR_CODE_LAYERS)}
    layers = {"quantizer.skip", "quantizer.proj_in", "quantizer.proj_out", "decoder.read", "decoder"}
    assert {n.rsplit(".", 1)[0] for n in slow} == layers
    plain = CATokModel(cfg.replace(quantizer=dataclasses.replace(cfg.quantizer, linear_code=False)))
    assert [g["lr_scale"] for g in param_groups(plain, 0.01, linear_code_lr_scale=0.1)] == [1.0, 1.0]
    x = torch.rand(8, 10, 3) * 2 - 1
    model.init_linear_code(x)
    before = {n: p.detach().clone() for n, p in model.named_parameters()}

    def loss_fn(m, batch):
        out = m(batch)
        return out.loss, out.metrics

    # Adam's first step moves every parameter with a gradient by its group's lr (|m / sqrt(v)| = 1).
    loop = LoopConfig(steps=1, optim=OptimConfig(lr=1e-3, warmup_steps=0), log_every=1, save_every=10**6)
    run_loop(model, groups, lambda step, rng: x, loss_fn, loop, None, write_model=lambda folder: None,
             progress=False)
    moved = {n: float((p.detach() - before[n]).abs().max()) for n, p in model.named_parameters()}
    fast = max(v for n, v in moved.items() if n not in slow)
    assert np.isclose(fast, 1e-3, rtol=0.05)
    assert np.isclose(max(moved[n] for n in slow), 1e-4, rtol=0.05)


# ---- allocated levels (token_levels, allocate_levels) ---------------------------------------------


def test_allocate_token_levels_matches_the_exhaustive_optimum_and_fills_every_token():
    """On uniform coefficients (convex errors) the greedy allocation of one 6-bit token is the best
    of every split of the bits; levels are powers of two, most first, within the vocabulary."""
    import itertools

    import numpy as np

    from catok.allocation import allocate_token_levels, grid_errors

    gen = np.random.default_rng(0)
    coef = gen.uniform(-1, 1, size=(4000, 3)) * np.array([4.0, 1.5, 0.7])
    lo, hi = coef.min(0), coef.max(0)
    levels = allocate_token_levels(coef, lo, hi, num_tokens=1, slots=3, codebook_size=64)
    err = grid_errors(coef, lo, hi, 6)
    best = min((b for b in itertools.product(range(7), repeat=3) if sum(b) == 6),
               key=lambda b: sum(err[i, bi] for i, bi in enumerate(b)))
    assert levels == (tuple(sorted((2**b for b in best), reverse=True)),)
    assert math_prod(levels[0]) == 64
    # More tokens: every token's bits are spent, on at most `slots` numbers each.
    coef = gen.normal(size=(4000, 40)) * np.geomspace(3.0, 0.01, 40)
    lo, hi = np.quantile(coef, 1e-3, 0), np.quantile(coef, 1 - 1e-3, 0)
    levels = allocate_token_levels(coef, lo, hi, num_tokens=6, slots=4, codebook_size=4096)
    assert len(levels) == 6 and all(len(row) == 4 for row in levels)
    assert all(math_prod(row) == 4096 and list(row) == sorted(row, reverse=True) for row in levels)
    assert all(n & (n - 1) == 0 for row in levels for n in row)
    # Too few numbers per token for the bits: at most 2 components of at most 12 bits each per token.
    levels = allocate_token_levels(coef[:, :1].repeat(8, 1), lo[:1].repeat(8), hi[:1].repeat(8),
                                   num_tokens=2, slots=2, codebook_size=4096)
    assert all(sum(n > 1 for n in row) <= 2 for row in levels)
    with pytest.raises(ValueError, match=r"coefficients \(N >= 2, n >= 1\), got shape \(5,\)"):
        allocate_token_levels(np.zeros(5), lo, hi, 2, 2, 4096)
    with pytest.raises(ValueError, match="codebook_size must be >= 2"):
        allocate_token_levels(coef, lo, hi, 2, 2, 1)


def math_prod(row):
    import math

    return math.prod(row)


def _token_levels_quantizer(token_levels, width=3):
    from catok.quantizer import ResidualFSQ

    d = len(token_levels[0])
    cfg = QuantizerConfig(kind="rfsq", l2_normalize=False, fsq_levels=(4,) * d, code_dim=d,
                          codebook_size=4**d, rvq_groups=len(token_levels), token_levels=token_levels)
    return ResidualFSQ(width=width, config=cfg, num_tokens=len(token_levels))


def test_token_levels_digits_and_midpoints_by_hand_and_every_id_decodes():
    """Each token is its own latent with its own levels; a number of one level is always 0."""
    q = _token_levels_quantizer(((8, 2), (4, 1)))
    zb = torch.tensor([[[0.3, -0.9], [-0.6, 0.8]]])  # (B=1, G=2, d=2)
    ids = q.digits(zb)
    # token 0: u = (0.65, 0.05) -> digits (5, 0) of levels (8, 2) -> 5 + 8 * 0; token 1: u = 0.2 -> 0.
    assert ids.tolist() == [[5, 0]]
    values = q.values(ids)
    want = torch.tensor([[[2 * 5.5 / 8 - 1, 2 * 0.5 / 2 - 1], [2 * 0.5 / 4 - 1, 0.0]]])
    assert torch.allclose(values, want)
    every = torch.arange(16)[:, None].repeat(1, 2)  # ids 0..15 on both tokens (beyond 4: wraps)
    v = q.values(every)
    assert torch.isfinite(v).all() and bool((v[:, 1, 1] == 0).all()) and float(v.abs().max()) < 1
    # Lean lookups agree with the plain ones.
    table = q.proj_out(q.codebook)
    assert torch.allclose(q.table_lookup(every, table), q.lookup(every), atol=1e-6)


def test_token_levels_config_is_checked_and_round_trips():
    import dataclasses

    from catok.config import CATokConfig

    base = _lincode_config(levels=(4, 4), groups=4, num_tokens=4)
    q = dataclasses.replace(base.quantizer, token_levels=((16, 1), (4, 4), (2, 2), (2, 1)), codebook_size=16)
    cfg = base.replace(quantizer=q)
    assert CATokConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ValueError, match=r"token_levels\[1\] = \(8, 4\) gives 32 ids"):
        dataclasses.replace(q, token_levels=((16, 1), (8, 4), (2, 2), (2, 1)))
    with pytest.raises(ValueError, match=r"token_levels\[0\] must be 2 \(code_dim\) ints >= 1"):
        dataclasses.replace(q, token_levels=((16,), (4, 4), (2, 2), (2, 1)))
    with pytest.raises(ValueError, match="so rvq_groups must be 3, got 4"):
        dataclasses.replace(q, token_levels=((16, 1), (4, 4), (2, 2)))
    with pytest.raises(ValueError, match="allocate_levels .* needs linear_code=True"):
        dataclasses.replace(q, allocate_levels=True, linear_code=False)
    with pytest.raises(ValueError, match="rvq_groups must be num_tokens = 8, got 4"):
        base.replace(num_tokens=8, quantizer=dataclasses.replace(base.quantizer, allocate_levels=True))
    with pytest.raises(ValueError, match="token_levels fixes the levels of 4 tokens"):
        cfg.with_num_tokens(6)
    moved = cfg.replace(quantizer=dataclasses.replace(q, allocate_levels=True)).with_num_tokens(6)
    assert (moved.num_tokens, moved.quantizer.rvq_groups, moved.quantizer.token_levels) == (6, 6, ())


def test_allocated_linear_code_starts_as_the_linear_grid_code_by_hand():
    """With token_levels the start is the per-token grid code, computed here independently."""
    import dataclasses

    import numpy as np

    from catok.allocation import levels_for_chunks
    from catok.model import CATokModel

    gen = np.random.default_rng(1)
    t = np.linspace(0, 1, 10)[None, :, None]
    x = np.tanh(gen.normal(size=(600, 1, 3)) + gen.normal(size=(600, 1, 3)) * t
                + 0.3 * gen.normal(size=(600, 10, 3)) * 0.2).astype(np.float32)
    base = _lincode_config(levels=(8, 8, 4), groups=6, num_tokens=6)
    base = base.replace(quantizer=dataclasses.replace(base.quantizer, allocate_levels=True))
    levels = levels_for_chunks(torch.from_numpy(x), 6, 3, 256)
    assert len(levels) == 6 and all(math_prod(row) <= 256 for row in levels)
    cfg = base.replace(quantizer=dataclasses.replace(base.quantizer, token_levels=levels))
    model = CATokModel(cfg)
    info = model.init_linear_code(torch.from_numpy(x))
    assert info["components"] == sum(n > 1 for row in levels for n in row)
    want = _linear_grid_code(x, levels, groups=6, stages=1)
    model.eval()
    with torch.no_grad():
        ids = model.encode(torch.from_numpy(x))
        for lean in (False, True):
            got = model.decode(ids, 1, lean=lean).numpy()
            assert np.abs(got - np.clip(want, -1, 1)).max() < 1e-4, lean
    # The allocated code is finer than the same bits as fixed levels (8, 8, 4) x 6 latents.
    fixed = _linear_grid_code(x, (8, 8, 4), groups=6, stages=1)
    assert ((want - x) ** 2).mean() < ((fixed - x) ** 2).mean()
    # A margin widens every component's grid: the start is the by-hand code on the wider ranges.
    wide = cfg.replace(quantizer=dataclasses.replace(cfg.quantizer, linear_code_margin=0.25))
    model = CATokModel(wide)
    model.init_linear_code(torch.from_numpy(x))
    model.eval()
    with torch.no_grad():
        got = model.decode(model.encode(torch.from_numpy(x)), 1).numpy()
    want_wide = _linear_grid_code(x, levels, groups=6, stages=1, margin=0.25)
    assert np.abs(got - np.clip(want_wide, -1, 1)).max() < 1e-4
    assert np.abs(want_wide - want).max() > 1e-3  # a different grid
    with pytest.raises(ValueError, match=r"linear_code_margin must be in \[0, 1\], got 2"):
        dataclasses.replace(cfg.quantizer, linear_code_margin=2)


def _tiny_small_lin(action_dim, num_tokens, steps):
    """``small-lin`` at width 32 with 1 + 1 layers, for a few training steps."""
    import dataclasses

    from catok import get_preset

    preset = get_preset("small-lin")
    cfg = preset.model.replace(action_dim=action_dim, width=32).with_num_tokens(num_tokens)
    cfg = cfg.replace(encoder=dataclasses.replace(cfg.encoder, depth=1),
                      decoder=dataclasses.replace(cfg.decoder, depth=1))
    tcfg = preset.train.replace(steps=steps, eval_every=steps, save_every=steps, log_every=1, warmup_steps=1)
    return cfg, tcfg


def test_allocate_levels_trains_saves_the_levels_and_round_trips(mt10, tmp_path):
    """train() allocates the levels before step 1, saves them in config.json, and the saved
    tokenizer encodes and decodes as the trained one; K = 15 (odd) is fine."""

    import numpy as np

    from catok import CATokTokenizer
    from catok.data.episodes import ChunkDataset
    from catok.train import train

    cfg, tcfg = _tiny_small_lin(mt10.action_dim, 15, steps=6)
    res = train(mt10, cfg, tcfg, tmp_path / "alloc", progress=False)
    saved = json.loads((res.out_dir / "config.json").read_text())["quantizer"]
    assert len(saved["token_levels"]) == 15
    assert sum(round(np.log2(math_prod(row))) for row in saved["token_levels"]) == 15 * 12
    tok = CATokTokenizer.from_pretrained(res.out_dir)
    assert tok.config.quantizer.token_levels == tuple(tuple(r) for r in saved["token_levels"])
    chunks = ChunkDataset(mt10, np.arange(3), 20).chunks()[:16]
    ids = tok.encode(chunks)
    assert ids.shape == (16, 15) and np.array_equal(ids, res.tokenizer.encode(chunks))
    np.testing.assert_allclose(tok.decode(ids), res.tokenizer.decode(ids), atol=1e-5)


# ---- discrete dims in a token of their own (discrete_patterns) ------------------------------------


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


def _pattern_config(num_tokens=4):
    import dataclasses

    base = _lincode_config(levels=(8, 8, 4), groups=num_tokens, num_tokens=num_tokens)
    q = dataclasses.replace(base.quantizer, allocate_levels=True, discrete_patterns=True)
    return base.replace(quantizer=q)


def test_pattern_token_codes_the_discrete_dims_exactly_and_the_rest_linearly():
    """Token 0 is the index of the chunk's gripper pattern in the table (most frequent first), and
    decoding writes it back exactly; the other tokens are the linear code of the other dims."""
    import numpy as np

    from catok.allocation import allocated_quantizer
    from catok.model import CATokModel

    x = _pattern_chunks()
    cfg = _pattern_config()
    q = allocated_quantizer(cfg.quantizer, cfg.num_tokens, torch.from_numpy(x), discrete_dims=[2])
    assert q.discrete_dims == (2,) and q.token_levels[0] == (256, 1, 1) and len(q.token_levels) == 4
    cfg = cfg.replace(quantizer=q)
    model = CATokModel(cfg)
    info = model.init_linear_code(torch.from_numpy(x))
    # Patterns: 2 starts x (9 switch steps + no switch) = 20 distinct, all kept.
    assert (info["patterns"], info["patterns_kept"], info["pattern_coverage"]) == (20, 20, 1.0)
    grips = x[:, :, 2]
    uniq, counts = np.unique(grips, axis=0, return_counts=True)
    assert np.array_equal(model.patterns[0, :, 0].numpy(), uniq[counts.argmax()])
    assert float(model.quantizer.skip.weight.detach().view(-1, 10, 3)[:, :, 2].abs().max()) < 1e-6
    model.eval()
    with torch.no_grad():
        ids = model.encode(torch.from_numpy(x))
        table = model.patterns[:, :, 0].numpy()
        assert np.array_equal(table[ids[:, 0].numpy()], grips)
        for lean in (False, True):
            got = model.decode(ids, 1, lean=lean).numpy()
            assert np.array_equal(got[:, :, 2], grips), lean
        # The other dims are the linear code of those dims alone (their principal components).
        other = x.copy()
        other[:, :, 2] = 0
        want = _linear_grid_code(other, q.token_levels[1:], groups=3, stages=1)
        assert np.abs(got[:, :, :2] - np.clip(want[:, :, :2], -1, 1)).max() < 1e-4
        # Token 0 left out (prefix decoding): the dims are the network's, not a pattern.
        keep = torch.ones_like(ids, dtype=torch.bool)
        keep[:, 0] = False
        masked = model.decode(ids, 1, keep=keep).numpy()
        assert not np.array_equal(masked[:, :, 2], grips)
    # Every id decodes.
    with torch.no_grad():
        assert torch.isfinite(model.decode(torch.full((2, 4), 255), 1)).all()


def test_pattern_token_config_is_checked_and_round_trips():
    import dataclasses

    from catok.config import CATokConfig

    cfg = _pattern_config()
    q = cfg.quantizer
    with pytest.raises(ValueError, match="discrete_patterns needs linear_code=True and one latent per token"):
        dataclasses.replace(q, allocate_levels=False)
    with pytest.raises(ValueError, match=r"discrete_dims \(2,\) needs discrete_patterns=True"):
        dataclasses.replace(q, discrete_patterns=False, discrete_dims=(2,))
    with pytest.raises(ValueError, match="distinct ints >= 0 in order, got \\(2, 1\\)"):
        dataclasses.replace(q, discrete_dims=(2, 1))
    with pytest.raises(ValueError, match=r"token_levels\[0\] must be \(256, 1, 1\), got \(8, 8, 4\)"):
        dataclasses.replace(q, discrete_dims=(2,), token_levels=((8, 8, 4),) * 4)
    with pytest.raises(ValueError, match=r"discrete_dims \(2,\) needs token_levels, token 0 the pattern"):
        dataclasses.replace(q, discrete_dims=(2,))
    table = ((256, 1, 1),) + ((8, 8, 4),) * 3
    with pytest.raises(ValueError, match="discrete_dims \\(3,\\) must be below action_dim = 3"):
        cfg.replace(quantizer=dataclasses.replace(q, discrete_dims=(3,), token_levels=table))
    full = cfg.replace(quantizer=dataclasses.replace(q, discrete_dims=(2,), token_levels=table))
    assert full.quantizer.component_token_levels == table[1:]
    assert CATokConfig.from_dict(json.loads(json.dumps(full.to_dict()))) == full
    moved = full.with_num_tokens(6)  # levels and dims dropped, to be found again for 6 tokens
    assert (moved.num_tokens, moved.quantizer.discrete_dims, moved.quantizer.token_levels) == (6, (), ())


def test_pattern_token_trains_saves_and_round_trips(tmp_path):
    """train() finds the discrete dims (discrete_levels), makes token 0 their pattern, saves the
    table with the weights; the reloaded tokenizer decodes the gripper of held-in chunks exactly."""

    import numpy as np

    from catok import CATokTokenizer
    from catok.data.episodes import ChunkDataset
    from catok.data.synthetic import generate
    from catok.train import train

    data = generate("joint", num_episodes=6, seed=0, mean_length=80)
    cfg, tcfg = _tiny_small_lin(data.action_dim, 9, steps=4)
    res = train(data, cfg, tcfg, tmp_path / "pat", progress=False)
    saved = json.loads((res.out_dir / "config.json").read_text())["quantizer"]
    assert saved["discrete_dims"] == [7] and saved["token_levels"][0] == [4096, 1, 1, 1, 1]
    tok = CATokTokenizer.from_pretrained(res.out_dir)
    chunks = ChunkDataset(data, np.asarray(res.split["train"]), 20).chunks()[::7]  # their patterns are kept
    ids = tok.encode(chunks)
    assert np.array_equal(ids, res.tokenizer.encode(chunks))
    out = tok.decode(ids)
    np.testing.assert_allclose(out, res.tokenizer.decode(ids), atol=1e-5)
    np.testing.assert_allclose(out[:, :, 7], chunks[:, :, 7], atol=1e-5)
    from catok.card import model_card

    card = model_card(tok)
    assert "token 0 the pattern of the discrete dims [7]" in card and "in 8 tokens" in card
