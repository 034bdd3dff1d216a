"""Readers for the dataset formats people already have, plus format detection.

=========  =====================================================  ==================================
format     what it is                                             how actions are read
=========  =====================================================  ==================================
npz        catok's own ``.npz`` (bundled data, ``catok data       whole file into memory (compressed)
           metaworld``): ``actions``, ``episode_ends``, ...
memmap     catok folder: ``actions.npy`` (N, D),                  ``np.load(mmap_mode="r")``: pages
           ``episode_ends.npy`` (E,), optional                    are read on demand, nothing loaded
           ``observations.npy``, ``task_names.npy``,              (the "bigger than RAM" layout;
           ``instructions.npy`` (see :func:`write_memmap`)        write it with :func:`write_memmap`)
hdf5       robomimic / LIBERO: ``data/demo_N/actions`` (T, D),    lazily, one h5py read per episode
           optional ``data/demo_N/obs/<key>``; demos in the       touched (a demo of <= 4096 rows is
           order of their number (demo_0, demo_1, ..., demo_10,   read whole, then sliced); the file
           as robomimic orders them). Also the replay-buffer      stays open. Nothing is loaded.
           layout ``data/action`` + ``meta/episode_ends``.
zarr       Diffusion Policy / OAT replay buffer: ``data/action``  lazily, in aligned blocks of whole
           (N, D), ``meta/episode_ends`` (E,); a folder           stored chunks with an LRU cache
           (``.zarr``, zarr v2 or v3) or a zip (``.zarr.zip``)    of ``ZARR_CACHE_BYTES`` (256 MiB)
lerobot    LeRobot dataset folder, codebase v2.0 / v2.1 / v3.0:   only the action column (plus
           ``meta/info.json``, ``data/**/*.parquet`` with an      ``episode_index``, and the state
           ``episode_index`` column and the action under          column if asked) of each parquet
           ``action`` (or ``action_key``); v2.x has one file      file, through ``pyarrow.memory_map``,
           per episode, v3.0 many episodes per file               into one float32 array in memory
=========  =====================================================  ==================================

The format is detected from the file (its signature, then its extension) or folder (its marker
files); ``format=`` overrides detection. ``action_key`` names the action array / column and
``state_key`` an optional state array (``observations``): for HDF5 a key of the demo group, looked
up under ``obs/`` too (``joint_states`` finds ``obs/joint_states``); for zarr a key under ``data/``;
for LeRobot a column (e.g. ``observation.state``).

h5py, zarr and pyarrow are optional (``pip install 'catok[formats]'``) and imported only when a file
of theirs is read. Every problem with a file (missing keys, ragged shapes, empty episodes, a
truncated file or one that is not what its extension says) raises a ValueError (FileNotFoundError
for a missing path, ImportError for a missing library) that names the file and the problem.
"""

from __future__ import annotations

import importlib
import json
import logging
import re
import zipfile
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

from .._io import atomic_write_dir
from .episodes import BlockCache, ColumnSelect, ConcatRows, EpisodeData
from .npz import EMPTY_ZIP_MAGIC, ZIP_MAGIC, read_npz

logger = logging.getLogger(__name__)

FORMATS = ("npz", "memmap", "hdf5", "zarr", "lerobot")
ALIASES = {"h5": "hdf5", "hdf": "hdf5", "robomimic": "hdf5", "libero": "hdf5", "npy": "memmap",
           "npz-dir": "memmap", "replay-buffer": "zarr", "diffusion-policy": "zarr", "parquet": "lerobot"}
HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
NPY_MAGIC = b"\x93NUMPY"
PARQUET_MAGIC = b"PAR1"
HDF5_EXTS = {".h5", ".hdf5", ".hdf", ".he5"}
ZARR_CACHE_BYTES = 256 << 20
H5_WHOLE_READ_ROWS = 4096
H5_OPEN_DATASETS = 256
LEROBOT_VERSIONS = ("v2.0", "v2.1", "v3.0")

_INSTALL = "pip install 'catok[formats]'"


def _import(module: str, what: str) -> Any:
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise ImportError(f"reading {what} needs the {module.split('.')[0]} package: {_INSTALL}") from e


