"""Fitting the linear code from normalized training chunks, and its saved form.

The fitted state of a linear-code tokenizer is data, not architecture: the principal components,
the range each is coded over, the levels of every token, the discrete dims and their pattern
table. It is saved beside the normalizer in the tokenizer folder (``lincode.json`` with the levels,
dims and slots; ``lincode.safetensors`` with the tensors), never in ``config.json``.

Axes: N chunks, H horizon, D action dims, K tokens, d numbers per token, C ids per token.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from .allocation import allocate_refined, levels_for_chunks
from .components import principal_components
from .patterns import discrete_pattern_table

STATE_JSON = "lincode.json"
STATE_TENSORS = "lincode.safetensors"
FORMAT = 1
# (start, scale) of ``grid.compand`` for a new fit: beyond 0.9 of its grid (the training range ends
# at 1 / (1 + 2 margin)) a component's outer cells grow with the distance, so a chunk beyond the
# training range is coded, coarser, rather than clipped (docs/recipe.md, "A margin on the grid").
COMPAND = (0.9, 0.5)


@dataclass(frozen=True, eq=False)
class LinearCodeState:
    """What ``fit_linear_code`` finds in the training chunks (float64 tensors).

    ``token_levels``: K tuples of d levels (1 = a number that is not used); with ``discrete_dims``
    token 0 is the pattern token, ``(C, 1, ..., 1)``. Component j (``components[j]``, in order of
    variance) is coded on number ``slots[j]`` (token ``slots[j] // d``, number ``slots[j] % d``) as
    2 (c - lo_j) / (hi_j - lo_j) - 1, clipped to [-1, 1]. ``refine``: the further digits of a
    successive-refinement code (``coarse_tokens``), each (j, number): that number codes, on its own
    levels, where in the cell of component j's previous digit the value lies (``LinearCode``).
    ``patterns``: (C, H, len(discrete_dims)).
    ``compand``: (start, scale) of ``grid.compand``, which codes a component beyond its grid on
    outer cells that grow with the distance; None (states saved before it): clipped to the grid.
    """

    token_levels: tuple[tuple[int, ...], ...]
    discrete_dims: tuple[int, ...]
    slots: tuple[int, ...]
    mean: torch.Tensor  # (H*D,)
    components: torch.Tensor  # (n, H*D)
    lo: torch.Tensor  # (n,)
    hi: torch.Tensor  # (n,)
    patterns: torch.Tensor | None = None  # (C, H, n_discrete)
    info: dict = field(default_factory=dict, compare=False)
    refine: tuple[tuple[int, int], ...] = ()
    compand: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        c = self.compand
        if c is not None and not (len(c) == 2 and all(isinstance(v, int | float) and not isinstance(v, bool)
                                                      for v in c) and 0.0 < c[0] < 1.0 and c[1] > 0.0):
            raise ValueError(f"linear code state: compand must be (start in (0, 1), scale > 0), got "
                             f"{self.compand!r}")
        n = self.components.shape[0]
        if not (len(self.slots) == n == self.lo.shape[0] == self.hi.shape[0]):
            raise ValueError(f"linear code state: {n} components but {len(self.slots)} slots and "
                             f"{self.lo.shape[0]} / {self.hi.shape[0]} range ends")
        used = list(self.slots) + [s for _, s in self.refine]
        if len(set(used)) != len(used) or any(not 0 <= j < n for j, _ in self.refine):
            raise ValueError(f"linear code state: numbers {used} are used twice, or a refinement names a "
                             f"component beyond the {n}")
        if bool(self.discrete_dims) != (self.patterns is not None):
            raise ValueError("linear code state: discrete_dims and the pattern table come together")

    @property
    def num_tokens(self) -> int:
        return len(self.token_levels)

    @property
    def component_token_levels(self) -> tuple[tuple[int, ...], ...]:
        """``token_levels`` of the tokens that code principal components (all but the pattern token)."""
        return self.token_levels[1:] if self.discrete_dims else self.token_levels

    def save(self, folder: str | Path) -> None:
        """Write ``lincode.json`` and ``lincode.safetensors`` into ``folder``."""
        folder = Path(folder)
        meta = {"format": FORMAT, "token_levels": [list(r) for r in self.token_levels],
                "discrete_dims": list(self.discrete_dims), "slots": list(self.slots), "info": self.info}
        if self.refine:
            meta["refine"] = [list(r) for r in self.refine]
        if self.compand is not None:
            meta["compand"] = list(self.compand)
        (folder / STATE_JSON).write_text(json.dumps(meta, indent=2) + "\n")
        tensors = {"mean": self.mean, "components": self.components, "lo": self.lo, "hi": self.hi}
        if self.patterns is not None:
            tensors["patterns"] = self.patterns
        save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(folder / STATE_TENSORS))

    @classmethod
    def load(cls, folder: str | Path) -> LinearCodeState:
        folder = Path(folder)
        missing = [n for n in (STATE_JSON, STATE_TENSORS) if not (folder / n).is_file()]
        if missing:
            raise FileNotFoundError(f"{folder} is a linear-code tokenizer without its fitted state: "
                                    f"{', '.join(missing)} missing")
        meta = json.loads((folder / STATE_JSON).read_text())
        if meta.get("format") != FORMAT:
            raise ValueError(f"{folder / STATE_JSON} has format {meta.get('format')!r}, expected {FORMAT}")
        t = load_file(str(folder / STATE_TENSORS))
        return cls(tuple(tuple(r) for r in meta["token_levels"]), tuple(meta["discrete_dims"]),
                   tuple(meta["slots"]), t["mean"], t["components"], t["lo"], t["hi"], t.get("patterns"),
                   meta.get("info", {}), tuple(tuple(r) for r in meta.get("refine", ())),
                   tuple(meta["compand"]) if meta.get("compand") is not None else None)


def pattern_row(codebook_size: int, numbers: int) -> tuple[int, ...]:
    """The levels of the pattern token: one number of C levels."""
    return (codebook_size,) + (1,) * (numbers - 1)


def fit_linear_code(
    chunks: torch.Tensor,
    num_tokens: int,
    numbers: int,
    codebook_size: int,
    discrete_dims: Sequence[int] = (),
    margin: float = 0.0,
    tail: float = 1e-3,
    coarse_tokens: int = 0,
    compand: tuple[float, float] | None = COMPAND,
) -> LinearCodeState:
    """The linear code of (N, H, D) normalized training chunks in ``num_tokens`` tokens of
    ``numbers`` numbers and ``codebook_size`` ids each.

    1. With ``discrete_dims``, token 0 is the pattern token: the most frequent parts of those dims
       (``discrete_pattern_table``), and the components are taken over the other dims.
    2. The tokens' bits go to the principal components where they remove the most training error
       (``levels_for_chunks``).
    3. The components, in order of variance, go to the numbers in order of their levels (more levels
       first, then token by token), each on the grid spanning its ``tail`` .. 1 - ``tail`` quantiles
       widened by ``margin`` x that range on each side.

    With 0 < ``coarse_tokens`` < ``num_tokens``, the code refines successively
    (``allocate_refined``): its first ``coarse_tokens`` tokens (the pattern token among them) are
    a code of that many tokens, and the others add digits to it, so that a prefix of that length
    decodes as well as a code of its own length.

    ``compand``: see ``LinearCodeState``; None clips each component to its grid.
    """
    if chunks.ndim != 3 or len(chunks) < 2:
        raise ValueError(f"fit_linear_code expects normalized chunks (N >= 2, H, D), got shape "
                         f"{tuple(chunks.shape)}")
    if isinstance(margin, bool) or not (isinstance(margin, int | float) and 0.0 <= margin <= 1.0):
        raise ValueError(f"the linear code's margin must be in [0, 1], got {margin!r}")
    dims = tuple(int(i) for i in discrete_dims)
    if any(not 0 <= i < chunks.shape[2] for i in dims):
        raise ValueError(f"discrete_dims {list(dims)} must be below the {chunks.shape[2]} action dims")
    if dims and num_tokens < 2:
        raise ValueError(f"discrete dims take token 0 for their patterns: num_tokens must be >= 2, got "
                         f"{num_tokens}")
    info: dict = {}
    patterns = head = None
    if dims:
        patterns, info = discrete_pattern_table(chunks[:, :, list(dims)], codebook_size)
        head = (pattern_row(codebook_size, numbers),)
        chunks = chunks.clone()
        chunks[:, :, list(dims)] = 0.0  # the components of the other dims
    if isinstance(coarse_tokens, bool) or not isinstance(coarse_tokens, int) or coarse_tokens < 0:
        raise ValueError(f"coarse_tokens must be an int >= 0 (0: no refinement), got {coarse_tokens!r}")
    if len(head or ()) < coarse_tokens < num_tokens:
        return _fit_refined(chunks, num_tokens - len(head or ()), coarse_tokens - len(head or ()), numbers,
                            codebook_size, dims, head, patterns, info, margin, tail, compand)
    levels = (head or ()) + levels_for_chunks(chunks, num_tokens - len(head or ()), numbers, codebook_size,
                                              tail=tail, margin=margin)
    per_number = [n for i, row in enumerate(levels) for n in row if not (dims and i == 0)]
    offset = numbers if dims else 0
    n = sum(v > 1 for v in per_number)
    mean, comps, coef, lo, hi = principal_components(chunks, n, tail, margin)
    flat = [1] * offset + per_number
    slots = sorted((s for s in range(len(flat)) if flat[s] > 1), key=lambda s: (-flat[s], s))[: len(comps)]
    x = chunks.double().flatten(1)
    info["components"] = len(comps)
    info["explained_variance"] = float(coef.var(0).sum() / (x - mean).var(0).sum().clamp(min=1e-12))
    info["bits_per_token"] = [round(math.log2(math.prod(r))) for r in levels]
    return LinearCodeState(levels, dims, tuple(slots), mean, comps, lo, hi, patterns, info, compand=compand)


def _fit_refined(chunks, num_tokens, coarse_tokens, numbers, codebook_size, dims, head, patterns, info,
                 margin, tail, compand) -> LinearCodeState:
    """``fit_linear_code`` with refinement, for the tokens after the pattern token (if any)."""
    mean, comps, coef, lo, hi = principal_components(chunks, chunks.shape[1] * chunks.shape[2], tail, margin)
    plan = allocate_refined(coef.numpy(), lo.numpy(), hi.numpy(), num_tokens, coarse_tokens, numbers,
                            codebook_size)
    used = sorted({c for token in plan for c, _ in token})  # in order of variance
    index = {c: j for j, c in enumerate(used)}
    offset = numbers if dims else 0
    levels, first, refine = list(head or ()), {}, []
    for t, token in enumerate(plan):
        levels.append(tuple(2**b for _, b in token) + (1,) * (numbers - len(token)))
        for i, (c, _) in enumerate(token):
            slot = offset + t * numbers + i
            if index[c] in first:
                refine.append((index[c], slot))
            else:
                first[index[c]] = slot
    pick = torch.tensor(used)
    x = chunks.double().flatten(1)
    kept = coef[:, pick]
    info["components"] = len(used)
    info["explained_variance"] = float(kept.var(0).sum() / (x - mean).var(0).sum().clamp(min=1e-12))
    info["bits_per_token"] = [round(math.log2(math.prod(r))) for r in levels]
    info["coarse_tokens"] = coarse_tokens + len(head or ())
    slots = tuple(first[j] for j in range(len(used)))
    return LinearCodeState(tuple(levels), dims, slots, mean, comps[pick], lo[pick], hi[pick], patterns, info,
                           tuple(refine), compand)
