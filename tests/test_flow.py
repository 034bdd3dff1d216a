import numpy as np
import pytest
import scipy.fft
import torch

from catok import flow
from catok.model import dct_matrix


def test_kappa_boundaries():
    k = 16
    t = torch.tensor([0.0, 1e-6, 1 / 16 - 1e-6, 1 / 16, 0.5, 1 - 1e-6, 1.0])
    assert flow.kappa(t, k).tolist() == [0, 0, 0, 1, 8, 15, 16]


def test_annealing_mask_matches_kappa():
    k = 8
    t = torch.tensor([0.0, 0.2, 0.99, 1.0])
    mask = flow.annealing_mask(t, k)
    assert mask.sum(1).tolist() == [8, 8 - 1, 8 - 7, 0]
    # the masked tokens are always the leading ones
    assert mask[1].tolist() == [False] + [True] * 7


def test_interpolation_endpoints_and_target():
    x0, x1 = torch.randn(3, 5, 2), torch.randn(3, 5, 2)
    assert torch.equal(flow.interpolate(x0, x1, torch.zeros(3)), x0)
    assert torch.equal(flow.interpolate(x0, x1, torch.ones(3)), x1)
    assert torch.equal(flow.target_velocity(x0, x1), x1 - x0)


def test_euler_exact_for_straight_flow():
    # v(x, t) = x1 - x0 is constant along the straight path: Euler is exact with any step count.
    x0, x1 = torch.randn(4, 6, 3), torch.randn(4, 6, 3)
    for n in (1, 3, 10):
        out = flow.euler(lambda x, t, d=x1 - x0: d, x0, n)
        torch.testing.assert_close(out, x1, rtol=0, atol=1e-5)


def test_euler_against_closed_form_exponential():
    # dx/dt = x  ->  x(1) = e * x0; Euler gives (1 + 1/n)^n * x0.
    x0 = torch.ones(2, 1, 1, dtype=torch.float64)
    for n in (1, 4, 100):
        out = flow.euler(lambda x, t: x, x0, n)
        assert out[0, 0, 0].item() == pytest.approx((1 + 1 / n) ** n, rel=1e-12)
    fine = flow.euler(lambda x, t: x, x0, 10_000)
    assert fine[0, 0, 0].item() == pytest.approx(np.e, rel=2e-4)


def test_euler_time_grid():
    seen = []
    flow.euler(lambda x, t: (seen.append(t[0].item()), torch.zeros_like(x))[1], torch.zeros(2, 1), 4)
    assert seen == [0.0, 0.25, 0.5, 0.75]


def test_euler_rejects_bad_steps():
    with pytest.raises(ValueError, match="num_steps"):
        flow.euler(lambda x, t: x, torch.zeros(1, 1), 0)


def test_dct_matrix_matches_scipy():
    x = np.random.default_rng(0).normal(size=(20, 4))
    ours = dct_matrix(20).double().numpy() @ x
    np.testing.assert_allclose(ours, scipy.fft.dct(x, type=2, norm="ortho", axis=0), atol=1e-5)


def test_tail_dropout_keeps_a_prefix_in_training_only():
    import dataclasses

    from catok import get_preset
    from catok.decoder import FlowDecoder

    base = get_preset("tiny").model
    cfg = base.replace(decoder=dataclasses.replace(base.decoder, tail_dropout_prob=1.0))
    dec = FlowDecoder(cfg).train()
    torch.manual_seed(0)
    t = torch.zeros(256)  # annealing masks nothing at t = 0: only the tail dropout acts
    active = dec.active_tokens(t)
    kept = active.sum(1)
    assert torch.equal(active, torch.arange(cfg.num_tokens)[None] < kept[:, None])  # prefixes
    assert kept.min() == 1 and kept.max() == cfg.num_tokens and len(kept.unique()) == cfg.num_tokens
    late = dec.active_tokens(torch.full((256,), 0.5))  # with annealing: the head is masked too
    assert not late[:, : cfg.num_tokens // 2].any()
    dec.eval()
    assert dec.active_tokens(t).all()  # never at decode time
