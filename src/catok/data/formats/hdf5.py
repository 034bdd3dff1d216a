"""HDF5 files: robomimic / LIBERO ``data/demo_N/actions`` (read lazily, one demo at a time), and the
replay-buffer layout ``data/action`` + ``meta/episode_ends`` stored in HDF5."""

from __future__ import annotations

import json
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

from ..episodes import EpisodeData
from ..lazy import ConcatRows
from ._common import _SNIFF_WORDS, _import, _list_keys, _natural_key, _sniff

H5_WHOLE_READ_ROWS = 4096
H5_OPEN_DATASETS = 256


class H5Rows(ConcatRows):
    """Per-demo HDF5 datasets (``data/demo_N/actions``) seen as one (N, D) array, with O(1) Python
    objects: no h5py object is kept per demo (HDF5 holds ~20 KB of state per open dataset, 600 MB
    for 30k demos).

    A demo stored contiguously without filters (what robomimic and LIBERO write) is read straight
    from a read-only ``np.memmap`` of the file at the byte offset HDF5 reports; a chunked or
    compressed demo is opened by name on demand (an LRU of ``H5_OPEN_DATASETS`` open datasets)
    and read whole when it has at most ``H5_WHOLE_READ_ROWS`` rows (one h5py call), then sliced.
    """

    def __init__(self, file: Any, paths: list[str], lengths: list[int], dim: int, dtype: np.dtype,
                 byte_offsets: list[int], name: str) -> None:
        self.file = file  # keeps the h5py.File open as long as the data is used
        self.paths = paths
        self.lengths = np.asarray(lengths, dtype=np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)]).astype(np.int64)
        self.byte_offsets = np.asarray(byte_offsets, dtype=np.int64)  # -1: not contiguous
        self.shape = (int(self.offsets[-1]), int(dim))
        self.dtype = np.dtype(dtype)
        self.name = name
        self.parts = []
        self._row_bytes = int(dim) * self.dtype.itemsize
        mapped = (self.byte_offsets >= 0).any()
        self._mm = np.memmap(file.filename, mode="r", dtype=np.uint8) if mapped else None
        self._open: OrderedDict[int, Any] = OrderedDict()

    def _fancy_part(self, k: int) -> Any | None:
        return None

    def _dataset(self, k: int) -> Any:
        ds = self._open.get(k)
        if ds is None:
            ds = self.file[self.paths[k]]
            self._open[k] = ds
            if len(self._open) > H5_OPEN_DATASETS:
                self._open.popitem(last=False)
        else:
            self._open.move_to_end(k)
        return ds

    def read_part(self, k: int, lo: int, hi: int) -> np.ndarray:
        off = int(self.byte_offsets[k])
        try:
            if off >= 0:
                raw = self._mm[off + lo * self._row_bytes:off + hi * self._row_bytes]
                return np.array(raw.view(self.dtype).reshape(hi - lo, self.shape[1]))
            ds = self._dataset(k)
            if self.lengths[k] <= H5_WHOLE_READ_ROWS:
                return np.asarray(ds[()])[lo:hi]
            return np.asarray(ds[lo:hi])
        except (OSError, RuntimeError, ValueError) as e:
            raise ValueError(f"{self.name}: could not read {self.paths[k]} ({e}); the file may be "
                             f"truncated") from e


def _h5_keys(group: Any, h5py: Any, prefix: str = "") -> list[str]:
    out = []
    for k, v in group.items():
        if isinstance(v, h5py.Group):
            out.extend(_h5_keys(v, h5py, f"{prefix}{k}/"))
        else:
            out.append(f"{prefix}{k}")
    return out


def _h5_lookup(group: Any, key: str, search_obs: bool) -> Any | None:
    for k in ([key, f"obs/{key}"] if search_obs else [key]):
        if k in group:
            return group[k]
    return None


