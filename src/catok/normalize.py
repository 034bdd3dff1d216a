"""Per-dimension quantile normalization: q01 -> -1, q99 -> +1, clipped to [-1, 1].

Dims that are (almost) constant in the training data are centred and left unscaled, so nothing
divides by zero and the inverse is exact for them.
"""

from __future__ import annotations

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
    """

    q_low: np.ndarray
    q_high: np.ndarray
    eps: float = 1e-6

    @classmethod
    def fit(cls, actions: np.ndarray, low: float = 0.01, high: float = 0.99) -> QuantileNormalizer:
        """Fit on raw actions of shape (N, D) (or (..., D))."""
        actions = np.asarray(actions, dtype=np.float64)
        if actions.ndim < 2 or actions.shape[0] == 0:
            raise ValueError(f"need actions of shape (N, D) with N > 0 to fit, got {actions.shape}")
        flat = actions.reshape(-1, actions.shape[-1])
        if not np.isfinite(flat).all():
            raise ValueError("cannot fit the normalizer: actions contain NaN or inf")
        q_low, q_high = np.quantile(flat, [low, high], axis=0)
        return cls(q_low.astype(np.float32), q_high.astype(np.float32))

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
        return cls(q_low, q_high, float(data.get("eps", 1e-6)))

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path: str | Path) -> QuantileNormalizer:
        return cls.from_dict(json.loads(Path(path).read_text()))