def _natural_key(name: str) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def _list_keys(keys: list[str], limit: int = 40) -> str:
    keys = sorted(keys)
    shown = ", ".join(repr(k) for k in keys[:limit])
    return f"[{shown}{', ...' if len(keys) > limit else ''}]"


# --------------------------------------------------------------------------------------------------
# Detection
# --------------------------------------------------------------------------------------------------


def _sniff(path: Path) -> str:
    """What a file's first bytes say it is: hdf5, zip, npy, parquet, empty or unknown."""
    with path.open("rb") as f:
        head = f.read(8)
    if not head:
        return "empty"
    if head.startswith(HDF5_MAGIC):
        return "hdf5"
    if head[:4] in (ZIP_MAGIC, EMPTY_ZIP_MAGIC):
        return "zip"
    if head.startswith(NPY_MAGIC):
        return "npy"
    if head.startswith(PARQUET_MAGIC):
        return "parquet"
    return "unknown"


_SNIFF_WORDS = {"hdf5": "an HDF5 file", "zip": "a zip archive", "npy": "a single .npy array",
                "parquet": "a parquet file", "empty": "empty (0 bytes)",
                "unknown": "not a recognised data file"}


def _zip_is_zarr(path: Path) -> bool:
    try:
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
    except (zipfile.BadZipFile, OSError):
        return False
    return any(n.rsplit("/", 1)[-1] in (".zgroup", ".zarray", "zarr.json") for n in names)


