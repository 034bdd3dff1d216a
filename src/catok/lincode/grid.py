"""The grid of the linear code: each token a latent of d numbers in [-1, 1], with levels of its own.

Number i of token k has L = ``levels[k, i]`` uniform cells over [-1, 1]; with u = (z + 1) / 2 its
digit is j = min(floor(L u), L - 1), and the token's id is the mixed-radix number of its d digits
(the first number the least significant). An id reads back as the cells' midpoints,
2 (j + 1/2) / L - 1; a number of one level is always 0 and carries nothing. Ids beyond a token's
product of levels wrap onto its grid, so every id sequence decodes.

Axes: B batch, K tokens, d numbers per token, C ids per token, U distinct level tuples.
"""

from __future__ import annotations

import torch


def radix(levels: torch.Tensor) -> torch.Tensor:
    """(..., d) levels -> (..., d) mixed-radix place values, the first number the least significant."""
    return torch.cumprod(torch.cat([torch.ones_like(levels[..., :1]), levels[..., :-1]], -1), -1)


def value_tables(token_levels: tuple[tuple[int, ...], ...], codebook_size: int) -> tuple[torch.Tensor, ...]:
    """-> (U, C, d) float64 midpoints of every id under each distinct level tuple, (K,) which tuple
    each token has, (K, d) levels and (K, d) place values."""
    ids = torch.arange(codebook_size, dtype=torch.float64)[:, None]
    books = sorted(set(token_levels))
    values = torch.stack([
        2 * ((ids // radix(b)) % b + 0.5) / b - 1
        for b in (torch.tensor(row, dtype=torch.float64) for row in books)
    ])  # (U, C, d)
    token_book = torch.tensor([books.index(row) for row in token_levels])
    levels = torch.tensor(token_levels, dtype=torch.float64)
    return values, token_book, levels, radix(levels)


@torch.no_grad()
def grid_ids(z: torch.Tensor, levels: torch.Tensor, place: torch.Tensor) -> torch.Tensor:
    """(B, K, d) numbers in [-1, 1] -> (B, K) ids; ``levels``, ``place``: (K, d)."""
    lv = levels.double()
    scaled = ((z.double() + 1) / 2).clamp(0.0, 1.0) * lv
    j = torch.minimum(scaled.floor(), lv - 1)
    return (j.long() * place.long()).sum(-1)


def compand(s: torch.Tensor, start: float, scale: float) -> torch.Tensor:
    """A component's value s (in the units of its first number: the grid spans [-1, 1]) -> the
    number its digits code, in (-1, 1): s itself where |s| <= ``start``, beyond it
    start + (1 - start) tanh((|s| - start) / scale) with s's sign, so that a value beyond the grid
    falls on the outer cells, which grow with the distance, instead of being clipped."""
    a = s.abs()
    tail = start + (1 - start) * torch.tanh((a - start).clamp(min=0) / scale)
    return torch.where(a <= start, s, torch.copysign(tail, s))


def expand(z: torch.Tensor, start: float, scale: float) -> torch.Tensor:
    """The inverse of ``compand``: a number in [-1, 1] -> the component's value (+-inf at +-1)."""
    a = z.abs()
    tail = start + scale * torch.atanh(((a - start) / (1 - start)).clamp(0.0, 1.0))
    return torch.where(a <= start, z, torch.copysign(tail, z))
