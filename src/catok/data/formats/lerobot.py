"""LeRobot dataset folders, codebase v2.0 / v2.1 / v3.0, read with pyarrow (no hub access)."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from ..episodes import EpisodeData
from ._common import _import, _list_keys, _natural_key

logger = logging.getLogger(__name__)

LEROBOT_VERSIONS = ("v2.0", "v2.1", "v3.0")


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
