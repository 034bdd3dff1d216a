"""What a tokenizer encodes of a dataset's actions: some dims, relative to the state, normalized how.

The options of LeRobot's tokenizer training script, for a CATok tokenizer:

* ``encoded_dims``: the dataset's action dims the tokenizer encodes, in order, written as
  half-open ranges ``"0:6,7:23"`` (dims 0..5 and 7..22), as LeRobot writes them;
* ``relative_dims``: dims (numbered as in the dataset) taken relative to the state: every action
  of a chunk minus the state at the chunk's first step, ``a[t, d] - s[0, d]`` (the state vector
  ``state_key`` is indexed with the same dim numbers). Decoding with ``state=`` adds it back;
* ``normalization_mode``: how raw values map to the tokenizer's [-1, 1]: ``QUANTILES`` (q01/q99,
  the default), ``QUANTILE10`` (q10/q90), ``MIN_MAX`` (min/max) or ``IDENTITY`` (the actions are
  already in [-1, 1]). Values beyond the range are clipped in every mode. LeRobot's ``MEAN_STD``
  is refused: a mean/std scaling is unbounded, and CATok's decoder works on [-1, 1].

Saved beside ``normalizer.json`` as ``action_transform.json``; a folder without one encodes every
dim, absolute, with q01/q99.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

TRANSFORM_NAME = "action_transform.json"
# mode -> the (low, high) quantiles mapped to -1 / +1; None: fixed -1 / +1
NORMALIZATION_MODES: dict[str, tuple[float, float] | None] = {
    "QUANTILES": (0.01, 0.99),
    "QUANTILE10": (0.10, 0.90),
    "MIN_MAX": (0.0, 1.0),
    "IDENTITY": None,
}
MAX_FIT_CHUNKS = 20_000


def parse_ranges(text: str, source_dim: int) -> tuple[int, ...]:
    """``"0:6,7:23"`` (half-open ranges, or single dims ``"3"``) -> the dims, checked against source_dim."""
    dims: list[int] = []
    for part in str(text).split(","):
        part = part.strip()
        try:
            if ":" in part:
                lo, hi = (int(x) for x in part.split(":"))
                if hi <= lo:
                    raise ValueError
                dims.extend(range(lo, hi))
            else:
                dims.append(int(part))
        except ValueError:
            raise ValueError(
                f"dims {text!r}: {part!r} is not a dim or a range start:end with end > start "
                f"(e.g. '0:6,7:23')"
            ) from None
    bad = [d for d in dims if not 0 <= d < source_dim]
    if bad:
        raise ValueError(
            f"dims {text!r}: {bad} outside the actions' {source_dim} dims (0..{source_dim - 1})"
        )
    if len(set(dims)) != len(dims):
        raise ValueError(f"dims {text!r} name a dim twice")
    return tuple(dims)


@dataclass(frozen=True)
class ActionTransform:
    """Dataset actions (..., source_dim) <-> what the tokenizer encodes (..., len(encoded_dims))."""

    source_dim: int
    encoded_dims: tuple[int, ...]
    relative_dims: tuple[int, ...] = ()
    state_key: str | None = None
    normalization_mode: str = "QUANTILES"

    def __post_init__(self) -> None:
        if self.normalization_mode not in NORMALIZATION_MODES:
            hint = (
                " (unbounded; CATok's decoder works on [-1, 1])"
                if self.normalization_mode == "MEAN_STD"
                else ""
            )
            raise ValueError(
                f"normalization_mode {self.normalization_mode!r} is not supported{hint}; "
                f"expected one of {list(NORMALIZATION_MODES)}"
            )
        missing = [d for d in self.relative_dims if d not in self.encoded_dims]
        if missing:
            raise ValueError(
                f"relative dims {missing} are not among the encoded dims {list(self.encoded_dims)}"
            )

    @classmethod
    def from_options(
        cls,
        source_dim: int,
        encoded_dims: str | None = None,
        relative_dims: str | None = None,
        state_key: str | None = None,
        normalization_mode: str | None = None,
    ) -> ActionTransform | None:
        """The transform the options ask for; None when they ask for nothing (all dims, absolute, q01/q99)."""
        if encoded_dims is None and not relative_dims and normalization_mode in (None, "QUANTILES"):
            return None
        if relative_dims and state_key is None:
            raise ValueError(
                "relative dims need the state: give its key (--state-key, e.g. observation.state)"
            )
        encoded = parse_ranges(encoded_dims, source_dim) if encoded_dims else tuple(range(source_dim))
        relative = parse_ranges(relative_dims, source_dim) if relative_dims else ()
        mode = (normalization_mode or "QUANTILES").upper()
        return cls(source_dim, encoded, relative, state_key if relative else None, mode)

    @property
    def action_dim(self) -> int:
        """D of the tokenizer: the number of encoded dims."""
        return len(self.encoded_dims)

    @property
    def relative_positions(self) -> list[int]:
        """Where the relative dims sit among the encoded ones."""
        return [self.encoded_dims.index(d) for d in self.relative_dims]

    # ---- data ----------------------------------------------------------------------------------
    def apply(self, data: Any) -> Any:
        """EpisodeData of the dataset -> the encoded dims, marked so that chunks are made relative."""
        from .data.spec import select_dims

        if data.action_dim != self.source_dim:
            raise ValueError(
                f"{data.source} has {data.action_dim}-D actions; this transform is for "
                f"{self.source_dim}-D ones"
            )
        if self.relative_dims:
            if data.observations is None:
                raise ValueError(
                    f"relative dims {list(self.relative_dims)}: {data.source} has no state "
                    f"(load it with state_key={self.state_key!r})"
                )
            if data.observations.shape[1] <= max(self.relative_dims):
                raise ValueError(
                    f"relative dims {list(self.relative_dims)}: the state {self.state_key!r} has "
                    f"only {data.observations.shape[1]} dims"
                )
        out = (
            select_dims(data, self.encoded_dims)
            if self.encoded_dims != tuple(range(self.source_dim))
            else data
        )
        out = dataclasses.replace(out, extra={**out.extra, "action_transform": self})
        return out

    def fit_normalizer(
        self, data: Any, episodes: np.ndarray, seed: int, max_levels: int = 0, horizon: int = 1
    ) -> Any:
        """The normalizer of this mode, fitted on the training episodes' (relative) chunks of ``horizon``."""
        from .data.episodes import ChunkDataset
        from .normalize import QuantileNormalizer

        # absolute values are rows; relative ones depend on the step's offset in its chunk
        ds = ChunkDataset(data, episodes, horizon=horizon if self.relative_dims else 1)
        n = min(len(ds), MAX_FIT_CHUNKS)
        idx = np.random.default_rng(seed).choice(len(ds), size=n, replace=False) if n < len(ds) else None
        rows = ds.chunks(idx).reshape(-1, data.action_dim)
        q = NORMALIZATION_MODES[self.normalization_mode]
        if q is None:
            ones = np.ones(data.action_dim, np.float32)
            return QuantileNormalizer(-ones, ones).with_levels(rows, max_levels)
        return QuantileNormalizer.fit(rows, low=q[0], high=q[1], max_levels=max_levels)

    # ---- chunks --------------------------------------------------------------------------------
    def _state_offset(self, state: Any, like: Any) -> Any:
        """(B, S) or (S,) state -> (B, 1, D) offsets: the state on the relative dims, 0 elsewhere."""
        s = (
            state.detach().cpu().double().numpy()
            if isinstance(state, torch.Tensor)
            else np.asarray(state, np.float64)
        )
        if s.ndim == 1:
            s = s[None]
        if s.ndim != 2 or s.shape[1] <= max(self.relative_dims, default=-1):
            raise ValueError(
                f"state must be (B, S) or (S,) with S > {max(self.relative_dims, default=-1)} "
                f"(the relative dims {list(self.relative_dims)}), got shape {tuple(s.shape)}"
            )
        off = np.zeros((s.shape[0], 1, self.action_dim), np.float64)
        off[:, 0, self.relative_positions] = s[:, list(self.relative_dims)]
        if isinstance(like, torch.Tensor):
            return torch.as_tensor(off, dtype=like.dtype, device=like.device)
        return off.astype(np.asarray(like).dtype if np.asarray(like).dtype.kind == "f" else np.float32)

    def _check_batch(self, x: Any, off: Any) -> None:
        b = x.shape[0] if x.ndim == 3 else 1
        if off.shape[0] not in (1, b):
            raise ValueError(f"state has {off.shape[0]} rows but the actions are a batch of {b}")

    def to_relative(self, chunks: Any, state: Any) -> Any:
        """Chunks (B, H, D) or (H, D) of encoded dims, absolute -> relative to ``state`` (B, S) / (S,)."""
        if not self.relative_dims:
            return chunks
        off = self._state_offset(state, chunks)
        self._check_batch(chunks, off)
        return chunks - (off if chunks.ndim == 3 else off[0])

    def to_absolute(self, chunks: Any, state: Any) -> Any:
        """The inverse of ``to_relative``: decoded relative chunks plus the state on the relative dims."""
        if not self.relative_dims:
            return chunks
        off = self._state_offset(state, chunks)
        self._check_batch(chunks, off)
        return chunks + (off if chunks.ndim == 3 else off[0])

    def prepare(self, actions: Any, state: Any = None) -> Any:
        """What ``encode`` takes: dataset actions (..., source_dim) are cut to the encoded dims;
        with ``state`` the relative dims are made relative to it."""
        shape = getattr(actions, "shape", None)
        if shape is not None and len(shape) >= 2 and shape[-1] == self.source_dim != self.action_dim:
            actions = actions[..., list(self.encoded_dims)]
        return actions if state is None else self.to_relative(actions, state)

    def describe(self) -> str:
        """One line for the model card."""
        enc = ",".join(map(str, self.encoded_dims))
        rel = (
            (
                f"; relative to `{self.state_key}` on dims {','.join(map(str, self.relative_dims))} "
                f"(decode with `state=` to get absolute actions)"
            )
            if self.relative_dims
            else "; absolute"
        )
        return f"dims {enc} of {self.source_dim}{rel}; normalization {self.normalization_mode}"

    # ---- persistence ---------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {
            "type": "action_transform",
            "source_dim": self.source_dim,
            "encoded_dims": list(self.encoded_dims),
            "relative_dims": list(self.relative_dims),
            "state_key": self.state_key,
            "normalization_mode": self.normalization_mode,
        }

    @classmethod
    def from_dict(cls, d: dict) -> ActionTransform:
        if not isinstance(d, dict) or d.get("type") != "action_transform":
            raise ValueError(f"not an action transform (expected type 'action_transform'): {d!r:.200}")
        return cls(
            int(d["source_dim"]),
            tuple(int(x) for x in d["encoded_dims"]),
            tuple(int(x) for x in d.get("relative_dims", ())),
            d.get("state_key"),
            str(d.get("normalization_mode", "QUANTILES")),
        )

    def save(self, folder: str | Path) -> None:
        (Path(folder) / TRANSFORM_NAME).write_text(json.dumps(self.to_dict(), indent=2) + "\n")


def load_transform(folder: str | Path) -> ActionTransform | None:
    """The folder's transform, or None when it has none."""
    path = Path(folder) / TRANSFORM_NAME
    if not path.is_file():
        return None
    try:
        return ActionTransform.from_dict(json.loads(path.read_text()))
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"{path} is not a valid action transform: {e}") from e
