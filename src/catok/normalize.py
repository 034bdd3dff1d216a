"""Per-dimension quantile normalization: q01 -> -1, q99 -> +1, clipped to [-1, 1].

Dims that are (almost) constant in the training data are centred and left unscaled, so nothing
divides by zero and the inverse is exact for them.

Dims that take only a few distinct values in the training data (a gripper commanded open or
closed, a mode switch) can be recorded as discrete (``levels``, from ``fit(max_levels=...)`` or
``with_levels``); ``snap`` then moves a decoded value of such a dim to the nearest recorded value,
so a tokenizer never emits a half-closed gripper that no demonstration contains.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch


@dataclass(frozen=True)
class QuantileNormalizer:
    """Maps raw actions to [-1, 1] per action dim; inverted on decode.

    Attributes:
        q_low: (D,) lower quantile (default q01) per dim, raw units.
        q_high: (D,) upper quantile (default q99) per dim, raw units.
        levels: the discrete dims, as ``(dim, (value, ...))`` pairs with sorted raw values; empty
            for none (``snap`` is then the identity).
    """

    q_low: np.ndarray
    q_high: np.ndarray
    eps: float = 1e-6
    levels: tuple[tuple[int, tuple[float, ...]], ...] = ()

    @classmethod
    def fit(
        cls, actions: np.ndarray, low: float = 0.01, high: float = 0.99, max_levels: int = 0
    ) -> QuantileNormalizer:
        """Fit on raw actions of shape (N, D) (or (..., D)); ``max_levels``: see ``with_levels``."""
        flat = _rows(actions, "fit the normalizer")
        q_low, q_high = np.quantile(flat, [low, high], axis=0)
        return cls(q_low.astype(np.float32), q_high.astype(np.float32)).with_levels(flat, max_levels)

    def with_levels(self, actions: np.ndarray, max_levels: int) -> QuantileNormalizer:
        """A copy whose discrete dims are those taking 2 to ``max_levels`` distinct values in
        ``actions`` (raw, (N, D) or (..., D)); 0 records none. A dim counts only when there are
        more than 4 x ``max_levels`` rows, so a handful of rows of a continuous dim never does."""
        if not isinstance(max_levels, int) or isinstance(max_levels, bool) or max_levels < 0:
            raise ValueError(f"max_levels must be an int >= 0, got {max_levels!r}")
        if max_levels == 0:
            return dataclasses.replace(self, levels=())
        flat = _rows(actions, "find the discrete dims")
        if flat.shape[1] != self.action_dim:
            raise ValueError(f"actions have {flat.shape[1]} dims, the normalizer {self.action_dim}")
        found = []
        if len(flat) > 4 * max_levels:
            for dim in range(self.action_dim):
                values = np.unique(flat[:, dim])
                if 2 <= len(values) <= max_levels:
                    found.append((dim, tuple(float(v) for v in values)))
        return dataclasses.replace(self, levels=tuple(found))

    @property
    def action_dim(self) -> int:
        return int(self.q_low.shape[0])

    def _center_scale(self) -> tuple[np.ndarray, np.ndarray]:
        center = (self.q_high + self.q_low) / 2
        half = (self.q_high - self.q_low) / 2
        half = np.where(half < self.eps, np.float32(1.0), half).astype(np.float32)
        return center.astype(np.float32), half

    @property
    def constant_dims(self) -> list[int]:
        return [int(i) for i in np.flatnonzero((self.q_high - self.q_low) / 2 < self.eps)]

    @property
    def discrete_dims(self) -> list[int]:
        return [dim for dim, _ in self.levels]

    @functools.cached_property
    def _normalized_levels(self) -> tuple[tuple[int, np.ndarray], ...]:
        """The discrete dims' levels in normalized units, computed once (``snap`` runs per decode)."""
        center, half = self._center_scale()
        return tuple((dim, np.clip((np.asarray(values, np.float64) - center[dim]) / half[dim], -1.0, 1.0))
                     for dim, values in self.levels)

    def snap(self, x: torch.Tensor) -> torch.Tensor:
        """(..., D) normalized -> the same with each discrete dim moved to its nearest level."""
        if not self.levels:
            return x
        x = x.clone()
        for dim, lv in self._normalized_levels:
            lv = torch.as_tensor(lv, dtype=x.dtype, device=x.device)
            x[..., dim] = lv[(x[..., dim, None] - lv).abs().argmin(-1)]
        return x

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """(..., D) raw -> (..., D) in [-1, 1]."""
        center, half = (torch.as_tensor(a, dtype=x.dtype, device=x.device) for a in self._center_scale())
        return ((x - center) / half).clamp(-1.0, 1.0)

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        """(..., D) normalized -> (..., D) raw units."""
        center, half = (torch.as_tensor(a, dtype=x.dtype, device=x.device) for a in self._center_scale())
        return x * half + center

    def to_dict(self) -> dict:
        return {
            "type": "quantile",
            "q_low": self.q_low.tolist(),
            "q_high": self.q_high.tolist(),
            "eps": self.eps,
            **({"levels": {str(dim): list(values) for dim, values in self.levels}} if self.levels else {}),
        }

    @classmethod
    def from_dict(cls, data: dict) -> QuantileNormalizer:
        if data.get("type") != "quantile":
            raise ValueError(f"normalizer type {data.get('type')!r} is not supported (expected 'quantile')")
        q_low = np.asarray(data["q_low"], dtype=np.float32)
        q_high = np.asarray(data["q_high"], dtype=np.float32)
        if q_low.shape != q_high.shape or q_low.ndim != 1:
            raise ValueError(
                f"normalizer q_low/q_high shapes differ or are not 1-D: {q_low.shape}, {q_high.shape}"
            )
        levels = []  # absent from files written before discrete dims existed: none
        for dim, values in sorted(((int(k), v) for k, v in data.get("levels", {}).items())):
            if not 0 <= dim < q_low.shape[0] or len(values) < 2:
                raise ValueError(f"normalizer levels of dim {dim} are invalid: {values!r} "
                                 f"(expected >= 2 values of a dim in [0, {q_low.shape[0]}))")
            levels.append((dim, tuple(sorted(float(v) for v in values))))
        return cls(q_low, q_high, float(data.get("eps", 1e-6)), tuple(levels))

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path: str | Path) -> QuantileNormalizer:
        return cls.from_dict(json.loads(Path(path).read_text()))


def _rows(actions: np.ndarray, what: str) -> np.ndarray:
    actions = np.asarray(actions, dtype=np.float64)
    if actions.ndim < 2 or actions.shape[0] == 0:
        raise ValueError(f"need actions of shape (N, D) with N > 0 to {what}, got {actions.shape}")
    flat = actions.reshape(-1, actions.shape[-1])
    if not np.isfinite(flat).all():
        raise ValueError(f"cannot {what}: actions contain NaN or inf")
    return flat
