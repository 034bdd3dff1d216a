"""The benchmark's data: the seeded episode split into training and held-out chunks.

Axes: N chunks, H horizon, D action dims.
"""

from __future__ import annotations

import numpy as np

from ..data import ChunkDataset, EpisodeData, split_data


def split_chunks(data: EpisodeData, horizon: int, val_fraction: float = 0.1, seed: int = 0,
                 stride: int = 1) -> tuple[np.ndarray, np.ndarray, dict]:
    """Seeded episode split (``split_data``: the one ``catok train`` makes, within each source of a
    mixture) -> (train (N, H, D), val (M, H, D), the split's record)."""
    split = split_data(data, val_fraction, seed)
    train = ChunkDataset(data, split.train, horizon, stride).chunks()
    val = ChunkDataset(data, split.val, horizon, stride).chunks()
    if len(train) == 0 or len(val) == 0:
        raise ValueError(f"{data.source}: the split has {len(train)} training and {len(val)} held-out chunks "
                         f"of horizon {horizon}; need episodes on both sides")
    record = {"seed": seed, "val_fraction": val_fraction, "stride": stride,
              "train_episodes": len(split.train), "val_episodes": len(split.val), "train_chunks": len(train),
              "val_chunks": len(val), "val_episode_ids": split.val.tolist(), "by_source": split.by_source}
    return train, val, record


def sizing_chunks(data: EpisodeData, horizon: int, val_fraction: float = 0.1, seed: int = 0,
                  stride: int = 1) -> tuple[ChunkDataset, ChunkDataset] | None:
    """The default's K is chosen on whole episodes, as ``catok train`` chooses it: the training
    episodes of :func:`split_chunks` split again, a seeded ``val_fraction`` of them (at least one)
    held out -> (sizing-train, sizing-val chunk datasets; with fewer than
    ``catok.sizing.MIN_VAL_EPISODES`` held out, K is cross-validated over both); None with fewer
    than 2 training episodes. The benchmark's held-out episodes are never among them."""
    train_ids = split_data(data, val_fraction, seed).train
    if len(train_ids) < 2:
        return None
    ids = np.random.default_rng(seed + 1).permutation(train_ids)
    n_val = min(len(ids) - 1, max(1, round(val_fraction * len(ids))))
    train = ChunkDataset(data, np.sort(ids[n_val:]), horizon, stride)
    val = ChunkDataset(data, np.sort(ids[:n_val]), horizon, stride)
    return (train, val) if len(train) and len(val) else None


def subsample(n: int, limit: int) -> np.ndarray:
    """Evenly spaced indices of at most ``limit`` of n items (all when limit <= 0)."""
    if limit <= 0 or n <= limit:
        return np.arange(n)
    return np.linspace(0, n - 1, limit).astype(np.int64)
