"""Principal components of normalized training chunks, each with the range its grid spans.

Axes: N chunks, H horizon, D action dims.
"""

from __future__ import annotations

import torch

# Components whose training range (normalized units) is below this are left out: their grid would
# need a huge weight to stretch it (beyond the rank of the chunks).
MIN_COMPONENT_RANGE = 1e-4


def principal_components(
    chunks: torch.Tensor, n: int, tail: float = 1e-3, margin: float = 0.0
) -> tuple[torch.Tensor, ...]:
    """(N, H, D) chunks -> mean (H*D,), components (n', H*D), coefficients (N, n'), lo (n',), hi (n',)
    in float64: the first n principal components, in order of variance, each with the ``tail`` and
    1 - ``tail`` quantiles of its coefficient as its range, widened by ``margin`` x the range on each
    side; components of a range below ``MIN_COMPONENT_RANGE`` are left out (n' <= n)."""
    x = chunks.double().flatten(1)  # (N, H*D)
    mean = x.mean(0)
    centred = x - mean
    # The eigenvectors of the scatter matrix, in order of variance (an SVD of the chunks gives the
    # same, many times slower); each with its largest entry positive, so the fit is deterministic.
    _, vecs = torch.linalg.eigh(centred.T @ centred)
    comps = vecs.flip(1).T[:n]  # (n, H*D)
    peak = comps.gather(1, comps.abs().argmax(1, keepdim=True))
    comps = comps * torch.where(peak < 0, -1.0, 1.0).to(comps.dtype)
    coef = centred @ comps.T  # (N, n)
    lo, hi = torch.quantile(coef, tail, dim=0), torch.quantile(coef, 1 - tail, dim=0)
    keep = (hi - lo) > MIN_COMPONENT_RANGE
    lo, hi = lo - margin * (hi - lo), hi + margin * (hi - lo)
    return mean, comps[keep], coef[:, keep], lo[keep], hi[keep]
