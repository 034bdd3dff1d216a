"""Episodes -> action chunks of horizon H, and the reproducible split by episode.

Chunks start at every ``stride``-th step of an episode and never cross an episode boundary: a chunk
that runs past the end of its episode is padded by repeating the episode's last action (the robot
holds its final command), so every step of every episode starts a chunk when stride=1.

Actions may live on disk: :class:`EpisodeData` only needs an ``(N, D)`` array-like that supports
``shape`` and row slicing (the lazy row arrays of :mod:`catok.data.lazy` give HDF5 / zarr /
memory-mapped data that interface), and :class:`ChunkDataset` keeps O(episodes) index memory (not
O(steps)), so a dataset much larger than RAM can be sampled.

A dataset can be a *mixture* of sources (``load_data("a.h5:1,b:5")``): then
``EpisodeData.episode_source`` gives each episode's source and ``ChunkDataset.sample`` first draws
the source of every chunk with probability proportional to ``source_weights`` (among the sources
that have chunks in that dataset), then a chunk uniformly among that source's chunks.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .lazy import BlockCache, ColumnSelect, ConcatRows, LazyRows, is_lazy
from .names import display_source

__all__ = ["BlockCache", "ChunkDataset", "ColumnSelect", "ConcatRows", "EpisodeData", "EpisodeSplit",
           "LazyRows", "add_training_episodes", "is_lazy", "split_data", "split_episodes"]



@dataclass
class EpisodeData:
    """A set of episodes stored as one flat action array plus episode boundaries.

    Attributes:
        actions: (N, D) array-like supporting slicing (numpy array, np.memmap, one of the lazy
            array-likes of this module, h5py/zarr dataset).
        episode_ends: (E,) int64 exclusive end index of each episode, strictly increasing, last == N.
        observations: optional (N, S) state observations aligned with ``actions``.
        images: optional (N, h, w, 3) uint8 camera images aligned with ``actions`` (the image seen
            when each action was taken), for vision-language policies.
        task_names: optional (E,) task name per episode.
        instructions: optional (E,) language instruction per episode.
        source: where the data came from (for messages and logs).
        extra: format-specific details (e.g. ``episode_names`` of HDF5 demos, the LeRobot
            ``episode_index`` of each episode, ``sources``: the per-source EpisodeData of a mixture).
        episode_source: mixtures only: (E,) int64 source id of each episode.
        source_weights: mixtures only: (S,) positive sampling weight per source.
        source_names: mixtures only: (S,) name (path or bundled name) per source.
    """

    actions: Any
    episode_ends: np.ndarray
    observations: Any | None = None
    images: Any | None = None
    task_names: np.ndarray | None = None
    instructions: np.ndarray | None = None
    source: str = "<memory>"
    extra: dict = field(default_factory=dict)
    episode_source: np.ndarray | None = None
    source_weights: np.ndarray | None = None
    source_names: list[str] | None = None

    def __post_init__(self) -> None:
        self.episode_ends = np.asarray(self.episode_ends).reshape(-1)
        ends = self.episode_ends
        if ends.dtype.kind not in "iu" and ends.size and not np.all(np.mod(ends, 1) == 0):
            raise ValueError(f"{self.source}: episode_ends must be integers, got dtype {ends.dtype}")
        self.episode_ends = self.episode_ends.astype(np.int64)
        shape = tuple(self.actions.shape)
        if len(shape) != 2:
            raise ValueError(f"{self.source}: actions must have shape (N, D), got {shape}")
        if shape[1] == 0:
            raise ValueError(f"{self.source}: actions have no dims (shape {shape})")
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
        if self.observations is not None:
            obs_shape = tuple(self.observations.shape)
            if len(obs_shape) != 2 or obs_shape[0] != shape[0]:
                raise ValueError(
                    f"{self.source}: observations have shape {obs_shape} but actions have {shape[0]} rows "
                    f"(expected ({shape[0]}, S))"
                )
        if self.images is not None:
            img_shape = tuple(self.images.shape)
            if len(img_shape) != 4 or img_shape[0] != shape[0] or img_shape[3] != 3:
                raise ValueError(
                    f"{self.source}: images have shape {img_shape}, expected ({shape[0]}, h, w, 3) "
                    f"(one RGB image per action row)"
                )
            if np.dtype(self.images.dtype) != np.uint8:
                raise ValueError(f"{self.source}: images must be uint8 RGB, got dtype {self.images.dtype}")
        for name in ("task_names", "instructions"):
            value = getattr(self, name)
            if value is not None and len(value) != len(self.episode_ends):
                raise ValueError(
                    f"{self.source}: {name} has {len(value)} entries but there are "
                    f"{len(self.episode_ends)} episodes"
                )
        self._check_mixture()

    def _check_mixture(self) -> None:
        fields = (self.episode_source, self.source_weights, self.source_names)
        if all(f is None for f in fields):
            return
        if any(f is None for f in fields):
            raise ValueError(f"{self.source}: episode_source, source_weights and source_names go together")
        self.episode_source = np.asarray(self.episode_source, dtype=np.int64).reshape(-1)
        self.source_weights = np.asarray(self.source_weights, dtype=np.float64).reshape(-1)
        self.source_names = [str(s) for s in self.source_names]
        n_src = len(self.source_names)
        if len(self.source_weights) != n_src:
            raise ValueError(f"{self.source}: {len(self.source_weights)} source weights for {n_src} sources")
        if not (np.isfinite(self.source_weights).all() and (self.source_weights > 0).all()):
            raise ValueError(f"{self.source}: source weights must be positive numbers, "
                             f"got {self.source_weights}")
        if len(self.episode_source) != self.num_episodes:
            raise ValueError(f"{self.source}: episode_source has {len(self.episode_source)} entries "
                             f"for {self.num_episodes} episodes")
        if self.episode_source.size and (self.episode_source.min() < 0 or self.episode_source.max() >= n_src):
            raise ValueError(f"{self.source}: episode_source has ids outside 0..{n_src - 1}")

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
    def is_mixture(self) -> bool:
        return self.episode_source is not None

    @property
    def num_sources(self) -> int:
        return len(self.source_names) if self.source_names is not None else 1

    @property
    def episode_starts(self) -> np.ndarray:
        return np.concatenate([[0], self.episode_ends[:-1]]).astype(np.int64)

    @property
    def episode_lengths(self) -> np.ndarray:
        return self.episode_ends - self.episode_starts

    def episode(self, i: int) -> np.ndarray:
        """(L, D) float32 actions of episode i."""
        lo, hi = int(self.episode_starts[i]), int(self.episode_ends[i])
        return np.asarray(self.actions[lo:hi], dtype=np.float32)

    def check_finite(self, block: int = 1 << 20) -> None:
        """Raise ValueError naming the episode and step of the first NaN/inf action (reads in blocks)."""
        for lo in range(0, self.num_steps, block):
            part = np.asarray(self.actions[lo:lo + block])
            bad = ~np.isfinite(part)
            if bad.any():
                row = lo + int(np.flatnonzero(bad.any(axis=1))[0])
                ep = int(np.searchsorted(self.episode_ends, row, side="right"))
                step = row - int(self.episode_starts[ep])
                names = self.extra.get("episode_names")
                named = f" ({names[ep]})" if names is not None and ep < len(names) else ""
                dims = np.flatnonzero(bad[row - lo]).tolist()
                raise ValueError(f"{self.source}: NaN/inf action in episode {ep}{named} at step {step} "
                                 f"(row {row}, dims {dims})")


def split_episodes(num_episodes: int, val_fraction: float, seed: int,
                   groups: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Seeded split of episode indices into (train, val); val has at least one episode when E >= 2.

    With ``groups`` ((E,) ints, e.g. ``EpisodeData.episode_source`` of a mixture) the split is made
    within each group (seeded by ``(seed, group)``), so every group with >= 2 episodes has
    validation episodes. Without it the result is the same as it always was.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    if groups is not None:
        groups = np.asarray(groups, dtype=np.int64).reshape(-1)
        if len(groups) != num_episodes:
            raise ValueError(f"groups has {len(groups)} entries for {num_episodes} episodes")
        train, val = [], []
        for g in np.unique(groups):
            members = np.flatnonzero(groups == g)
            perm = members[np.random.default_rng([seed, int(g)]).permutation(len(members))]
            n_val = _n_val(len(members), val_fraction)
            train.append(perm[n_val:])
            val.append(perm[:n_val])
        return np.sort(np.concatenate(train)).astype(np.int64), np.sort(np.concatenate(val)).astype(np.int64)
    perm = np.random.default_rng(seed).permutation(num_episodes)
    n_val = _n_val(num_episodes, val_fraction)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def _n_val(n: int, val_fraction: float) -> int:
    n_val = int(round(val_fraction * n))
    if val_fraction > 0 and n >= 2:
        n_val = min(max(n_val, 1), n - 1)
    return n_val


@dataclass(frozen=True, eq=False)
class EpisodeSplit:
    """A seeded split of a dataset's episodes; unpacks as ``train, val = split``.

    Attributes:
        train, val: (E_train,) and (E_val,) sorted int64 episode indices.
        seed, val_fraction: the arguments of the split.
        by_source: True when the split was made within each source of a mixture.
    """

    train: np.ndarray
    val: np.ndarray
    seed: int
    val_fraction: float
    by_source: bool = False

    def __iter__(self):
        return iter((self.train, self.val))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready record of the split (the keys of ``split.json`` written by ``catok train``, and
        how it was made)."""
        return {"train": self.train.tolist(), "val": self.val.tolist(), "seed": int(self.seed),
                "val_fraction": float(self.val_fraction), "by_source": bool(self.by_source)}


