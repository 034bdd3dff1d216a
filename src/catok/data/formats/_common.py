"""What every reader shares: optional imports, natural ordering, key listings, file sniffing."""

from __future__ import annotations

import importlib
import re
from pathlib import Path
from typing import Any

from ..npz import EMPTY_ZIP_MAGIC, ZIP_MAGIC

HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
NPY_MAGIC = b"\x93NUMPY"
PARQUET_MAGIC = b"PAR1"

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
