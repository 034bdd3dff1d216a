"""catok's own ``.npz`` episode format (version 1).

Keys: ``actions`` (N, D) float32, ``episode_ends`` (E,) int64 exclusive cumulative ends,
optional ``observations`` (N, S), ``task_names`` (E,) str, ``instructions`` (E,) str,
``format_version`` = 1. This is the format of the bundled dataset and of ``catok data metaworld``.
"""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np

from .._io import atomic_write_bytes
from .episodes import EpisodeData

REQUIRED = ("actions", "episode_ends")


def read_npz(path: str | Path, action_key: str = "actions") -> EpisodeData:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"dataset file {str(path)!r} does not exist")
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable .npz file (truncated or not what its extension says): {e}") from e
    missing = [k for k in (action_key, "episode_ends") if k not in arrays]
    if missing:
        raise ValueError(f"{path}: missing key(s) {missing}; keys present: {sorted(arrays)}")
    actions = np.asarray(arrays[action_key], dtype=np.float32)
    return EpisodeData(
        actions=actions,
        episode_ends=arrays["episode_ends"],
        observations=arrays.get("observations"),
        task_names=arrays.get("task_names"),
        instructions=arrays.get("instructions"),
        source=str(path),
    )


def write_npz(path: str | Path, data: EpisodeData) -> None:
    """Write ``data`` atomically as catok .npz (compressed)."""
    arrays = {"actions": np.asarray(data.actions, dtype=np.float32),
              "episode_ends": np.asarray(data.episode_ends, dtype=np.int64),
              "format_version": np.int64(1)}
    if data.observations is not None:
        arrays["observations"] = np.asarray(data.observations, dtype=np.float32)
    for key in ("task_names", "instructions"):
        if getattr(data, key) is not None:
            arrays[key] = np.asarray(getattr(data, key), dtype=str)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())
