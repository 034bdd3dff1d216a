"""zarr replay buffers (Diffusion Policy / OAT): ``data/action`` (N, D) and ``meta/episode_ends`` (E,),
a folder (zarr v2 or v3) or a zip, read lazily in aligned blocks of whole stored chunks."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..episodes import EpisodeData
from ..lazy import BlockCache
from ._common import _SNIFF_WORDS, _import, _list_keys, _sniff

ZARR_CACHE_BYTES = 256 << 20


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