def split_data(data: EpisodeData, val_fraction: float, seed: int) -> EpisodeSplit:
    """The episode split of ``data``, made within each source for a mixture.

    The split ``catok train`` makes (``split_episodes`` grouped by ``episode_source``); ``catok bench``
    and ``catok analyze`` use this, so with the same seed and fraction they hold out the same episodes.
    """
    train, val = split_episodes(data.num_episodes, val_fraction, seed, groups=data.episode_source)
    return EpisodeSplit(train, val, int(seed), float(val_fraction), data.is_mixture)


def add_training_episodes(
    data: EpisodeData, split: EpisodeSplit, extra: EpisodeData
) -> tuple[EpisodeData, EpisodeSplit, dict[str, Any]]:
    """``data`` followed by all episodes of ``extra``, and ``split`` with those episodes on its training side.

    The held-out episodes stay those of ``split`` (ids into ``data``, which comes first), so a run with
    more training data is scored on the same chunks as one without (``catok train --extra-train``).
    Only actions are merged (observations only when both sets have them of one width).

    Returns:
        (merged data, the split with the added training ids, a JSON-ready record of what was added).

    Raises:
        ValueError: the action dims differ, either set is a mixture, or an episode of ``extra`` repeats
            a held-out episode of ``data`` (it would leak the held-out set into training).
    """
    name, extra_name = display_source(data.source), display_source(extra.source)
    if extra.action_dim != data.action_dim:
        raise ValueError(
            f"extra training data {extra_name} has {extra.action_dim}-D actions, "
            f"{name} has {data.action_dim}-D"
        )
    for d in (data, extra):
        if d.is_mixture:
            raise ValueError(f"extra training episodes cannot be merged with the mixture {d.source}; "
                             "give single datasets")
    a, b = np.asarray(data.actions, np.float32), np.asarray(extra.actions, np.float32)
    held_out = {
        a[s:e].tobytes()
        for s, e in zip(data.episode_starts[split.val], data.episode_ends[split.val], strict=True)
    }
    leaked = [
        k
        for k, (s, e) in enumerate(zip(extra.episode_starts, extra.episode_ends, strict=True))
        if b[s:e].tobytes() in held_out
    ]
    if leaked:
        raise ValueError(
            f"extra training data {extra_name}: episodes {leaked[:10]} repeat held-out episodes of {name}"
        )
    obs = None
    if data.observations is not None and extra.observations is not None:
        oa, ob = np.asarray(data.observations, np.float32), np.asarray(extra.observations, np.float32)
        obs = np.concatenate([oa, ob]) if oa.shape[1] == ob.shape[1] else None
    merged = EpisodeData(
        actions=np.concatenate([a, b]),
        episode_ends=np.concatenate([data.episode_ends, extra.episode_ends + len(a)]),
        observations=obs,
        source=f"{name} + {extra_name} (training only)",
    )
    added = np.arange(data.num_episodes, merged.num_episodes, dtype=np.int64)
    new_split = EpisodeSplit(np.concatenate([split.train, added]), split.val, split.seed, split.val_fraction)
    added_info = {"source": extra_name, "episodes": int(extra.num_episodes), "steps": int(len(b))}
    return merged, new_split, added_info


