"""Lazy (N, D) row arrays: data on disk (HDF5, zarr, memory-mapped files) seen as one array.

:class:`EpisodeData` only needs an ``(N, D)`` array-like that supports ``shape`` and row slicing;
the array-likes here give on-disk data that interface without reading it whole:
:class:`ConcatRows` (parts one after another), :class:`BlockCache` (aligned blocks with an LRU
cache) and :class:`ColumnSelect` (some columns of another array).
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

import numpy as np


class LazyRows:
    """Base of the lazy (N, D) array-likes: numpy-style row indexing on top of ``_slice(lo, hi)``.

    Supports ``a[i]``, ``a[lo:hi(:step)]``, ``a[int_array]`` (any shape, any order, repeats),
    ``a[bool_mask]``, ``a[rows, cols]``, ``len(a)``, ``a.shape`` / ``a.dtype`` / ``a.ndim`` and
    ``np.asarray(a)`` (reads everything: only for data that fits in memory). Every read returns a
    new numpy array.
    """

    ndim = 2
    fancy_fast = False  # True when a[int_array] is as fast as numpy's (ChunkDataset then uses it)
    shape: tuple[int, int]
    dtype: np.dtype
    name: str = "<lazy>"

    def __len__(self) -> int:
        return int(self.shape[0])

    @property
    def nbytes(self) -> int:
        return int(self.shape[0]) * int(self.shape[1]) * np.dtype(self.dtype).itemsize

    def _slice(self, lo: int, hi: int) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def _take(self, rows: np.ndarray) -> np.ndarray:
        """Rows at sorted unique indices: read runs of nearby rows as single slices."""
        if rows.size == 0:
            return np.empty((0, self.shape[1]), self.dtype)
        breaks = np.flatnonzero(np.diff(rows) > 64) + 1
        out = []
        for run in np.split(rows, breaks):
            block = self._slice(int(run[0]), int(run[-1]) + 1)
            out.append(block[run - run[0]])
        return np.concatenate(out) if len(out) > 1 else out[0]

    def __getitem__(self, key: Any) -> np.ndarray:
        n = int(self.shape[0])
        if isinstance(key, tuple):
            if len(key) == 1:
                key = key[0]
            elif len(key) == 2:
                return np.asarray(self[key[0]])[..., key[1]]
            else:
                raise IndexError(f"{self.name}: too many indices for a 2-D array ({len(key)})")
        if key is Ellipsis:
            return self._slice(0, n)
        if isinstance(key, int | np.integer):
            i = int(key) + (n if int(key) < 0 else 0)
            if not 0 <= i < n:
                raise IndexError(f"{self.name}: row {int(key)} out of range for {n} rows")
            return self._slice(i, i + 1)[0]
        if isinstance(key, slice):
            start, stop, step = key.indices(n)
            if step == 1:
                return self._slice(start, max(start, stop))
            key = np.arange(start, stop, step, dtype=np.int64)
        idx = np.asarray(key)
        if idx.dtype == bool:
            if idx.shape != (n,):
                raise IndexError(f"{self.name}: boolean index of shape {idx.shape} for {n} rows")
            idx = np.flatnonzero(idx)
        if idx.dtype.kind not in "iu":
            raise IndexError(f"{self.name}: unsupported index {key!r}")
        idx = idx.astype(np.int64)
        idx = np.where(idx < 0, idx + n, idx)
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise IndexError(f"{self.name}: row index out of range for {n} rows")
        uniq, inv = np.unique(idx.ravel(), return_inverse=True)
        return self._take(uniq)[inv.reshape(-1)].reshape(idx.shape + (int(self.shape[1]),))

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        a = self._slice(0, int(self.shape[0]))
        return a if dtype is None else a.astype(dtype, copy=False)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({self.name!r}, shape={tuple(self.shape)}, "
                f"dtype={np.dtype(self.dtype)})")


class ConcatRows(LazyRows):
    """Lazy row-wise concatenation of 2-D array-likes (h5py / zarr datasets, memmaps, other lazies).

    Used for per-demo HDF5 datasets (robomimic / LIBERO: one ``actions`` dataset per demo) and for
    mixtures of sources. A read touches only the parts it overlaps.
    """

    def __init__(self, parts: list[Any], name: str = "<concat>") -> None:
        if not parts:
            raise ValueError(f"{name}: nothing to concatenate")
        dims = {int(p.shape[1]) for p in parts}
        if len(dims) != 1:
            raise ValueError(f"{name}: parts have different widths {sorted(dims)}")
        self.parts = list(parts)
        self.lengths = np.array([int(p.shape[0]) for p in parts], dtype=np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)]).astype(np.int64)
        self.shape = (int(self.offsets[-1]), dims.pop())
        self.dtype = np.result_type(*[np.dtype(p.dtype) for p in parts])
        self.name = name

    def read_part(self, k: int, lo: int, hi: int) -> np.ndarray:
        """Rows lo:hi (local) of part k; subclasses may read differently (e.g. whole small parts)."""
        return np.asarray(self.parts[k][lo:hi])

    def _fancy_part(self, k: int) -> Any | None:
        """Part k if it takes numpy-style fancy row indices quickly, else None."""
        p = self.parts[k]
        return p if isinstance(p, np.ndarray) or getattr(p, "fancy_fast", False) else None

    def _slice(self, lo: int, hi: int) -> np.ndarray:
        if hi <= lo:
            return np.empty((0, self.shape[1]), self.dtype)
        k = int(np.searchsorted(self.offsets, lo, side="right")) - 1
        pieces = []
        while lo < hi:
            end = min(hi, int(self.offsets[k + 1]))
            pieces.append(self.read_part(k, lo - int(self.offsets[k]), end - int(self.offsets[k])))
            lo, k = end, k + 1
        if len(pieces) == 1:
            return pieces[0].astype(self.dtype, copy=False)
        return np.concatenate(pieces).astype(self.dtype, copy=False)

    def _take(self, rows: np.ndarray) -> np.ndarray:
        part = np.searchsorted(self.offsets, rows, side="right") - 1
        out = np.empty((len(rows), self.shape[1]), self.dtype)
        for k in np.unique(part):
            sel = part == k
            local = rows[sel] - self.offsets[k]
            p = self._fancy_part(int(k))
            if p is not None:
                out[sel] = np.asarray(p[local])
            else:
                breaks = np.flatnonzero(np.diff(local) > 64) + 1
                pieces = []
                for run in np.split(local, breaks):
                    block = self.read_part(int(k), int(run[0]), int(run[-1]) + 1)
                    pieces.append(block[run - run[0]])
                out[sel] = np.concatenate(pieces)
        return out


class BlockCache(LazyRows):
    """Reads a slow 2-D array (e.g. a compressed zarr array) in aligned blocks of rows and keeps the
    most recently used blocks, up to ``max_bytes``, in memory (LRU).

    Chunk stores pay a fixed cost per read (zarr: ~0.5 ms plus decompressing a whole stored chunk),
    so reading a 20-row action chunk directly would be slow; with the cache, rows of a recently
    used block cost a numpy slice. Memory stays bounded by ``max_bytes`` + one block.
    """

    def __init__(self, array: Any, block_rows: int, max_bytes: int = 256 << 20,
                 name: str = "<blocks>") -> None:
        if len(array.shape) != 2:
            raise ValueError(f"{name}: expected a 2-D array, got shape {tuple(array.shape)}")
        self.array = array
        self.shape = (int(array.shape[0]), int(array.shape[1]))
        self.dtype = np.dtype(array.dtype)
        self.block_rows = max(1, int(block_rows))
        self.max_bytes = int(max_bytes)
        self.name = name
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._cached_bytes = 0
        self.reads = 0  # blocks read from the store (for benchmarks)

    def _block(self, b: int) -> np.ndarray:
        hit = self._cache.get(b)
        if hit is not None:
            self._cache.move_to_end(b)
            return hit
        lo, hi = b * self.block_rows, min((b + 1) * self.block_rows, self.shape[0])
        try:
            block = np.asarray(self.array[lo:hi])
        except Exception as e:  # noqa: BLE001 - any store/codec error becomes a clear ValueError
            raise ValueError(f"{self.name}: could not read rows {lo}:{hi} ({type(e).__name__}: {e}); "
                             f"the file may be truncated or corrupt") from e
        if block.shape != (hi - lo, self.shape[1]):
            raise ValueError(f"{self.name}: rows {lo}:{hi} read back with shape {block.shape}")
        self.reads += 1
        self._cache[b] = block
        self._cached_bytes += block.nbytes
        while self._cached_bytes > self.max_bytes and len(self._cache) > 1:
            _, old = self._cache.popitem(last=False)
            self._cached_bytes -= old.nbytes
        return block

    def _slice(self, lo: int, hi: int) -> np.ndarray:
        if hi <= lo:
            return np.empty((0, self.shape[1]), self.dtype)
        b0, b1 = lo // self.block_rows, (hi - 1) // self.block_rows
        pieces = []
        for b in range(b0, b1 + 1):
            base = b * self.block_rows
            block = self._block(b)
            pieces.append(block[max(lo - base, 0):min(hi - base, len(block))])
        return pieces[0].copy() if len(pieces) == 1 else np.concatenate(pieces)


class ColumnSelect(LazyRows):
    """The columns ``cols`` (in that order) of a 2-D array-like, selected lazily on each read."""

    def __init__(self, array: Any, cols: list[int] | tuple[int, ...] | np.ndarray,
                 name: str = "<columns>") -> None:
        self.array = array
        self.cols = np.asarray(cols, dtype=np.int64)
        self.shape = (int(array.shape[0]), len(self.cols))
        self.dtype = np.dtype(array.dtype)
        self.name = name
        self.fancy_fast = isinstance(array, np.ndarray) or bool(getattr(array, "fancy_fast", False))

    def _slice(self, lo: int, hi: int) -> np.ndarray:
        return np.asarray(self.array[lo:hi])[:, self.cols]

    def _take(self, rows: np.ndarray) -> np.ndarray:
        return np.asarray(self.array[rows])[:, self.cols]

    def __getitem__(self, key: Any) -> np.ndarray:
        if self.fancy_fast and isinstance(key, np.ndarray) and key.dtype.kind in "iu":
            return np.asarray(self.array[key])[..., self.cols]
        return super().__getitem__(key)


def is_lazy(actions: Any) -> bool:
    """True unless ``actions`` is an in-memory numpy array (np.memmap counts as lazy)."""
    return not isinstance(actions, np.ndarray) or isinstance(actions, np.memmap)
