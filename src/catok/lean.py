"""Lean decoding: the Euler solve of ``CATokModel.decode`` with the work that does not depend on the
ids done once and reused.

What is reused, valid while the weights it was computed from stay the same: the codebook projected
back to width for every code (so looking tokens up is a gather), and per Euler time the decoder's
``step_constants`` (and with x_0 = 0 its ``zero_start``). ``LeanCache`` builds these on first use
and rebuilds them whenever a source tensor changes (its version counter or storage: an optimizer
step, an EMA codebook update, ``load_state_dict``, ``to()``). An in-place edit through ``.data``
bypasses the version counter: ``CATokModel.clear_decode_cache()`` after one.

Axes: B batch, H horizon, D action dims, K tokens, W width, C codebook size.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import torch

from . import flow
from .decoder import StepConstants

if TYPE_CHECKING:
    from .model import CATokModel

# Euler step counts whose per-time constants are kept at once; more clears the older ones.
MAX_STEP_LISTS = 16


class LeanTables(NamedTuple):
    """What lean decoding reuses across calls, valid for the weights it was built from (``key``)."""

    key: tuple
    codes: torch.Tensor  # (C, W) phi(e) of every code
    steps: dict[int, list[StepConstants]]  # num_steps -> one per Euler time
    start: tuple  # ``FlowDecoder.zero_start`` at t = 0


class LeanCache:
    """The tables of one model, and the tensors they are computed from."""

    def __init__(self) -> None:
        self.tables: LeanTables | None = None
        self._sources: list[torch.Tensor] | None = None

    def clear(self) -> None:
        self.tables, self._sources = None, None

    def forget_sources(self) -> None:
        """Look the source tensors up again on the next use (after ``train()``/``eval()``)."""
        self._sources = None

    def sources(self, model: CATokModel) -> list[torch.Tensor]:
        if self._sources is None:
            q = model.quantizer
            self._sources = [q.codebook, q.proj_out.weight, q.proj_out.bias, *model.decoder.cached_tensors()]
        return self._sources

    def tables_for(self, model: CATokModel) -> LeanTables | None:
        """The tables for the current weights, rebuilt when a source tensor changed (in place: its
        version counter; moved or cast: its storage); None when the weights are inference tensors,
        which keep no version counter."""
        try:
            key = tuple((p._version, p.data_ptr()) for p in self.sources(model))
        except RuntimeError:
            return None
        if self.tables is None or self.tables.key != key:
            with torch.no_grad():
                codes = model.quantizer.proj_out(model.quantizer.codebook)  # (C, W)
                first = step_list(model, 1)
                self.tables = LeanTables(key, codes, {1: first}, model.decoder.zero_start(first[0]))
        return self.tables


def step_list(model: CATokModel, num_steps: int) -> list[StepConstants]:
    """The decoder's ``step_constants`` at each time of the ``num_steps`` Euler grid."""
    times, _ = flow.euler_grid(num_steps)
    like = model.decoder.x_pos
    return [
        model.decoder.step_constants(torch.full((1,), t, dtype=like.dtype, device=like.device))
        for t in times
    ]


def decode_lean(
    model: CATokModel,
    tables: LeanTables,
    indices: torch.Tensor,
    num_steps: int,
    x0: torch.Tensor | None,
    keep: torch.Tensor | None,
) -> torch.Tensor:
    """``CATokModel.decode`` (before its pattern write and clamp) from the tables: the same Euler
    solve with the t-only work done once. (B, K) ids -> (B, H, D) normalized chunks."""
    _, dt = flow.euler_grid(num_steps)
    if num_steps not in tables.steps:
        if len(tables.steps) >= MAX_STEP_LISTS:
            tables.steps.clear()
        tables.steps[num_steps] = step_list(model, num_steps)
    steps = tables.steps[num_steps]
    cfg = model.config
    tokens = model.quantizer.table_lookup(indices, tables.codes)  # (B, K, W)
    if keep is not None:
        tokens = flow.apply_token_mask(tokens, keep)
    context = tokens + model.decoder.token_pos  # (B, K, W)
    read = model.fixed_read(indices, keep)  # the linear code's read, None for the learned bottlenecks
    kw = {} if read is None else {"read": read}
    if cfg.decoder.objective == "direct":  # one pass at t = 0 on the input 0
        if 1 not in tables.steps:
            tables.steps[1] = step_list(model, 1)
        return model.decoder.forward_step(None, tables.steps[1][0], context, tables.start, **kw)
    x = x0 if x0 is not None else context.new_zeros(indices.shape[0], cfg.horizon, cfg.action_dim)
    start_x = x
    for i, step in enumerate(steps):
        start = tables.start if i == 0 and x0 is None else None
        if read is not None and i > 0:  # masked tokens read from the state's estimate (fixed_read)
            kw = {"read": model.fixed_read(indices, keep, model.anchor(x, step.t, start_x))}
        v = model.decoder.forward_step(x, step, context, start, **kw)  # (B, H, D)
        if cfg.decoder.prediction == "data":
            v = (v - x) / (1 - step.t).reshape(-1, 1, 1)
        x = x + dt * v
    return x