class ChunkDataset:
    """All chunks of horizon H (every ``stride`` steps) of the chosen episodes, read on demand.

    Chunk ids run over the episodes in the order given, and within an episode by start step.
    ``chunks(idx)`` reads only the rows it needs (one read per episode touched), so data that lives
    on disk (memmap, HDF5, zarr) is never loaded whole; the index takes O(episodes) memory.
    """

    def __init__(self, data: EpisodeData, episodes: np.ndarray | None, horizon: int, stride: int = 1) -> None:
        if horizon <= 0 or stride <= 0:
            raise ValueError(f"horizon and stride must be positive, got horizon={horizon}, stride={stride}")
        self.data = data
        self.horizon = horizon
        self.stride = stride
        eps = np.arange(data.num_episodes) if episodes is None else np.asarray(episodes, dtype=np.int64)
        self.episodes = eps.reshape(-1)
        if self.episodes.size and (self.episodes.min() < 0 or self.episodes.max() >= data.num_episodes):
            raise ValueError(f"{data.source}: episode ids outside 0..{data.num_episodes - 1}")
        self._ep_start, self._ep_end = data.episode_starts, data.episode_ends
        self._counts = (self._ep_end[self.episodes] - self._ep_start[self.episodes] + stride - 1) // stride
        self._cum = np.cumsum(self._counts).astype(np.int64)  # (E',) chunks up to and including episode k
        self._first = self._cum - self._counts  # (E',) first chunk id of episode k
        actions = data.actions
        self._in_memory = isinstance(actions, np.ndarray) or bool(getattr(actions, "fancy_fast", False))
        self._start_rows: np.ndarray | None = None
        self._chunk_episode: np.ndarray | None = None
        self._mix = self._mixture_index()

    def __len__(self) -> int:
        return int(self._cum[-1]) if len(self._cum) else 0

    def locate(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n,) chunk ids -> ((n,) episode, (n,) global start row)."""
        idx = np.asarray(idx, dtype=np.int64)
        n = len(self)
        idx = np.where(idx < 0, idx + n, idx)
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise IndexError(f"chunk index out of range for {n} chunks")
        k = np.searchsorted(self._cum, idx, side="right")
        ep = self.episodes[k]
        return ep, self._ep_start[ep] + self.stride * (idx - self._first[k])

    @property
    def start_rows(self) -> np.ndarray:
        """(M,) global start row of every chunk (materialized on first use: O(M) memory)."""
        if self._start_rows is None:
            self._chunk_episode, self._start_rows = self.locate(np.arange(len(self), dtype=np.int64))
        return self._start_rows

    @property
    def chunk_episode(self) -> np.ndarray:
        """(M,) episode of every chunk (materialized on first use: O(M) memory)."""
        if self._chunk_episode is None:
            self._chunk_episode, self._start_rows = self.locate(np.arange(len(self), dtype=np.int64))
        return self._chunk_episode

    def chunk_source(self, idx: np.ndarray) -> np.ndarray:
        """(n,) chunk ids -> (n,) source id (all 0 without a mixture)."""
        ep, _ = self.locate(idx)
        if self.data.episode_source is None:
            return np.zeros(len(ep), np.int64)
        return self.data.episode_source[ep]

    def row_indices(self, idx: np.ndarray) -> np.ndarray:
        """(n,) chunk ids -> (n, H) global action rows, clipped to each chunk's episode end (padding)."""
        ep, start = self.locate(idx)
        rows = start[:, None] + np.arange(self.horizon)[None]  # (n, H)
        return np.minimum(rows, (self._ep_end[ep] - 1)[:, None])

    def chunks(self, idx: np.ndarray | None = None) -> np.ndarray:
        """(n,) chunk ids (all if None) -> (n, H, D) float32 raw actions (``catok.action_transform``'s
        relative dims of ``extra["action_transform"]``: minus the state at the chunk's first step)."""
        idx = np.arange(len(self)) if idx is None else np.asarray(idx, dtype=np.int64).reshape(-1)
        out, t = self._read(idx), self.data.extra.get("action_transform")
        if t is not None and t.relative_dims and len(idx):
            out = t.to_relative(out, np.asarray(self.data.observations[self.row_indices(idx)[:, 0]]))
        return out.astype(np.float32, copy=False)

    def _read(self, idx: np.ndarray) -> np.ndarray:
        rows = self.row_indices(idx)
        actions = self.data.actions
        if self._in_memory:
            return np.asarray(actions[rows], dtype=np.float32)
        # Lazy backends: one contiguous read per episode touched (chunks never cross episodes).
        out = np.empty((len(idx), self.horizon, self.data.action_dim), dtype=np.float32)
        if not len(idx):
            return out
        lo_row, hi_row = rows[:, 0], rows[:, -1] + 1
        ep = np.searchsorted(self._ep_end, lo_row, side="right")
        order = np.argsort(ep, kind="stable")
        bounds = np.flatnonzero(np.diff(ep[order])) + 1
        for group in np.split(order, bounds):
            lo, hi = int(lo_row[group].min()), int(hi_row[group].max())
            if hi - lo <= max(4096, 4 * self.horizon * len(group)):
                block = np.asarray(actions[lo:hi], dtype=np.float32)
                out[group] = block[rows[group] - lo]
            else:  # a few chunks far apart in one long episode: read each chunk alone
                for j in group:
                    r = rows[j]
                    block = np.asarray(actions[int(r[0]):int(r[-1]) + 1], dtype=np.float32)
                    out[j] = block[r - r[0]]
        return out

    # ---- sampling -------------------------------------------------------------------------------

    def _mixture_index(self) -> dict | None:
        d = self.data
        if d.episode_source is None or d.source_weights is None or not len(self.episodes):
            return None
        n_src = len(d.source_weights)
        src = d.episode_source[self.episodes]  # (E',)
        order = np.argsort(src, kind="stable")  # listed episodes grouped by source
        counts_sorted = self._counts[order]
        per_source = np.bincount(src, weights=self._counts, minlength=n_src).astype(np.int64)
        present = per_source > 0
        p = np.where(present, d.source_weights, 0.0)
        return {"order": order, "cum": np.cumsum(counts_sorted), "counts_sorted": counts_sorted,
                "count": per_source, "first": np.cumsum(per_source) - per_source, "p": p / p.sum()}

    def source_probabilities(self) -> np.ndarray | None:
        """(S,) probability that a sampled chunk comes from each source (None without a mixture)."""
        return None if self._mix is None else self._mix["p"].copy()

    def sample_indices(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """n chunk ids with replacement: uniform over chunks, or source-weighted for a mixture."""
        if len(self) == 0:
            raise ValueError(f"{self.data.source}: no chunks to sample")
        m = self._mix
        if m is None:
            return rng.integers(0, len(self), size=n)
        s = rng.choice(len(m["p"]), size=n, p=m["p"])
        g = m["first"][s] + rng.integers(0, m["count"][s])  # position among chunks grouped by source
        j = np.searchsorted(m["cum"], g, side="right")
        within = g - (m["cum"][j] - m["counts_sorted"][j])
        return self._first[m["order"][j]] + within

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """n chunks drawn with replacement (uniformly, or source-weighted for a mixture): (n, H, D)."""
        return self.chunks(self.sample_indices(rng, n))
