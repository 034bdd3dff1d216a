"""Levels per token for the linear code: K tokens' bits given to the principal components.

Beyond the paper (docs/recipe.md, "Allocated levels"). The linear code puts the principal
components of the training chunks on a uniform grid (``catok.lincode.fit``). With the same levels
on every token, every kind of data gets the same number of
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
is the coarse part of the chunk. ``fit_linear_code`` then puts the components, in order of
variance, on the numbers in order of their levels.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .components import principal_components

__all__ = ["allocate_token_levels", "grid_errors", "levels_for_chunks"]

def levels_for_chunks(chunks: torch.Tensor, num_tokens: int, slots: int, codebook_size: int,
                      tail: float = 1e-3, margin: float = 0.0) -> tuple[tuple[int, ...], ...]:
    """``allocate_token_levels`` over the principal components of (N, H, D) normalized training
    chunks, on the ranges the linear code codes them over."""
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
    return _greedy_from(err, np.zeros(err.shape[0], dtype=np.int64), total, max_bits, max_bits)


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


def _greedy_from(err: np.ndarray, start: np.ndarray, total: int, max_bits: int, step_cap: int) -> np.ndarray:
    """``_greedy`` from ``start`` bits: (n,) further bits, at most ``step_cap`` per component and
    ``max_bits`` in all."""
    rows = np.arange(err.shape[0])
    extra, left = np.zeros_like(start), total
    while left > 0:
        best, arg = 0.0, None
        for j in range(1, min(4, left) + 1):
            ok = (extra + j <= step_cap) & (start + extra + j <= max_bits)
            if not ok.any():
                continue
            now = start + extra
            gain = np.where(ok, (err[rows, now] - err[rows, np.minimum(now + j, max_bits)]) / j, -np.inf)
            i = int(gain.argmax())
            if gain[i] > best:
                best, arg = float(gain[i]), (i, j)
        if arg is None:
            break
        extra[arg[0]] += arg[1]
        left -= arg[1]
    return extra


def _stage(err: np.ndarray, start: np.ndarray, num_tokens: int, slots: int, capacity: int,
           max_bits: int) -> list[list[tuple[int, int]]]:
    """One stage of ``allocate_refined``: ``num_tokens`` tokens of the further bits from ``start``
    (steps 2-4 of the module docstring), each the list of its (component, bits) numbers."""
    total = capacity * num_tokens
    while True:
        extra = _greedy_from(err, start, total, max_bits, capacity)
        tokens = _pack(extra, capacity, slots)
        if len(tokens) <= num_tokens:
            break
        total -= 1
    assigned = {c for members in tokens for c in members}
    tokens += [[] for _ in range(num_tokens - len(tokens))]
    for members in tokens:
        while True:
            free = capacity - sum(int(extra[c]) for c in members)
            candidates = [c for c in members if extra[c] < capacity]
            if len(members) < slots:
                candidates += [c for c in range(len(extra)) if c not in assigned]
            best, arg = 0.0, None
            for c in candidates:
                now = int(start[c] + extra[c])
                for j in range(1, min(free, capacity - int(extra[c]), max_bits - now) + 1):
                    gain = (err[c, now] - err[c, now + j]) / j
                    if gain > best:
                        best, arg = gain, (c, j)
            if arg is None:
                break
            c, j = arg
            if c not in assigned:
                members.append(c)
                assigned.add(c)
            extra[c] += j
        left = [c for c in range(len(extra)) if c not in assigned and start[c] < max_bits]
        if not members and left:  # nothing worth a bit: one binary digit of a new component
            c = max(left, key=lambda c: err[c, start[c]])
            members.append(c)
            assigned.add(c)
            extra[c] += 1
    start += extra
    return [sorted(((c, int(extra[c])) for c in members), key=lambda m: (-m[1], m[0])) for members in tokens]


def allocate_refined(
    coef: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    num_tokens: int,
    coarse_tokens: int,
    slots: int,
    codebook_size: int,
) -> list[list[tuple[int, int]]]:
    """A successive-refinement allocation: the first ``coarse_tokens`` tokens get the bits that
    ``allocate_token_levels`` would give ``coarse_tokens`` tokens (a code of their own, the coarse
    chunk), the other tokens the further bits, by the same rule, starting from them: each either
    refines a component of the coarse tokens (the next digits of its cell, on a grid nested in its
    coarse one) or codes a component they left out.

    Returns, per token, the (component, bits) of its numbers (at most ``slots``, the most bits
    first; none for a token left nothing to code, which then reads as a constant); a component has
    at most one number in each stage, the coarse digit first."""
    coef = np.asarray(coef, np.float64)
    if not (isinstance(coarse_tokens, int) and 1 <= coarse_tokens < num_tokens):
        raise ValueError(f"coarse_tokens must be an int in [1, num_tokens - 1 = {num_tokens - 1}], got "
                         f"{coarse_tokens!r}")
    capacity = int(math.floor(math.log2(codebook_size))) if codebook_size >= 2 else 0
    if capacity < 1:
        raise ValueError(f"codebook_size must be >= 2 (a token of at least 1 bit), got {codebook_size!r}")
    max_bits = 2 * capacity
    err = grid_errors(coef, np.asarray(lo, np.float64), np.asarray(hi, np.float64), max_bits)
    bits = np.zeros(coef.shape[1], dtype=np.int64)
    return (_stage(err, bits, coarse_tokens, slots, capacity, max_bits)
            + _stage(err, bits, num_tokens - coarse_tokens, slots, capacity, max_bits))
