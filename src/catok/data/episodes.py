"""Episodes -> action chunks of horizon H, and the reproducible split by episode.

Chunks start at every ``stride``-th step of an episode and never cross an episode boundary: a chunk
that runs past the end of its episode is padded by repeating the episode's last action (the robot
holds its final command), so every step of every episode starts a chunk when stride=1.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)


@dataclass
class EpisodeData:
    """A set of episodes stored as one flat action array plus episode boundaries.

    Attributes:
        actions: (N, D) array-like supporting slicing (numpy array, np.memmap, h5py/zarr dataset).
        episode_ends: (E,) int64 exclusive end index of each episode, strictly increasing, last == N.
        observations: optional (N, S) state observations aligned with ``actions``.
        task_names: optional (E,) task name per episode.
        instructions: optional (E,) language instruction per episode.
        source: where the data came from (for messages and logs).
    """

    actions: Any
    episode_ends: np.ndarray
    observations: Any | None = None
    task_names: np.ndarray | None = None
    instructions: np.ndarray | None = None
    source: str = "<memory>"
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.episode_ends = np.asarray(self.episode_ends, dtype=np.int64).reshape(-1)
        shape = tuple(self.actions.shape)
        if len(shape) != 2:
            raise ValueError(f"{self.source}: actions must have shape (N, D), got {shape}")
        if len(self.episode_ends) == 0:
            raise ValueError(f"{self.source}: no episodes (episode_ends is empty)")
        lengths = np.diff(np.concatenate([[0], self.episode_ends]))
        if (lengths <= 0).any():
            bad = int(np.flatnonzero(lengths <= 0)[0])
            raise ValueError(
                f"{self.source}: episode {bad} is empty or episode_ends is not strictly increasing "
                f"(episode_ends[{bad}] = {int(self.episode_ends[bad])})"
            )
        if self.episode_ends[-1] != shape[0]:
            raise ValueError(
                f"{self.source}: ragged episodes: episode_ends ends at {int(self.episode_ends[-1])} but "
                f"there are {shape[0]} action rows"
            )
        if self.observations is not None and self.observations.shape[0] != shape[0]:
            raise ValueError(
                f"{self.source}: observations have {self.observations.shape[0]} rows but actions have {shape[0]}"
            )
        for name in ("task_names", "instructions"):
            value = getattr(self, name)
            if value is not None and len(value) != len(self.episode_ends):
                raise ValueError(
                    f"{self.source}: {name} has {len(value)} entries but there are {len(self.episode_ends)} episodes"
                )

    @property
    def num_episodes(self) -> int:
        return len(self.episode_ends)

    @property
    def num_steps(self) -> int:
        return int(self.episode_ends[-1])

    @property
    def action_dim(self) -> int:
        return int(self.actions.shape[1])

    @property
    def episode_starts(self) -> np.ndarray:
        return np.concatenate([[0], self.episode_ends[:-1]]).astype(np.int64)

    @property
    def episode_lengths(self) -> np.ndarray:
        return self.episode_ends - self.episode_starts

    def episode(self, i: int) -> np.ndarray:
        """(L, D) float32 actions of episode i."""
        return np.asarray(self.actions[int(self.episode_starts[i]):int(self.episode_ends[i])], dtype=np.float32)

    def check_finite(self, block: int = 1 << 20) -> None:
        """Raise ValueError naming the episode and step of the first NaN/inf action (reads in blocks)."""
        for lo in range(0, self.num_steps, block):
            part = np.asarray(self.actions[lo:lo + block])
            bad = ~np.isfinite(part)
            if bad.any():
                row = lo + int(np.flatnonzero(bad.any(axis=1))[0])
                ep = int(np.searchsorted(self.episode_ends, row, side="right"))
                step = row - int(self.episode_starts[ep])
                raise ValueError(f"{self.source}: NaN/inf action in episode {ep} at step {step} (row {row})")


def split_episodes(num_episodes: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Seeded split of episode indices into (train, val); val has at least one episode when E >= 2."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    perm = np.random.default_rng(seed).permutation(num_episodes)
    n_val = int(round(val_fraction * num_episodes))
    if val_fraction > 0 and num_episodes >= 2:
        n_val = min(max(n_val, 1), num_episodes - 1)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


class ChunkDataset:
    """All chunks of horizon H (every ``stride`` steps) of the chosen episodes, read on demand.

    ``chunks(idx)`` reads only the rows it needs, so data that lives on disk (memmap, HDF5, zarr)
    is never loaded whole.
    """

    def __init__(self, data: EpisodeData, episodes: np.ndarray | None, horizon: int, stride: int = 1) -> None:
        if horizon <= 0 or stride <= 0:
            raise ValueError(f"horizon and stride must be positive, got horizon={horizon}, stride={stride}")
        self.data = data
        self.horizon = horizon
        self.episodes = np.arange(data.num_episodes) if episodes is None else np.asarray(episodes, dtype=np.int64)
        starts, ends = data.episode_starts, data.episode_ends
        rows, eps = [], []
        for e in self.episodes:
            s = np.arange(starts[e], ends[e], stride, dtype=np.int64)
            rows.append(s)
            eps.append(np.full(len(s), e, dtype=np.int64))
        self.start_rows = np.concatenate(rows) if rows else np.zeros(0, np.int64)  # (M,) global start row
        self.chunk_episode = np.concatenate(eps) if eps else np.zeros(0, np.int64)  # (M,) episode of chunk
        self._in_memory = isinstance(data.actions, np.ndarray)

    def __len__(self) -> int:
        return len(self.start_rows)

    def row_indices(self, idx: np.ndarray) -> np.ndarray:
        """(n,) chunk ids -> (n, H) global action rows, clipped to each chunk's episode end (padding)."""
        last = self.data.episode_ends[self.chunk_episode[idx]] - 1  # (n,)
        rows = self.start_rows[idx, None] + np.arange(self.horizon)[None]  # (n, H)
        return np.minimum(rows, last[:, None])

    def chunks(self, idx: np.ndarray | None = None) -> np.ndarray:
        """(n,) chunk ids (all if None) -> (n, H, D) float32 raw actions."""
        idx = np.arange(len(self)) if idx is None else np.asarray(idx, dtype=np.int64)
        rows = self.row_indices(idx)
        if self._in_memory:
            return np.asarray(self.data.actions[rows], dtype=np.float32)
        # Lazy backends: one contiguous slice read per chunk.
        out = np.empty((len(idx), self.horizon, self.data.action_dim), dtype=np.float32)
        for j, r in enumerate(rows):
            block = np.asarray(self.data.actions[int(r[0]):int(r[-1]) + 1], dtype=np.float32)
            out[j] = block[r - r[0]]
        return out

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """n chunks drawn uniformly with replacement: (n, H, D)."""
        return self.chunks(rng.integers(0, len(self), size=n))
