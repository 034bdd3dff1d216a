"""The catok memmap folder: ``actions.npy`` (N, D), ``episode_ends.npy`` (E,), optional
``observations.npy``, ``task_names.npy``, ``instructions.npy``; the "bigger than RAM" layout."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..._io import atomic_write_dir
from ..episodes import EpisodeData
from ._common import _list_keys


def _load_npy(path: Path, mmap: bool) -> np.ndarray:
    try:
        return np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise ValueError(f"{path}: not a readable .npy file (truncated or not what its extension "
                         f"says): {e}") from e


def read_memmap(path: str | Path, action_key: str | None = None, state_key: str | None = None) -> EpisodeData:
    """Read a catok memmap folder: ``actions.npy`` is memory-mapped (read on demand), the rest loaded.

    ``action_key`` / ``state_key`` name other ``.npy`` files of the folder (without ``.npy``).
    """
    path = Path(path)
    if not path.is_dir():
        raise ValueError(f"{path}: a memmap dataset is a folder (actions.npy + episode_ends.npy)")
    action_key = action_key or "actions"
    present = sorted(p.name for p in path.iterdir())
    missing = [f"{k}.npy" for k in (action_key, "episode_ends") if not (path / f"{k}.npy").is_file()]
    if state_key is not None and not (path / f"{state_key}.npy").is_file():
        missing.append(f"{state_key}.npy")
    if missing:
        raise ValueError(f"{path}: missing {missing}; files present: {_list_keys(present)}")
    actions = _load_npy(path / f"{action_key}.npy", mmap=True)
    if actions.ndim != 2 or actions.dtype.kind not in "fiu":
        raise ValueError(f"{path / f'{action_key}.npy'}: actions must be a numeric (N, D) array, "
                         f"got shape {actions.shape} dtype {actions.dtype}")
    ends = _load_npy(path / "episode_ends.npy", mmap=False)
    obs_name = state_key or "observations"
    obs = _load_npy(path / f"{obs_name}.npy", mmap=True) if (path / f"{obs_name}.npy").is_file() else None
    if obs is not None and obs.ndim == 1:
        obs = obs[:, None]
    text = {k: _load_npy(path / f"{k}.npy", mmap=False) if (path / f"{k}.npy").is_file() else None
            for k in ("task_names", "instructions")}
    return EpisodeData(actions=actions, episode_ends=ends, observations=obs, task_names=text["task_names"],
                       instructions=text["instructions"], source=str(path), extra={"format": "memmap"})


def write_memmap(path: str | Path, data: EpisodeData, block_rows: int = 1 << 20) -> Path:
    """Write ``data`` as a catok memmap folder, streaming ``block_rows`` rows at a time (atomically).

    Layout: ``actions.npy`` (N, D) float32, ``episode_ends.npy`` (E,) int64, optional
    ``observations.npy`` (N, S) float32, ``task_names.npy`` / ``instructions.npy`` (E,) unicode.
    """
    def write(tmp: Path) -> None:
        for key, arr in (("actions", data.actions), ("observations", data.observations)):
            if arr is None:
                continue
            out = np.lib.format.open_memmap(tmp / f"{key}.npy", mode="w+", dtype=np.float32,
                                            shape=(int(arr.shape[0]), int(arr.shape[1])))
            for lo in range(0, int(arr.shape[0]), block_rows):
                out[lo:lo + block_rows] = np.asarray(arr[lo:lo + block_rows], dtype=np.float32)
            out.flush()
            del out
        np.save(tmp / "episode_ends.npy", np.asarray(data.episode_ends, dtype=np.int64))
        for key in ("task_names", "instructions"):
            if getattr(data, key) is not None:
                np.save(tmp / f"{key}.npy", np.asarray(getattr(data, key), dtype=str))

    return atomic_write_dir(path, write)
