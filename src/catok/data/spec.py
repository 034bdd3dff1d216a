"""Resolve a data spec from the command line: a bundled name, a path, or a weighted mixture.

Spec syntax (what ``--data`` and ``catok data info`` accept)::

    metaworld-mt10                      a bundled dataset (also metaworld-mt10-extra: 1000 more
                                        MT10 episodes, actions only, to train on beside it)
    synthetic-joint                     generated data (also -bimanual, -teleop, -small; see
                                        ``catok.data.synthetic``); ``synthetic-joint-1000`` gives
                                        1000 episodes instead of the kind's default
    demos.hdf5                          a path; the format is detected (override with format=...)
    lerobot_dir:1.0,replay.zarr:5.0     a mixture; the numbers are sampling ratios: a sampled chunk
                                        comes from a source with probability weight / sum(weights)
                                        (whatever the sources' sizes); a missing weight means 1
    libero.hdf5:1@0-5,6,other.zarr:2    ``@DIMS`` keeps only those action dims, in that order
                                        (``0-5`` is the inclusive range 0..5), to map sources with
                                        different action dims onto the same ones

Rules: entries are separated by commas; a weight follows the last ``:`` and must be a positive
number; ``@DIMS`` comes last (commas inside it are fine: a bare number or range after ``@DIMS``
continues the list). A path that exists is always taken literally, even if it contains ``:`` ``@``
or ``,``. Sources of a mixture must end up with the same action dim, or load_data raises a
ValueError that says how to map them. ``format``, ``action_key`` and ``state_key`` apply to every
path of the spec (leave ``format`` to detection for mixtures of different formats).
"""

from __future__ import annotations

import difflib
import logging
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .episodes import EpisodeData
from .formats import read_dataset
from .lazy import ColumnSelect, ConcatRows, is_lazy
from .names import BUNDLED, display_source  # noqa: F401 - display_source: re-exported
from .npz import read_npz

logger = logging.getLogger(__name__)

# Generated on the fly from a seeded process (``catok.data.synthetic``): kinds unlike Meta-World.
GENERATED = ("synthetic-joint", "synthetic-bimanual", "synthetic-teleop", "synthetic-small")
_GENERATED_N_RE = re.compile(r"(synthetic-[a-z]+)-(\d+)")


def _generated(path: str) -> tuple[str, int | None] | None:
    """``synthetic-KIND`` or ``synthetic-KIND-N`` (N episodes) -> (kind, N); None for other names."""
    if path in GENERATED:
        return path.removeprefix("synthetic-"), None
    m = _GENERATED_N_RE.fullmatch(path)
    if m and m.group(1) in GENERATED:
        return m.group(1).removeprefix("synthetic-"), int(m.group(2))
    return None


_DIMS_RE = re.compile(r"\d+(-\d+)?(,\d+(-\d+)?)*")
_DIM_TOKEN_RE = re.compile(r"\d+(-\d+)?")
MIXTURE_HELP = ("map them onto the same dims with PATH:WEIGHT@DIMS, e.g. 'a.hdf5:1@0-5,6,b.zarr:2@0-6' "
                "(DIMS: the action dims to keep, in order; a-b is an inclusive range)")


@dataclass(frozen=True)
class SourceSpec:
    """One entry of a data spec."""

    path: str
    weight: float | None = None
    dims: tuple[int, ...] | None = None


def _exists(s: str) -> bool:
    return s in BUNDLED or _generated(s) is not None or Path(s).exists()


def _parse_dims(text: str, item: str) -> tuple[int, ...]:
    dims: list[int] = []
    for tok in text.split(","):
        if "-" in tok:
            a, b = (int(x) for x in tok.split("-"))
            if b < a:
                raise ValueError(f"data spec {item!r}: dim range {tok!r} is empty (write low-high)")
            dims.extend(range(a, b + 1))
        else:
            dims.append(int(tok))
    return tuple(dims)


def _parse_weight(text: str, item: str) -> float:
    try:
        w = float(text)
    except ValueError:
        w = math.nan
    if not (math.isfinite(w) and w > 0):
        raise ValueError(f"data spec {item!r}: mixture weight {text!r} is not a positive number "
                         f"(write PATH:WEIGHT, e.g. demos.hdf5:2.0)")
    return w


def _parse_item(item: str) -> SourceSpec:
    if _exists(item):
        return SourceSpec(item)
    rest, dims = item, None
    if "@" in item:
        head, tail = item.rsplit("@", 1)
        if not _DIMS_RE.fullmatch(tail):
            if not _exists(head.rsplit(":", 1)[0]) and not _exists(head):
                raise ValueError(f"data spec {item!r}: {item!r} is not an existing path and '@{tail}' is "
                                 f"not a list of action dims (write PATH@0,1,2 or PATH@0-5)")
            raise ValueError(f"data spec {item!r}: '@{tail}' is not a list of action dims "
                             f"(write PATH@0,1,2 or PATH@0-5)")
        rest, dims = head, _parse_dims(tail, item)
    weight = None
    if not _exists(rest) and ":" in rest:
        head, tail = rest.rsplit(":", 1)
        weight = _parse_weight(tail.strip(), item)
        rest = head
    if not rest:
        raise ValueError(f"data spec {item!r}: no path before the weight")
    return SourceSpec(rest, weight, dims)


