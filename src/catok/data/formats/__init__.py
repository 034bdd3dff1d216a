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

Each reader is its own module of this package (``memmap``, ``hdf5``, ``zarr_store``, ``lerobot``;
npz is :mod:`catok.data.npz`); this one detects the format and dispatches.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

from ..episodes import EpisodeData
from ..npz import read_npz
from ._common import _SNIFF_WORDS, _list_keys, _sniff
from .hdf5 import H5_OPEN_DATASETS, H5_WHOLE_READ_ROWS, H5Rows, read_hdf5
from .lerobot import LEROBOT_VERSIONS, read_lerobot
from .memmap import read_memmap, write_memmap
from .zarr_store import ZARR_CACHE_BYTES, read_zarr

__all__ = ["ALIASES", "FORMATS", "H5_OPEN_DATASETS", "H5_WHOLE_READ_ROWS", "LEROBOT_VERSIONS",
           "ZARR_CACHE_BYTES", "H5Rows", "detect_format", "normalize_format", "read_dataset", "read_hdf5",
           "read_lerobot", "read_memmap", "read_zarr", "write_memmap"]

FORMATS = ("npz", "memmap", "hdf5", "zarr", "lerobot")
ALIASES = {"h5": "hdf5", "hdf": "hdf5", "robomimic": "hdf5", "libero": "hdf5", "npy": "memmap",
           "npz-dir": "memmap", "replay-buffer": "zarr", "diffusion-policy": "zarr", "parquet": "lerobot"}
HDF5_EXTS = {".h5", ".hdf5", ".hdf", ".he5"}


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
