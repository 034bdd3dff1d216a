"""The pattern table of the discrete dims (docs/recipe.md, "Discrete dims in a token of their own").

With discrete action dims (a gripper commanded open or closed), token 0 of a linear code is the
index of the nearest entry of this table: the discrete dims' part of the chunk over its H steps.
"""

from __future__ import annotations

import math

import torch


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