def read_hdf5(path: str | Path, action_key: str | None = None, state_key: str | None = None) -> EpisodeData:
    """Read a robomimic / LIBERO HDF5 file lazily (or the replay-buffer layout stored in HDF5)."""
    h5py = _import("h5py", "HDF5 files")
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"HDF5 file {str(path)!r} does not exist")
    if not h5py.is_hdf5(str(path)):
        raise ValueError(f"{path}: not an HDF5 file (it is {_SNIFF_WORDS[_sniff(path)]})")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise ValueError(f"{path}: cannot open the HDF5 file (truncated or corrupt): {e}") from e
    try:
        data = _read_hdf5_open(f, path, h5py, action_key, state_key)
    except (OSError, RuntimeError, KeyError) as e:
        f.close()
        raise ValueError(f"{path}: cannot read the HDF5 file (truncated or corrupt): {e}") from e
    except BaseException:
        f.close()
        raise
    # While a file is open HDF5 keeps the metadata of every object visited (~7 KB per demo, 200 MB for
    # 30k demos); reopening releases it. Reads go through the memmap or open datasets by name anyway.
    f.close()
    f = h5py.File(path, "r")
    for arr in (data.actions, data.observations):
        if isinstance(arr, H5Rows):
            arr.file = f
    return data


def _read_hdf5_open(f: Any, path: Path, h5py: Any, action_key: str | None,
                    state_key: str | None) -> EpisodeData:
    if "data" not in f:
        raise ValueError(f"{path}: no 'data' group (robomimic / LIBERO layout data/demo_N/actions); "
                         f"top-level keys: {_list_keys(list(f.keys()))}")
    data = f["data"]
    if isinstance(data, h5py.Dataset):
        raise ValueError(f"{path}: 'data' is a dataset, expected a group of demos (data/demo_N/actions)")
    if "meta" in f and "episode_ends" in f["meta"]:
        return _read_h5_replay(f, path, action_key, state_key)
    demos = sorted((k for k, v in data.items() if isinstance(v, h5py.Group)), key=_natural_key)
    if not demos:
        raise ValueError(f"{path}: the 'data' group has no demo groups; keys in data: "
                         f"{_list_keys(list(data.keys()))}")
    key = action_key or "actions"
    acts, obs_parts = _H5Parts(), _H5Parts()
    for name in demos:
        grp = data[name]
        ds = _h5_lookup(grp, key, search_obs=False)
        if ds is None or not isinstance(ds, h5py.Dataset):
            raise ValueError(f"{path}: data/{name} has no {key!r} dataset; keys present: "
                             f"{_list_keys(_h5_keys(grp, h5py))}")
        if ds.ndim != 2:
            raise ValueError(f"{path}: data/{name}/{key} has shape {ds.shape}, expected (T, D)")
        if ds.shape[0] == 0:
            raise ValueError(f"{path}: data/{name} is an empty episode (0 {key})")
        if acts.dim is not None and ds.shape[1] != acts.dim:
            raise ValueError(f"{path}: mismatched shapes: data/{name}/{key} has shape {ds.shape} but "
                             f"{acts.paths[0]} has {acts.dim} dims")
        acts.add(ds, path)
        if state_key is not None:
            obs = _h5_lookup(grp, state_key, search_obs=True)
            if obs is None or not isinstance(obs, h5py.Dataset):
                raise ValueError(f"{path}: data/{name} has no {state_key!r} (nor obs/{state_key}); keys "
                                 f"present: {_list_keys(_h5_keys(grp, h5py))}")
            if obs.ndim != 2 or obs.shape[0] != ds.shape[0]:
                raise ValueError(f"{path}: data/{name}: {obs.name} has shape {obs.shape} but {key} has "
                                 f"{ds.shape[0]} rows (a state key must name (T, S) arrays)")
            if obs_parts.dim is not None and obs.shape[1] != obs_parts.dim:
                raise ValueError(f"{path}: mismatched shapes: {obs.name} has shape {obs.shape} but "
                                 f"{obs_parts.paths[0]} has {obs_parts.dim} dims")
            obs_parts.add(obs, path)
    actions = acts.build(f, name=f"{path}:data/*/{key}")
    observations = obs_parts.build(f, name=f"{path}:data/*/{state_key}") if obs_parts.paths else None
    instructions = None
    try:  # LIBERO stores the task's language instruction in data.attrs["problem_info"]
        info = json.loads(data.attrs["problem_info"]) if "problem_info" in data.attrs else None
        if info and info.get("language_instruction"):
            instructions = np.array([str(info["language_instruction"]).strip('"')] * len(demos))
    except (ValueError, TypeError, AttributeError):
        pass
    return EpisodeData(actions=actions, episode_ends=np.cumsum(acts.lengths), observations=observations,
                       instructions=instructions, source=str(path),
                       extra={"format": "hdf5", "episode_names": demos})


