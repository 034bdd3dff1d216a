"""BIN (OpenVLA style): uniform bins per action dim over the normalized range, H x D tokens.

Axes: B batch, H horizon, D action dims. Token (h, d) sits at position h * D + d (row-major over
[time, dim]). Bin i covers [-1 + i w, -1 + (i + 1) w) with w = 2 / num_bins (the last bin also
holds +1) and decodes to its centre, so the error is at most w / 2 in normalized units.

Deviation from OpenVLA: OpenVLA takes ``np.linspace(-1, 1, 256)`` as bin *edges* (255 bins and
centres, the 256th id unused); here all 256 ids are bins.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..interface import ActionTokenizer, DecodeOutput
from ..normalize import QuantileNormalizer
from ..validation import ArrayLike


class BinTokenizer(ActionTokenizer):
    """Uniform per-dim binning of the quantile-normalized actions.

    Args:
        horizon, action_dim: H and D.
        num_bins: bins per dim (= vocab size), 256 as in OpenVLA.
        normalizer: a fitted normalizer (None until ``fit``).
    """

    name = "bin"
    fixed_length = True

    def __init__(self, horizon: int, action_dim: int, num_bins: int = 256,
                 normalizer: QuantileNormalizer | None = None) -> None:
        if not isinstance(num_bins, int) or num_bins < 2:
            raise ValueError(f"num_bins must be an int >= 2, got {num_bins!r}")
        self.horizon, self.action_dim, self.num_bins = int(horizon), int(action_dim), num_bins
        self.normalizer = normalizer

    @property
    def vocab_size(self) -> int:
        return self.num_bins

    @property
    def num_tokens(self) -> int:
        return self.horizon * self.action_dim

    @property
    def bin_width(self) -> float:
        """Bin width in normalized units; the round-trip error is at most half of it."""
        return 2.0 / self.num_bins

    def fit(self, train_chunks: np.ndarray, *, val_chunks: np.ndarray | None = None,
            budget_seconds: float | None = None, steps: int | None = None, seed: int = 0,
            progress: bool = False) -> BinTokenizer:
        self._fit_normalizer(train_chunks)
        return self

    def encode(self, chunks: ArrayLike) -> np.ndarray:
        x, batched = self._normalized_chunks(chunks)  # (B, H, D) in [-1, 1]
        ids = np.floor((x.astype(np.float64) + 1.0) / self.bin_width).astype(np.int64)
        ids = np.clip(ids, 0, self.num_bins - 1).reshape(x.shape[0], -1)  # (B, H*D)
        return ids if batched else ids[0]

    def decode_with_validity(self, tokens: ArrayLike, *, mode: str = "strict",
                             num_steps: int = 1) -> DecodeOutput:
        ids, batched = self._decode_input(tokens, mode, num_steps)
        centres = -1.0 + (ids.numpy().astype(np.float64) + 0.5) * self.bin_width
        x = self._raw(centres.reshape(-1, self.horizon, self.action_dim))  # (B, H, D)
        return self._finish(x, np.ones(x.shape[0], bool), batched)

    def save_pretrained(self, path: str | Path) -> Path:
        return self._save_folder(path, {"num_bins": self.num_bins})

    @classmethod
    def from_pretrained(cls, path: str | Path) -> BinTokenizer:
        _, cfg, norm = cls._open_folder(path)
        return cls(cfg["horizon"], cfg["action_dim"], cfg["num_bins"], norm)
