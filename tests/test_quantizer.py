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
    with pytest.raises(ValueError, match="kind must be 'vq', 'rfsq' or 'linear', got 'pq'"):
        QuantizerConfig(kind="pq")


@pytest.mark.parametrize("name", ["small", "small-rvq", "k8"])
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
    if name == "small-rvq":
        q = cfg.quantizer
        assert (q.kind, q.rvq_groups, q.fsq_levels, q.codebook_size) == ("rfsq", 8, (8, 8, 8, 8), 4096)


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
