"""Levels per token for the linear code: K tokens' bits given to the principal components.

Beyond the paper (docs/recipe.md, "Allocated levels"). A ``linear_code`` tokenizer starts from the
principal components of the training chunks on a uniform grid (``CATokModel.init_linear_code``).
With the same levels on every latent (``fsq_levels``), every kind of data gets the same number of
components at the same precision, whatever its spectrum: joint targets need a few components
very finely, teleoperation many coarsely. Here the K tokens' bits (log2 of the vocabulary each)
are given to the components by reverse water-filling on the training chunks, as a transform coder
(or FAST's quantized DCT) spends them:

1. each component c, clipped and rounded on 2^b uniform cells over its training range [lo, hi],
   has a training squared error e_c(b) (e_c(0) is its variance: left out, it reads as its mean);
2. greedily, each round gives 1 to 4 more bits to the component whose error falls most per bit,
   until the K x B bits are spent (B = floor(log2 codebook_size), at most B bits per component);
3. the components with bits are packed into K tokens of at most B bits and d numbers each (first
   fit, largest first); if they do not fit, the budget shrinks by a bit and step 2 runs again;
4. bits a token still has free go to its own components, or to new ones where it has a free
   number, where they remove the most error.

The result is one tuple of d levels (2^bits, 1 for an unused number) per token, in the order the
tokens were filled: the first tokens hold the components of most variance, so a prefix of the ids
is the coarse part of the chunk. ``init_linear_code`` then puts the components, in order of
variance, on the numbers in order of their levels.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
import torch

from .config import QuantizerConfig

__all__ = [
    "allocate_token_levels", "allocated_quantizer", "discrete_pattern_table", "grid_errors",
    "levels_for_chunks", "principal_components",
]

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
    _, _, vt = torch.linalg.svd(x - mean, full_matrices=False)  # (r, H*D), variance order
    comps = vt[:n]
    coef = (x - mean) @ comps.T  # (N, n)
    lo, hi = torch.quantile(coef, tail, dim=0), torch.quantile(coef, 1 - tail, dim=0)
    keep = (hi - lo) > MIN_COMPONENT_RANGE
    lo, hi = lo - margin * (hi - lo), hi + margin * (hi - lo)
    return mean, comps[keep], coef[:, keep], lo[keep], hi[keep]


def levels_for_chunks(chunks: torch.Tensor, num_tokens: int, slots: int, codebook_size: int,
                      tail: float = 1e-3, margin: float = 0.0) -> tuple[tuple[int, ...], ...]:
    """``allocate_token_levels`` over the principal components of (N, H, D) normalized training
    chunks, on the ranges ``CATokModel.init_linear_code`` codes them over."""
    _, _, coef, lo, hi = principal_components(chunks, chunks.shape[1] * chunks.shape[2], tail, margin)
    return allocate_token_levels(coef.numpy(), lo.numpy(), hi.numpy(), num_tokens, slots, codebook_size)


def grid_errors(coef: np.ndarray, lo: np.ndarray, hi: np.ndarray, max_bits: int) -> np.ndarray:
    """(N, n) centred coefficients -> (n, max_bits + 1) mean squared error of each on 2^b uniform
    cells over [lo, hi] (values clipped to the range, read as the cell midpoint); b = 0 reads 0."""
    coef = np.asarray(coef, np.float64)
    span = np.maximum(hi - lo, 1e-300)
    u = np.clip((coef - lo) / span, 0.0, 1.0)
    out = np.empty((coef.shape[1], max_bits + 1))
    out[:, 0] = (coef**2).mean(0)
    for b in range(1, max_bits + 1):
        cells = float(2**b)
        j = np.minimum(np.floor(u * cells), cells - 1)
        out[:, b] = ((lo + (j + 0.5) * span / cells - coef) ** 2).mean(0)
    return out


def _greedy(err: np.ndarray, total: int, max_bits: int) -> np.ndarray:
    """Bits per component: each round the 1-4 bits that lower the training error most per bit."""
    n = err.shape[0]
    bits, left = np.zeros(n, dtype=np.int64), total
    rows = np.arange(n)
    while left > 0:
        best, arg = 0.0, None
        for j in range(1, min(4, left) + 1):
            ok = bits + j <= max_bits
            if not ok.any():
                continue
            gain = np.where(ok, (err[rows, bits] - err[rows, np.minimum(bits + j, max_bits)]) / j, -np.inf)
            i = int(gain.argmax())
            if gain[i] > best:
                best, arg = float(gain[i]), (i, j)
        if arg is None:
            break
        bits[arg[0]] += arg[1]
        left -= arg[1]
    return bits


def _pack(bits: np.ndarray, capacity: int, slots: int) -> list[list[int]]:
    """First-fit decreasing of the components with bits into tokens of ``capacity`` bits and
    ``slots`` numbers: a list of tokens, each the list of its components."""
    order = sorted(np.flatnonzero(bits > 0).tolist(), key=lambda c: (-int(bits[c]), c))
    tokens: list[list[int]] = []
    used: list[int] = []
    for c in order:
        for t, members in enumerate(tokens):
            if used[t] + bits[c] <= capacity and len(members) < slots:
                members.append(c)
                used[t] += int(bits[c])
                break
        else:
            tokens.append([c])
            used.append(int(bits[c]))
    return tokens


def allocate_token_levels(
    coef: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    num_tokens: int,
    slots: int,
    codebook_size: int,
) -> tuple[tuple[int, ...], ...]:
    """Levels for ``num_tokens`` tokens of ``slots`` numbers each from the training coefficients.

    coef: (N, n) centred coefficients of the principal components, in order of variance; lo, hi:
    (n,) the range each is coded over. Returns ``num_tokens`` tuples of ``slots`` levels (powers of
    two, 1 for an unused number, the most levels first), each with a product of at most
    ``codebook_size``. The steps are in the module docstring.
    """
    coef = np.asarray(coef, np.float64)
    if coef.ndim != 2 or coef.shape[0] < 2 or coef.shape[1] < 1:
        raise ValueError(
            f"allocate_token_levels expects coefficients (N >= 2, n >= 1), got shape {coef.shape}"
        )
    if not isinstance(num_tokens, int) or num_tokens < 1 or not isinstance(slots, int) or slots < 1:
        raise ValueError(f"num_tokens and slots must be positive ints, got {num_tokens!r}, {slots!r}")
    capacity = int(math.floor(math.log2(codebook_size))) if codebook_size >= 2 else 0
    if capacity < 1:
        raise ValueError(f"codebook_size must be >= 2 (a token of at least 1 bit), got {codebook_size!r}")
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    err = grid_errors(coef, lo, hi, capacity)
    total = capacity * num_tokens
    while True:
        bits = _greedy(err, total, capacity)
        tokens = _pack(bits, capacity, slots)
        if len(tokens) <= num_tokens:
            break
        total -= 1
    # The bits a token has free: to its own components or new ones, most error removed per bit.
    assigned = {c for members in tokens for c in members}
    tokens += [[] for _ in range(num_tokens - len(tokens))]
    for members in tokens:
        while True:
            free = capacity - sum(int(bits[c]) for c in members)
            candidates = [c for c in members if bits[c] < capacity]
            if len(members) < slots:
                new = [c for c in range(len(bits)) if c not in assigned]
                candidates += new[:1]  # the unassigned component of most variance
            best, arg = 0.0, None
            for c in candidates:
                for j in range(1, min(free, capacity - int(bits[c])) + 1):
                    gain = (err[c, bits[c]] - err[c, bits[c] + j]) / j
                    if gain > best:
                        best, arg = gain, (c, j)
            if arg is None:
                break
            c, j = arg
            if c not in assigned:
                members.append(c)
                assigned.add(c)
            bits[c] += j
    out = []
    for members in tokens:
        row = sorted((2 ** int(bits[c]) for c in members), reverse=True)
        if not row:  # nothing left worth a bit: one binary number (of the next component) still decodes
            row = [2]
        out.append(tuple(row + [1] * (slots - len(row))))
    return tuple(out)


def _switch_sequences(levels: torch.Tensor, horizon: int, switches: int, limit: int) -> torch.Tensor | None:
    """Every sequence of ``horizon`` values from ``levels`` (L,) that changes value at most
    ``switches`` times, as (M, horizon); None when there are more than ``limit``."""
    out: list[list[float]] = []

    def grow(seq: list[float], left: int) -> bool:
        if len(out) > limit:
            return False
        if len(seq) == horizon:
            out.append(seq)
            return True
        ok = grow(seq + [seq[-1]], left)
        if left:
            for v in levels.tolist():
                if v != seq[-1]:
                    ok = grow(seq + [v], left - 1) and ok
        return ok

    for v in levels.tolist():
        if not grow([v], switches):
            return None
    return torch.tensor(out, dtype=torch.float64) if len(out) <= limit else None


def discrete_pattern_table(sub: torch.Tensor, size: int) -> tuple[torch.Tensor, dict]:
    """(N, H, n) discrete-dim parts of normalized training chunks -> a (size, H, n) pattern table.

    First the distinct parts seen, most frequent first (ties in ``torch.unique``'s order); then, while
    there is room, every part whose dims each change value at most s times between the levels seen
    in that dim, for s = 1, 2, ... as long as all of them fit: a gripper's held-out switch at a step
    no training chunk switched at is still coded exactly. A shorter table is padded with its last
    entry, which nearest-pattern search never prefers to the first copy.
    """
    n_chunks, horizon, n = sub.shape
    sub = sub.double().round(decimals=4)
    uniq, counts = torch.unique(sub.flatten(1), dim=0, return_counts=True)
    order = torch.sort(counts, descending=True, stable=True).indices
    rows = [tuple(r) for r in uniq[order[:size]].tolist()]
    seen = set(rows)
    levels = [torch.unique(sub[:, :, j]) for j in range(n)]
    added, switches = 0, 0
    for s in range(1, horizon):
        per_dim = []
        for lv in levels:
            seq = _switch_sequences(lv, horizon, s, size)
            if seq is None:
                break
            per_dim.append(seq)
        if len(per_dim) < n or math.prod(len(p) for p in per_dim) > size:
            break
        grids = torch.meshgrid(*[torch.arange(len(p)) for p in per_dim], indexing="ij")
        # (M, H, n): every combination of the dims' sequences
        combos = torch.stack([p[g.flatten()] for p, g in zip(per_dim, grids, strict=True)], dim=2)
        fresh = [r for r in (tuple(c) for c in combos.flatten(1).tolist()) if r not in seen]
        if len(rows) + len(fresh) > size:
            break
        rows += fresh
        seen.update(fresh)
        added, switches = added + len(fresh), s
    table = torch.tensor(rows, dtype=torch.float64)
    table = table[torch.arange(size).clamp(max=len(table) - 1)].view(size, horizon, n)
    covered = float(counts[order[:size]].sum() / counts.sum())
    return table, {"patterns": len(uniq), "patterns_kept": min(len(uniq), size), "pattern_coverage": covered,
                   "patterns_added": added, "pattern_switches": switches}


def allocated_quantizer(config: QuantizerConfig, num_tokens: int, chunks: torch.Tensor,
                        discrete_dims: Sequence[int] = ()) -> QuantizerConfig:
    """The quantizer config ``catok train`` builds the model with, from (N, H, D) normalized
    training chunks: with ``discrete_patterns``, ``discrete_dims`` filled from ``discrete_dims`` (the
    dims the normalizer found discrete); with ``allocate_levels``, ``token_levels`` allocated (token 0
    the pattern token when there are discrete dims, the other tokens over the other dims). A config
    that has them already, or asks for neither, comes back as it is."""
    q = config
    dims = q.discrete_dims
    if q.discrete_patterns and not dims and not q.token_levels:
        dims = tuple(int(i) for i in discrete_dims)
    if not q.allocate_levels or q.token_levels:
        return q
    head: tuple[tuple[int, ...], ...] = ()
    if dims:
        head = (q.pattern_row,)
        chunks = chunks.clone()
        chunks[:, :, list(dims)] = 0.0
    levels = levels_for_chunks(chunks, num_tokens - len(head), q.code_dim, q.codebook_size,
                               margin=q.linear_code_margin)
    # One replace: discrete dims need the pattern token's levels beside them.
    return dataclasses.replace(q, discrete_dims=dims, token_levels=head + levels)