def detect_format(path: str | Path) -> str:
    """The format of a file or folder (one of :data:`FORMATS`); ValueError when it is none of them."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"data path {str(path)!r} does not exist")
    if path.is_dir():
        if (path / "meta" / "info.json").is_file():
            return "lerobot"
        if (path / "episode_ends.npy").is_file():
            return "memmap"
        if any((path / m).exists() for m in (".zgroup", "zarr.json", ".zarray")) or path.suffix == ".zarr":
            return "zarr"
        listing = _list_keys([p.name + ("/" if p.is_dir() else "") for p in path.iterdir()], limit=12)
        raise ValueError(
            f"{path}: unknown data format: a folder containing {listing}. Expected a LeRobot dataset "
            f"(meta/info.json + data/*.parquet), a zarr replay buffer (.zgroup or zarr.json, data/action, "
            f"meta/episode_ends) or a catok memmap folder (actions.npy + episode_ends.npy)"
        )
    kind = _sniff(path)
    suffixes = [s.lower() for s in path.suffixes]
    ext = suffixes[-1] if suffixes else ""
    expected = None
    if ext == ".npz":
        expected = "npz"
    elif ext in HDF5_EXTS:
        expected = "hdf5"
    elif ext == ".zip":
        expected = "zarr"
    if expected is not None:
        need = {"npz": "zip", "hdf5": "hdf5", "zarr": "zip"}[expected]
        if kind != need:
            raise ValueError(f"{path}: the extension {ext!r} says {expected} but the file is "
                             f"{_SNIFF_WORDS[kind]} (truncated, or not what its extension says)")
        return expected
    if kind == "hdf5":
        return "hdf5"
    if kind == "zip":
        return "zarr" if _zip_is_zarr(path) else "npz"
    if kind == "npy":
        raise ValueError(f"{path}: a single .npy array has no episode boundaries; put it in a folder as "
                         f"actions.npy next to episode_ends.npy (the catok memmap layout)")
    if kind == "parquet":
        raise ValueError(f"{path}: a single parquet file; pass the LeRobot dataset folder (the one with "
                         f"meta/info.json) instead")
    raise ValueError(f"{path}: unknown data format ({_SNIFF_WORDS[kind]}); supported: {', '.join(FORMATS)} "
                     f"(choose one with --format)")


def normalize_format(fmt: str | None) -> str | None:
    if fmt is None or fmt == "" or fmt == "auto":
        return None
    f = ALIASES.get(fmt.lower(), fmt.lower())
    if f not in FORMATS:
        raise ValueError(f"unknown data format {fmt!r}; expected one of {', '.join(FORMATS)} (or auto)")
    return f


def read_dataset(path: str | Path, format: str | None = None, action_key: str | None = None,
                 state_key: str | None = None) -> EpisodeData:
    """Read one dataset file or folder, detecting its format unless ``format`` is given."""
    path = Path(path)
    fmt = normalize_format(format)
    if not path.exists():
        raise FileNotFoundError(f"data path {str(path)!r} does not exist")
    fmt = fmt or detect_format(path)
    reader = {"npz": _read_npz, "memmap": read_memmap, "hdf5": read_hdf5, "zarr": read_zarr,
              "lerobot": read_lerobot}[fmt]
    data = reader(path, action_key=action_key, state_key=state_key)
    data.extra.setdefault("format", fmt)
    return data


def _read_npz(path: Path, action_key: str | None = None, state_key: str | None = None) -> EpisodeData:
    if path.is_dir():
        raise ValueError(f"{path}: a folder, not a .npz file")
    return read_npz(path, action_key=action_key or "actions", state_key=state_key)


# --------------------------------------------------------------------------------------------------
# catok memmap folder
# --------------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------------
# HDF5 (robomimic / LIBERO)
# --------------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------------
# zarr replay buffers (Diffusion Policy / OAT)
# --------------------------------------------------------------------------------------------------


def _zarr_tree(group: Any, prefix: str = "", depth: int = 2) -> list[str]:
    out = []
    try:
        for k in group.array_keys():
            out.append(f"{prefix}{k}")
        if depth > 0:
            for k in group.group_keys():
                sub = _zarr_tree(group[k], f"{prefix}{k}/", depth - 1)
                out.extend(sub or [f"{prefix}{k}/"])
    except Exception:  # noqa: BLE001 - only for the error message
        pass
    return out


def read_zarr(path: str | Path, action_key: str | None = None, state_key: str | None = None,
              cache_bytes: int | None = None) -> EpisodeData:
    """Read a zarr replay buffer (folder, zarr v2 or v3 format, or a ``.zip``) lazily.

    Actions are read in blocks of whole stored chunks through a :class:`BlockCache` of
    ``cache_bytes`` (default :data:`ZARR_CACHE_BYTES`); ``meta/episode_ends`` is loaded.
    """
    zarr = _import("zarr", "zarr replay buffers")
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"zarr store {str(path)!r} does not exist")
    cache_bytes = ZARR_CACHE_BYTES if cache_bytes is None else int(cache_bytes)
    try:
        if path.is_file():
            if _sniff(path) != "zip":
                raise ValueError(f"{path}: not a zipped zarr store (it is {_SNIFF_WORDS[_sniff(path)]})")
            from zarr.storage import ZipStore

            store: Any = ZipStore(path, mode="r")
        else:
            store = str(path)
        root = zarr.open_group(store, mode="r")
    except ValueError as e:
        if str(e).startswith(str(path)):
            raise
        raise ValueError(f"{path}: not a zarr store, or its metadata is truncated/corrupt: {e}") from e
    except Exception as e:  # noqa: BLE001 - zarr raises many kinds; all mean "cannot open"
        raise ValueError(f"{path}: not a zarr store, or its metadata is truncated/corrupt: "
                         f"{type(e).__name__}: {e}") from e
    try:
        return _read_zarr_open(root, path, action_key, state_key, cache_bytes)
    except ValueError:
        raise
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"{path}: cannot read the zarr store (truncated or corrupt): "
                         f"{type(e).__name__}: {e}") from e


def _zarr_get(group: Any, key: str) -> Any | None:
    try:
        return group[key]
    except (KeyError, LookupError, FileNotFoundError):
        return None
    except Exception as e:  # noqa: BLE001 - zarr's NodeNotFound etc.
        if "not found" in str(e).lower() or type(e).__name__.endswith("NotFoundError"):
            return None
        raise


def _read_zarr_open(root: Any, path: Path, action_key: str | None, state_key: str | None,
                    cache_bytes: int) -> EpisodeData:
    tree = _zarr_tree(root)
    keys = [action_key] if action_key else ["action", "actions"]
    arr, found = None, None
    for k in keys:
        arr = _zarr_get(root, f"data/{k}")
        if arr is not None:
            found = k
            break
    if arr is None:
        raise ValueError(f"{path}: no data/{keys[0]} array (Diffusion Policy replay-buffer layout); "
                         f"keys present: {_list_keys(tree)}")
    ends_arr = _zarr_get(root, "meta/episode_ends")
    if ends_arr is None:
        raise ValueError(f"{path}: no meta/episode_ends array; keys present: {_list_keys(tree)}")
    if not hasattr(arr, "shape") or len(arr.shape) != 2:
        raise ValueError(f"{path}: data/{found} has shape {getattr(arr, 'shape', '?')}, expected (N, D)")
    if np.dtype(arr.dtype).kind not in "fiu":
        raise ValueError(f"{path}: data/{found} has non-numeric dtype {arr.dtype}")
    try:
        ends = np.asarray(ends_arr[:])
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"{path}: could not read meta/episode_ends (truncated or corrupt): {e}") from e

    def lazy(a: Any, key: str) -> BlockCache:
        chunk_rows = 4096
        for attr in ("chunks", "shards"):  # inner chunks of a sharded array can be read alone
            try:
                v = getattr(a, attr, None)
            except Exception:  # noqa: BLE001 - some zarr chunk grids have no regular chunk shape
                v = None
            if v:
                chunk_rows = int(v[0])
                break
        block = chunk_rows * max(1, 4096 // max(chunk_rows, 1))
        return BlockCache(a, block, max_bytes=cache_bytes, name=f"{path}:data/{key}")

    obs = None
    if state_key is not None:
        o = _zarr_get(root, f"data/{state_key}")
        if o is None:
            raise ValueError(f"{path}: no data/{state_key} array; keys present: {_list_keys(tree)}")
        obs = lazy(o, state_key) if len(o.shape) == 2 else None
        if obs is None:
            raise ValueError(f"{path}: data/{state_key} has shape {o.shape}, expected (N, S)")
    return EpisodeData(actions=lazy(arr, found), episode_ends=ends, observations=obs, source=str(path),
                       extra={"format": "zarr"})


# --------------------------------------------------------------------------------------------------
# LeRobot (v2.x / v3.0)
# --------------------------------------------------------------------------------------------------


def _arrow_to_matrix(col: Any, pa: Any, file: Path, key: str) -> np.ndarray:
    """A (list of) numbers column -> (n, D) float32; ragged lists and nulls are errors."""
    import pyarrow.compute as pc

    arr = col.combine_chunks() if hasattr(col, "combine_chunks") else col
    if arr.null_count:
        first = int(np.flatnonzero(np.asarray(arr.is_null()))[0])
        raise ValueError(f"{file}: column {key!r} has {arr.null_count} null rows (first at row {first})")
    t = arr.type
    if pa.types.is_fixed_size_list(t) or pa.types.is_list(t) or pa.types.is_large_list(t):
        lens = np.asarray(pc.list_value_length(arr))
        width = int(lens[0]) if len(lens) else 0
        if len(lens) and (lens != width).any():
            row = int(np.flatnonzero(lens != width)[0])
            raise ValueError(f"{file}: ragged column {key!r}: row 0 has {width} values but row {row} has "
                             f"{int(lens[row])}")
        values = arr.flatten()
        if pa.types.is_list(values.type) or pa.types.is_fixed_size_list(values.type):
            raise ValueError(f"{file}: column {key!r} is nested ({t}); expected a list of numbers per row")
    elif pa.types.is_integer(t) or pa.types.is_floating(t) or pa.types.is_boolean(t):
        width, values = 1, arr
    else:
        raise ValueError(f"{file}: column {key!r} has type {t}, expected a list of numbers per row")
    if not (pa.types.is_integer(values.type) or pa.types.is_floating(values.type)
            or pa.types.is_boolean(values.type)):
        raise ValueError(f"{file}: column {key!r} holds {values.type}, expected numbers")
    if values.null_count:
        raise ValueError(f"{file}: column {key!r} has null values inside its rows")
    if width == 0 and len(arr):
        raise ValueError(f"{file}: column {key!r} has empty rows (0 values)")
    out = np.asarray(values.to_numpy(zero_copy_only=False), dtype=np.float32)
    return out.reshape(len(arr), max(width, 1))


def _lerobot_info(path: Path) -> dict:
    info_path = path / "meta" / "info.json"
    if not info_path.is_file():
        raise ValueError(f"{path}: not a LeRobot dataset (no meta/info.json)")
    try:
        info = json.loads(info_path.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise ValueError(f"{info_path}: not valid JSON (truncated?): {e}") from e
    if not isinstance(info, dict):
        raise ValueError(f"{info_path}: expected a JSON object")
    version = str(info.get("codebase_version", ""))
    if not version:
        raise ValueError(f"{info_path}: no 'codebase_version'; keys present: {_list_keys(list(info))}")
    if not any(version.startswith(v) for v in LEROBOT_VERSIONS):
        raise ValueError(f"{info_path}: LeRobot codebase_version {version!r} is not supported "
                         f"(supported: {', '.join(LEROBOT_VERSIONS)})")
    return info


def read_lerobot(path: str | Path, action_key: str | None = None,
                 state_key: str | None = None) -> EpisodeData:
    """Read a local LeRobot dataset folder (v2.0 / v2.1 / v3.0) with pyarrow; no hub access.

    Reads only the action column, ``episode_index`` and (if asked) the state column of every
    ``data/**/*.parquet`` file (in path order: chunk, then file / episode), each through
    ``pyarrow.memory_map``; videos and other columns are never read. The actions are decoded into
    one in-memory float32 (N, D) array (parquet is compressed column data, so it cannot be
    sampled in place; LeRobot actions are small next to their videos). Episodes are the runs of
    equal ``episode_index``, in stored order; ``extra["episode_index"]`` keeps the LeRobot ids.
    Language tasks (v2.x ``meta/episodes.jsonl``, v3.0 ``meta/episodes/*.parquet``) become
    ``instructions`` when available.
    """
    pa = _import("pyarrow", "LeRobot datasets")
    pq = _import("pyarrow.parquet", "LeRobot datasets")
    path = Path(path)
    if not path.is_dir():
        raise ValueError(f"{path}: a LeRobot dataset is a folder with meta/info.json and data/")
    info = _lerobot_info(path)
    key = action_key or "action"
    features = info.get("features") or {}
    if features:
        missing = [k for k in (key, state_key) if k is not None and k not in features]
        if missing:
            raise ValueError(f"{path}: feature(s) {missing} not in meta/info.json; features present: "
                             f"{_list_keys(list(features))}")
    files = sorted((p for p in (path / "data").rglob("*.parquet")), key=lambda p: _natural_key(str(p)))
    if not files:
        raise ValueError(f"{path}: no parquet files under data/")
    cols = [key, "episode_index"] + ([state_key] if state_key else [])
    actions, episode_idx, states = [], [], []
    for file in files:
        try:
            pf = pq.ParquetFile(pa.memory_map(str(file), "r"))
            names = pf.schema_arrow.names
            missing = [c for c in cols if c not in names]
            if missing:
                raise ValueError(f"{file}: missing column(s) {missing}; columns present: {_list_keys(names)}")
            table = pf.read(columns=cols)
        except (pa.ArrowException, OSError) as e:
            raise ValueError(f"{file}: not a readable parquet file (truncated or not what its extension "
                             f"says): {e}") from e
        if table.num_rows == 0:
            raise ValueError(f"{file}: no rows (an empty episode)")
        actions.append(_arrow_to_matrix(table.column(key), pa, file, key))
        epi = table.column("episode_index").combine_chunks()
        if epi.null_count or not pa.types.is_integer(epi.type):
            raise ValueError(f"{file}: column 'episode_index' must be integers without nulls, got {epi.type} "
                             f"with {epi.null_count} nulls")
        episode_idx.append(np.asarray(epi.to_numpy(zero_copy_only=False), dtype=np.int64))
        if state_key:
            states.append(_arrow_to_matrix(table.column(state_key), pa, file, state_key))
        if actions[-1].shape[1] != actions[0].shape[1]:
            raise ValueError(f"{file}: mismatched shapes: {key!r} has {actions[-1].shape[1]} dims but "
                             f"{files[0]} has {actions[0].shape[1]}")
        if states and states[-1].shape[1] != states[0].shape[1]:
            raise ValueError(f"{file}: mismatched shapes: {state_key!r} has {states[-1].shape[1]} dims but "
                             f"{files[0]} has {states[0].shape[1]}")
    ep = np.concatenate(episode_idx).astype(np.int64)
    change = np.flatnonzero(np.diff(ep) != 0) + 1
    starts = np.concatenate([[0], change])
    ids = ep[starts]
    if len(np.unique(ids)) != len(ids):
        uniq, counts = np.unique(ids, return_counts=True)
        raise ValueError(f"{path}: episode_index {int(uniq[counts > 1][0])} appears in non-contiguous rows "
                         f"(each episode's frames must be stored together)")
    ends = np.concatenate([change, [len(ep)]])
    total_eps, total_frames = info.get("total_episodes"), info.get("total_frames")
    if (total_eps is not None and int(total_eps) != len(ids)) or \
            (total_frames is not None and int(total_frames) != len(ep)):
        logger.warning("%s: meta/info.json says %s episodes / %s frames but data/ holds %d / %d "
                       "(partially downloaded?)", path, total_eps, total_frames, len(ids), len(ep))
    act = np.concatenate(actions) if len(actions) > 1 else actions[0]
    obs = (np.concatenate(states) if len(states) > 1 else states[0]) if states else None
    return EpisodeData(actions=act, episode_ends=ends, observations=obs,
                       instructions=_lerobot_tasks(path, ids, pa, pq), source=str(path),
                       extra={"format": "lerobot", "codebase_version": info["codebase_version"],
                              "episode_index": ids, "fps": info.get("fps")})


def _lerobot_tasks(path: Path, ids: np.ndarray, pa: Any, pq: Any) -> np.ndarray | None:
    """Best effort: the first task string of each episode, or None."""
    tasks: dict[int, str] = {}
    try:
        jl = path / "meta" / "episodes.jsonl"
        if jl.is_file():
            for line in jl.read_text().splitlines():
                if line.strip():
                    rec = json.loads(line)
                    t = rec.get("tasks")
                    if t:
                        tasks[int(rec["episode_index"])] = str(t[0] if isinstance(t, list) else t)
        else:
            for f in sorted((path / "meta" / "episodes").rglob("*.parquet")):
                pf = pq.ParquetFile(pa.memory_map(str(f), "r"))
                if not {"episode_index", "tasks"} <= set(pf.schema_arrow.names):
                    return None
                t = pf.read(columns=["episode_index", "tasks"]).to_pylist()
                for rec in t:
                    v = rec["tasks"]
                    if v:
                        tasks[int(rec["episode_index"])] = str(v[0] if isinstance(v, list) else v)
    except Exception as e:  # noqa: BLE001 - optional metadata
        logger.debug("%s: no task strings (%s)", path, e)
        return None
    if not tasks or any(int(i) not in tasks for i in ids):
        return None
    return np.array([tasks[int(i)] for i in ids])


# --------------------------------------------------------------------------------------------------
# Dim selection (used by mixtures)
# --------------------------------------------------------------------------------------------------


def select_dims(data: EpisodeData, dims: list[int] | tuple[int, ...]) -> EpisodeData:
    """``data`` with only the action dims ``dims`` (in that order); lazy for on-disk data."""
    dims = [int(d) for d in dims]
    bad = [d for d in dims if not 0 <= d < data.action_dim]
    if bad:
        raise ValueError(f"{data.source}: dim(s) {bad} selected but the actions have {data.action_dim} dims "
                         f"(0..{data.action_dim - 1})")
    a = data.actions
    if isinstance(a, np.ndarray) and not isinstance(a, np.memmap):
        actions = np.ascontiguousarray(a[:, dims])
    else:
        actions = ColumnSelect(a, dims, name=f"{data.source}@{','.join(map(str, dims))}")
    return EpisodeData(actions=actions, episode_ends=data.episode_ends, observations=data.observations,
                       images=data.images, task_names=data.task_names, instructions=data.instructions,
                       source=data.source,
                       extra={**data.extra, "dims": dims})