def parse_spec(spec: str | Path) -> list[SourceSpec]:
    """Split a data spec into its sources (see the module docstring for the syntax)."""
    s = str(spec).strip()
    if not s:
        raise ValueError("empty data spec")
    if _exists(s):
        return [SourceSpec(s)]
    items: list[str] = []
    for raw in s.split(","):
        tok = raw.strip()
        if items and _DIM_TOKEN_RE.fullmatch(tok) and "@" in items[-1] \
                and _DIMS_RE.fullmatch(items[-1].rsplit("@", 1)[1]):
            items[-1] += "," + tok  # continues the previous entry's @DIMS list
        elif not tok:
            raise ValueError(f"data spec {s!r}: empty entry (two commas in a row, or a trailing comma)")
        else:
            items.append(tok)
    return [_parse_item(it) for it in items]


def _not_found(path: str) -> FileNotFoundError:
    close = difflib.get_close_matches(path, [*BUNDLED, *GENERATED], n=1)
    hint = f" Did you mean the bundled dataset {close[0]!r}?" if close else ""
    return FileNotFoundError(
        f"data {path!r} is neither a bundled or generated dataset ({', '.join([*BUNDLED, *GENERATED])}) "
        f"nor an existing path.{hint}"
    )


def load_source(path: str, format: str | None = None, action_key: str | None = None,
                state_key: str | None = None) -> EpisodeData:
    """One source: a bundled name or a path (any supported format)."""
    if path in BUNDLED:
        return read_npz(BUNDLED[path], action_key=action_key or "actions", state_key=state_key)
    generated = _generated(path) if not Path(path).exists() else None
    if generated is not None:
        from .synthetic import generate

        kind, n = generated
        return generate(kind, num_episodes=n)
    if not Path(path).exists():
        raise _not_found(path)
    return read_dataset(path, format=format, action_key=action_key, state_key=state_key)


def load_data(spec: str | Path, format: str | None = None, action_key: str | None = None,
              state_key: str | None = None, check: bool = True) -> EpisodeData:
    """Load episodes from a data spec: a bundled name, a path, or a mixture ``a:1.0,b:5.0``.

    Args:
        spec: see the module docstring (``PATH[:WEIGHT][@DIMS]``, comma-separated).
        format: force a format (npz, memmap, hdf5, zarr, lerobot) instead of detecting it.
        action_key: name of the action array / column (defaults: ``actions`` for npz / memmap /
            HDF5 demos, ``action`` or ``actions`` for zarr, ``action`` for LeRobot).
        state_key: optional state array / column, returned as ``observations``.
        check: scan the actions for NaN/inf and raise naming the file, episode and step.

    Returns:
        One EpisodeData; for a mixture it concatenates the sources (lazily when any is on disk),
        with ``episode_source``, ``source_weights`` and ``source_names`` set and the per-source
        data in ``extra["sources"]``.
    """
    sources = parse_spec(spec)
    datas = []
    for src in sources:
        d = load_source(src.path, format=format, action_key=action_key, state_key=state_key)
        if src.dims is not None:
            d = select_dims(d, src.dims)
        if check:
            d.check_finite()
        datas.append(d)
    if len(datas) == 1:
        return datas[0]
    names = [s.path + ("" if s.dims is None else "@" + ",".join(map(str, s.dims))) for s in sources]
    weights = [1.0 if s.weight is None else s.weight for s in sources]
    return concat_sources(datas, weights, names, spec=str(spec))


def concat_sources(datas: list[EpisodeData], weights: list[float], names: list[str],
                   spec: str = "<mixture>") -> EpisodeData:
    """One EpisodeData over several sources, with per-episode source ids and sampling weights."""
    dims = [d.action_dim for d in datas]
    if len(set(dims)) > 1:
        listing = ", ".join(f"{n} ({k}-D)" for n, k in zip(names, dims, strict=True))
        raise ValueError(f"data spec {spec!r}: the sources have different action dims: {listing}; "
                         f"{MIXTURE_HELP}")
    in_memory = all(not is_lazy(d.actions) for d in datas)
    if in_memory:
        actions = np.concatenate([np.asarray(d.actions, dtype=np.float32) for d in datas])
    else:
        actions = ConcatRows([d.actions for d in datas], name=spec)
    obs = None
    if all(d.observations is not None for d in datas) and len({d.observations.shape[1] for d in datas}) == 1:
        if all(not is_lazy(d.observations) for d in datas):
            obs = np.concatenate([np.asarray(d.observations) for d in datas])
        else:
            obs = ConcatRows([d.observations for d in datas], name=f"{spec} (observations)")
    elif any(d.observations is not None for d in datas):
        logger.info("%s: observations dropped (not every source has them with the same dim)", spec)
    images = None
    if all(d.images is not None for d in datas) and len({tuple(d.images.shape[1:]) for d in datas}) == 1:
        images = np.concatenate([np.asarray(d.images) for d in datas])
    elif any(d.images is not None for d in datas):
        logger.info("%s: images dropped (not every source has them at the same size)", spec)
    texts = {}
    for key in ("task_names", "instructions"):
        if any(getattr(d, key) is not None for d in datas):
            texts[key] = np.concatenate([np.asarray(getattr(d, key), dtype=str) if getattr(d, key) is not None
                                         else np.full(d.num_episodes, "", dtype=str) for d in datas])
        else:
            texts[key] = None
    offsets = np.cumsum([0] + [d.num_steps for d in datas[:-1]])
    ends = np.concatenate([d.episode_ends + off for d, off in zip(datas, offsets, strict=True)])
    episode_source = np.concatenate([np.full(d.num_episodes, i, np.int64) for i, d in enumerate(datas)])
    return EpisodeData(actions=actions, episode_ends=ends, observations=obs, images=images,
                       task_names=texts["task_names"], instructions=texts["instructions"], source=spec,
                       extra={"format": "mixture", "sources": datas},
                       episode_source=episode_source, source_weights=np.asarray(weights, np.float64),
                       source_names=list(names))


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