class _H5Parts:
    """Collects what H5Rows needs about each demo dataset (name, length, dtype, file offset)."""

    def __init__(self) -> None:
        self.paths: list[str] = []
        self.lengths: list[int] = []
        self.dtypes: list[np.dtype] = []
        self.byte_offsets: list[int] = []
        self.dim: int | None = None

    def add(self, ds: Any, path: Path) -> None:
        if ds.dtype.kind not in "fiu" or ds.dtype.fields is not None:
            raise ValueError(f"{path}: {ds.name} has non-numeric dtype {ds.dtype}")
        off = -1
        try:  # contiguous, unfiltered, stored in this file: readable through a memmap
            if ds.chunks is None and ds.compression is None and not ds.external:
                o = ds.id.get_offset()
                off = -1 if o is None else int(o)
        except (OSError, RuntimeError, TypeError, AttributeError):
            off = -1
        self.paths.append(ds.name)
        self.lengths.append(int(ds.shape[0]))
        self.dtypes.append(np.dtype(ds.dtype))
        self.byte_offsets.append(off)
        self.dim = int(ds.shape[1])

    def build(self, f: Any, name: str) -> H5Rows:
        dtype = np.result_type(*self.dtypes)
        # a demo whose dtype differs from the common one goes through h5py (which converts it)
        offsets = [o if dt == dtype else -1 for o, dt in zip(self.byte_offsets, self.dtypes, strict=True)]
        return H5Rows(f, self.paths, self.lengths, self.dim, dtype, offsets, name=name)


def _read_h5_replay(f: Any, path: Path, action_key: str | None, state_key: str | None) -> EpisodeData:
    data = f["data"]
    keys = [action_key] if action_key else ["action", "actions"]
    found = next((k for k in keys if k in data), None)
    if found is None:
        raise ValueError(f"{path}: no action dataset {keys[0]!r} under data/; keys present: "
                         f"{_list_keys(list(data))}")
    ds = data[found]
    if ds.ndim != 2:
        raise ValueError(f"{path}: data/{found} has shape {ds.shape}, expected (N, D)")
    acts = _H5Parts()
    acts.add(ds, path)
    obs = None
    if state_key is not None:
        if state_key not in data:
            raise ValueError(f"{path}: no {state_key!r} under data/; keys present: {_list_keys(list(data))}")
        o = data[state_key]
        if o.ndim != 2 or o.shape[0] != ds.shape[0]:
            raise ValueError(f"{path}: data/{state_key} has shape {o.shape}, expected ({ds.shape[0]}, S)")
        obs_parts = _H5Parts()
        obs_parts.add(o, path)
        obs = obs_parts.build(f, name=f"{path}:data/{state_key}")
    ends = np.asarray(f["meta"]["episode_ends"][()])
    return EpisodeData(actions=acts.build(f, name=f"{path}:data/{found}"), episode_ends=ends,
                       observations=obs, source=str(path), extra={"format": "hdf5"})
