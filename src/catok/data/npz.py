"""catok's own ``.npz`` episode format (version 1).

Keys: ``actions`` (N, D) float32, ``episode_ends`` (E,) int64 exclusive cumulative ends,
optional ``observations`` (N, S), ``images`` (N, h, w, 3) uint8,
``task_names`` (E,) str, ``instructions`` (E,) str,
``format_version`` = 1. This is the format of the bundled dataset and of ``catok data metaworld``.

An ``.npz`` is read whole into memory (it is usually compressed, so it cannot be memory-mapped);
for data larger than RAM use the memory-mapped folder layout of :mod:`catok.data.formats`
(``actions.npy`` + ``episode_ends.npy``, see :func:`catok.data.formats.write_memmap`).
"""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np

from .._io import atomic_write_bytes
from .episodes import EpisodeData

REQUIRED = ("actions", "episode_ends")
ZIP_MAGIC = b"PK\x03\x04"
EMPTY_ZIP_MAGIC = b"PK\x05\x06"


def read_npz(path: str | Path, action_key: str = "actions", state_key: str | None = None) -> EpisodeData:
    """Read a catok ``.npz``.

    Args:
        path: the file.
        action_key: the key of the (N, D) actions (default ``actions``).
        state_key: the key of (N, S) observations; default ``observations`` when present.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"dataset file {str(path)!r} does not exist")
    action_key = action_key or "actions"
    with path.open("rb") as fh:
        magic = fh.read(4)
    if magic not in (ZIP_MAGIC, EMPTY_ZIP_MAGIC):
        raise ValueError(f"{path}: not a .npz file (no zip signature; the file is not what its "
                         f"extension says)")
    try:
        with np.load(path, allow_pickle=False) as f:
            keys = list(f.files)
            wanted = [k for k in (action_key, "episode_ends", state_key or "observations", "task_names",
                                  "instructions", "images") if k in keys]
            arrays = {k: f[k] for k in wanted}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as e:
        raise ValueError(f"{path}: not a readable .npz file (truncated or not what its extension "
                         f"says): {e}") from e
    missing = [k for k in (action_key, "episode_ends") if k not in arrays]
    if state_key is not None and state_key not in arrays:
        missing.append(state_key)
    if missing:
        raise ValueError(f"{path}: missing key(s) {missing}; keys present: {sorted(keys)}")
    actions = arrays[action_key]
    if actions.ndim != 2:
        raise ValueError(f"{path}: {action_key!r} must have shape (N, D), got {actions.shape}")
    if actions.dtype.kind not in "fiub":
        raise ValueError(f"{path}: {action_key!r} has non-numeric dtype {actions.dtype}")
    obs = arrays.get(state_key or "observations")
    if obs is not None and obs.ndim == 1:
        obs = obs[:, None]
    return EpisodeData(
        actions=np.asarray(actions, dtype=np.float32),
        episode_ends=arrays["episode_ends"],
        observations=obs,
        images=arrays.get("images"),
        task_names=arrays.get("task_names"),
        instructions=arrays.get("instructions"),
        source=str(path),
        extra={"format": "npz"},
    )


def write_npz(path: str | Path, data: EpisodeData) -> None:
    """Write ``data`` atomically as catok .npz (compressed; the whole dataset passes through memory)."""
    arrays = {"actions": np.asarray(data.actions, dtype=np.float32),
              "episode_ends": np.asarray(data.episode_ends, dtype=np.int64),
              "format_version": np.int64(1)}
    if data.observations is not None:
        arrays["observations"] = np.asarray(data.observations, dtype=np.float32)
    if data.images is not None:
        arrays["images"] = np.asarray(data.images, dtype=np.uint8)
    for key in ("task_names", "instructions"):
        if getattr(data, key) is not None:
            arrays[key] = np.asarray(getattr(data, key), dtype=str)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())
