"""Every dataset format, on small files written here with the real library; chunks read back must
equal the arrays written. Plus each format's bad inputs and format detection / override."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from catok.data import formats, load_data
from catok.data.episodes import BlockCache, ChunkDataset, EpisodeData
from catok.data.info import format_info, summarize
from catok.data.npz import write_npz

H = 6
LENGTHS = [9, 1, 17, 4, 30, 12, 6, 8, 3, 11, 25, 7]  # 12 episodes: natural order demo_2 < demo_10 matters
D = 5


@pytest.fixture
def episodes() -> list[np.ndarray]:
    rng = np.random.default_rng(42)
    return [rng.normal(size=(n, D)).astype(np.float32) for n in LENGTHS]


def expected_chunks(eps: list[np.ndarray], horizon: int = H, stride: int = 1) -> np.ndarray:
    """Independent reference: every stride-th start of every episode, padded with the last action."""
    out = []
    for ep in eps:
        for s in range(0, len(ep), stride):
            out.append(ep[np.minimum(np.arange(s, s + horizon), len(ep) - 1)])
    return np.stack(out)


def assert_matches(data: EpisodeData, eps: list[np.ndarray]) -> None:
    assert data.num_episodes == len(eps)
    assert data.action_dim == eps[0].shape[1]
    np.testing.assert_array_equal(data.episode_lengths, [len(e) for e in eps])
    np.testing.assert_array_equal(np.asarray(data.actions[:]), np.concatenate(eps))
    for stride in (1, 3):
        ds = ChunkDataset(data, None, H, stride)
        np.testing.assert_array_equal(ds.chunks(), expected_chunks(eps, H, stride))
    ds = ChunkDataset(data, None, H)
    idx = np.random.default_rng(0).integers(0, len(ds), 50)
    np.testing.assert_array_equal(ds.chunks(idx), expected_chunks(eps)[idx])
    for i in (0, len(eps) - 1):
        np.testing.assert_array_equal(data.episode(i), eps[i])


# ---- writers (the real libraries) ------------------------------------------------------------------


def write_robomimic(path: Path, eps: list[np.ndarray], obs_dim: int = 3, key: str = "actions"):
    h5py = pytest.importorskip("h5py")
    obs = [np.arange(len(e) * obs_dim, dtype=np.float32).reshape(len(e), obs_dim) + i
           for i, e in enumerate(eps)]
    with h5py.File(path, "w") as f:
        g = f.create_group("data")
        g.attrs["total"] = sum(len(e) for e in eps)
        g.attrs["problem_info"] = json.dumps({"language_instruction": "put the bowl on the plate"})
        for i, e in enumerate(eps):
            demo = g.create_group(f"demo_{i}")
            demo.attrs["num_samples"] = len(e)
            demo.create_dataset(key, data=e, compression="gzip" if i % 2 else None)
            demo.create_dataset("obs/joint_states", data=obs[i])
            demo.create_dataset("rewards", data=np.zeros(len(e)))
        f.create_group("mask").create_dataset("train", data=np.array([b"demo_0"]))
    return obs


def write_zarr(path: Path, eps: list[np.ndarray], zarr_format: int = 2, chunk_rows: int = 7, zip_store=False,
               shards: bool = False):
    zarr = pytest.importorskip("zarr")
    store = str(path)
    if zip_store:
        from zarr.storage import ZipStore

        store = ZipStore(path, mode="w")
    root = zarr.open_group(store, mode="w", zarr_format=zarr_format)
    actions = np.concatenate(eps)
    extra = {"shards": (4 * chunk_rows, D)} if shards else {}
    a = root.create_array("data/action", shape=actions.shape, chunks=(chunk_rows, D), dtype="float32",
                          **extra)
    a[:] = actions
    s = root.create_array("data/state", shape=(len(actions), 2), chunks=(chunk_rows, 2), dtype="float32")
    s[:] = actions[:, :2] * 2
    e = root.create_array("meta/episode_ends", shape=(len(eps),), dtype="int64")
    e[:] = np.cumsum([len(x) for x in eps])
    if zip_store:
        store.close()


def lerobot_info(version: str, eps, data_path: str) -> dict:
    return {"codebase_version": version, "robot_type": "panda", "total_episodes": len(eps),
            "total_frames": int(sum(len(e) for e in eps)), "total_tasks": 2, "chunks_size": 1000, "fps": 10,
            "data_path": data_path,
            "features": {"action": {"dtype": "float32", "shape": [D], "names": None},
                         "observation.state": {"dtype": "float32", "shape": [2], "names": None},
                         "action.ee": {"dtype": "float32", "shape": [3], "names": None},
                         "timestamp": {"dtype": "float32", "shape": [1], "names": None},
                         "frame_index": {"dtype": "int64", "shape": [1], "names": None},
                         "episode_index": {"dtype": "int64", "shape": [1], "names": None},
                         "index": {"dtype": "int64", "shape": [1], "names": None},
                         "task_index": {"dtype": "int64", "shape": [1], "names": None}}}


def lerobot_table(eps, ep_ids, offset: int, fixed: bool):
    pa = pytest.importorskip("pyarrow")
    act = np.concatenate([eps[i] for i in ep_ids])
    n = len(act)
    ep_col = np.concatenate([np.full(len(eps[i]), i) for i in ep_ids])
    frame = np.concatenate([np.arange(len(eps[i])) for i in ep_ids])
    if fixed:
        action = pa.FixedSizeListArray.from_arrays(pa.array(act.ravel()), D)
    else:
        action = pa.array(list(act), type=pa.list_(pa.float32()))
    return pa.table({
        "action": action,
        "observation.state": pa.array(list(act[:, :2] * 2), type=pa.list_(pa.float32())),
        "action.ee": pa.array(list(act[:, 2:]), type=pa.list_(pa.float32())),
        "timestamp": pa.array(frame / 10.0, type=pa.float32()),
        "frame_index": pa.array(frame, type=pa.int64()),
        "episode_index": pa.array(ep_col, type=pa.int64()),
        "index": pa.array(np.arange(offset, offset + n), type=pa.int64()),
        "task_index": pa.array(ep_col % 2, type=pa.int64()),
    })


def write_lerobot_v21(root: Path, eps) -> None:
    pq = pytest.importorskip("pyarrow.parquet")
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(lerobot_info(
        "v2.1", eps, "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet")))
    (root / "meta" / "episodes.jsonl").write_text("\n".join(
        json.dumps({"episode_index": i, "tasks": [f"task {i % 2}"], "length": len(e)})
        for i, e in enumerate(eps)))
    (root / "meta" / "tasks.jsonl").write_text("\n".join(
        json.dumps({"task_index": t, "task": f"task {t}"}) for t in range(2)))
    offset = 0
    for i, e in enumerate(eps):
        f = root / "data" / "chunk-000" / f"episode_{i:06d}.parquet"
        f.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(lerobot_table(eps, [i], offset, fixed=False), f)
        offset += len(e)


def write_lerobot_v30(root: Path, eps) -> None:
    pa = pytest.importorskip("pyarrow")
    pq = pytest.importorskip("pyarrow.parquet")
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(lerobot_info(
        "v3.0", eps, "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet")))
    files = [list(range(0, 7)), list(range(7, len(eps)))]  # many episodes per file, two files
    offset = 0
    for j, ids in enumerate(files):
        t = lerobot_table(eps, ids, offset, fixed=True)
        pq.write_table(t, root / "data" / "chunk-000" / f"file-{j:03d}.parquet", row_group_size=16)
        offset += t.num_rows
    pq.write_table(pa.table({"episode_index": pa.array(range(len(eps)), pa.int64()),
                             "tasks": pa.array([[f"task {i % 2}"] for i in range(len(eps))]),
                             "length": pa.array([len(e) for e in eps], pa.int64())}),
                   root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.table({"task_index": [0, 1], "task": ["task 0", "task 1"]}),
                   root / "meta" / "tasks.parquet")


# ---- round trips -------------------------------------------------------------------------------------


def test_npz_roundtrip(tmp_path, episodes):
    obs = np.concatenate(episodes)[:, :3] + 1
    src = EpisodeData(np.concatenate(episodes), np.cumsum(LENGTHS), observations=obs,
                      task_names=np.array([f"t{i % 3}" for i in range(len(LENGTHS))]))
    write_npz(tmp_path / "d.npz", src)
    data = load_data(tmp_path / "d.npz")
    assert data.extra["format"] == "npz"
    assert_matches(data, episodes)
    np.testing.assert_array_equal(data.observations, obs)
    assert list(data.task_names[:3]) == ["t0", "t1", "t2"]


def test_memmap_roundtrip_is_memory_mapped(tmp_path, episodes):
    src = EpisodeData(np.concatenate(episodes), np.cumsum(LENGTHS),
                      instructions=np.array(["go"] * len(LENGTHS)))
    formats.write_memmap(tmp_path / "mm", src, block_rows=10)
    data = load_data(tmp_path / "mm")
    assert isinstance(data.actions, np.memmap)
    assert data.extra["format"] == "memmap" and data.instructions[0] == "go"
    assert_matches(data, episodes)


def test_hdf5_robomimic_roundtrip_lazy(tmp_path, episodes, monkeypatch):
    obs = write_robomimic(tmp_path / "demo.hdf5", episodes)
    data = load_data(tmp_path / "demo.hdf5", state_key="joint_states")
    assert isinstance(data.actions, formats.H5Rows)  # lazy: per-demo datasets, nothing loaded
    offsets = data.actions.byte_offsets  # contiguous demos are memory-mapped, gzip ones read by h5py
    assert (offsets[::2] >= 0).all() and (offsets[1::2] == -1).all()
    assert data.extra["episode_names"][:3] == ["demo_0", "demo_1", "demo_2"]
    assert data.extra["episode_names"][-2:] == ["demo_10", "demo_11"]  # numeric order, as robomimic
    assert_matches(data, episodes)
    np.testing.assert_array_equal(np.asarray(data.observations[:]), np.concatenate(obs))
    assert data.instructions[0] == "put the bowl on the plate"
    monkeypatch.setattr(formats.hdf5, "H5_WHOLE_READ_ROWS", 0)  # partial reads path
    assert_matches(data, episodes)


def test_hdf5_replay_buffer_layout(tmp_path, episodes):
    h5py = pytest.importorskip("h5py")
    with h5py.File(tmp_path / "rb.h5", "w") as f:
        f.create_dataset("data/action", data=np.concatenate(episodes), chunks=(8, D))
        f.create_dataset("meta/episode_ends", data=np.cumsum(LENGTHS))
    assert_matches(load_data(tmp_path / "rb.h5"), episodes)


@pytest.mark.parametrize("zarr_format,shards", [(2, False), (3, False), (3, True)])
def test_zarr_replay_buffer_roundtrip(tmp_path, episodes, zarr_format, shards):
    write_zarr(tmp_path / "rb.zarr", episodes, zarr_format=zarr_format, shards=shards)
    data = formats.read_zarr(tmp_path / "rb.zarr", state_key="state", cache_bytes=3 * 7 * 4 * D)
    assert isinstance(data.actions, BlockCache)
    assert_matches(data, episodes)
    assert data.actions._cached_bytes <= data.actions.max_bytes + data.actions.block_rows * D * 4
    np.testing.assert_array_equal(np.asarray(data.observations[:]), np.concatenate(episodes)[:, :2] * 2)
    assert load_data(tmp_path / "rb.zarr").extra["format"] == "zarr"


def test_zarr_zip_store(tmp_path, episodes):
    write_zarr(tmp_path / "rb.zarr.zip", episodes, zip_store=True)
    assert formats.detect_format(tmp_path / "rb.zarr.zip") == "zarr"
    assert_matches(load_data(tmp_path / "rb.zarr.zip"), episodes)


def test_lerobot_v21_roundtrip(tmp_path, episodes):
    write_lerobot_v21(tmp_path / "ds", episodes)
    data = load_data(tmp_path / "ds", state_key="observation.state")
    assert data.extra["codebase_version"] == "v2.1"
    assert_matches(data, episodes)
    np.testing.assert_array_equal(data.observations, np.concatenate(episodes)[:, :2] * 2)
    np.testing.assert_array_equal(data.extra["episode_index"], np.arange(len(LENGTHS)))
    assert list(data.instructions[:2]) == ["task 0", "task 1"]


def test_lerobot_v30_roundtrip_and_action_key(tmp_path, episodes):
    write_lerobot_v30(tmp_path / "ds", episodes)
    data = load_data(tmp_path / "ds")
    assert data.extra["codebase_version"] == "v3.0"
    assert_matches(data, episodes)
    assert list(data.instructions[:2]) == ["task 0", "task 1"]
    ee = load_data(tmp_path / "ds", action_key="action.ee")
    assert_matches(ee, [e[:, 2:] for e in episodes])


def test_format_override_and_sniffing(tmp_path, episodes):
    write_robomimic(tmp_path / "demos.bin", episodes)
    (tmp_path / "weird.txt").write_text("hi")
    with pytest.raises(ValueError, match=r"weird\.txt: unknown data format \(not a recognised data file\)"):
        load_data(tmp_path / "weird.txt")
    (tmp_path / "folder").mkdir()
    (tmp_path / "folder" / "notes.md").write_text("hi")
    with pytest.raises(ValueError, match=r"folder: unknown data format: a folder containing \['notes.md'\]"):
        load_data(tmp_path / "folder")
    assert formats.detect_format(tmp_path / "demos.bin") == "hdf5"  # from the file signature
    assert_matches(load_data(tmp_path / "demos.bin", format="hdf5"), episodes)
    assert_matches(load_data(tmp_path / "demos.bin", format="robomimic"), episodes)
    with pytest.raises(ValueError, match="unknown data format 'csv'"):
        load_data(tmp_path / "demos.bin", format="csv")
    with pytest.raises(ValueError, match="no zip signature"):
        load_data(tmp_path / "demos.bin", format="npz")


def test_info_every_format(tmp_path, episodes):
    write_robomimic(tmp_path / "a.hdf5", episodes)
    write_zarr(tmp_path / "b.zarr", episodes)
    write_lerobot_v30(tmp_path / "c", episodes)
    ref = np.concatenate(episodes)
    for p in ("a.hdf5", "b.zarr", "c"):
        info = summarize(load_data(tmp_path / p, check=False))
        assert info["episodes"] == len(LENGTHS) and info["steps"] == len(ref) and info["action_dim"] == D
        np.testing.assert_allclose(info["per_dim"]["min"], ref.min(0), rtol=1e-6)
        np.testing.assert_allclose(info["per_dim"]["max"], ref.max(0), rtol=1e-6)
        np.testing.assert_allclose(info["per_dim"]["q50"], np.quantile(ref.astype(np.float64), 0.5, axis=0),
                                   rtol=1e-5)
        assert "episode length" in format_info(info)


def test_missing_library_names_the_extra(tmp_path, episodes, monkeypatch):
    write_robomimic(tmp_path / "a.hdf5", episodes)
    monkeypatch.setitem(sys.modules, "h5py", None)
    with pytest.raises(ImportError, match=r"pip install 'catok\[formats\]'"):
        load_data(tmp_path / "a.hdf5")


# ---- bad input, per format ---------------------------------------------------------------------------


def test_hdf5_bad_inputs(tmp_path, episodes):
    h5py = pytest.importorskip("h5py")
    p = tmp_path / "k.hdf5"
    write_robomimic(p, episodes, key="acts")
    with pytest.raises(ValueError, match=r"k\.hdf5.*no 'actions'.*'acts'.*'obs/joint_states'"):
        load_data(p)
    assert_matches(load_data(p, action_key="acts"), episodes)
    with pytest.raises(ValueError, match=r"no 'gripper' \(nor obs/gripper\).*obs/joint_states"):
        load_data(p, action_key="acts", state_key="gripper")

    with h5py.File(tmp_path / "mis.h5", "w") as f:
        f.create_dataset("data/demo_0/actions", data=np.zeros((4, 7)))
        f.create_dataset("data/demo_1/actions", data=np.zeros((4, 6)))
    with pytest.raises(ValueError, match=r"mis\.h5: mismatched shapes: data/demo_1/actions has shape \(4, 6"):
        load_data(tmp_path / "mis.h5")

    with h5py.File(tmp_path / "empty.h5", "w") as f:
        f.create_dataset("data/demo_0/actions", data=np.zeros((4, 7)))
        f.create_dataset("data/demo_1/actions", data=np.zeros((0, 7)))
    with pytest.raises(ValueError, match=r"empty\.h5: data/demo_1 is an empty episode"):
        load_data(tmp_path / "empty.h5")

    with h5py.File(tmp_path / "obs.h5", "w") as f:
        f.create_dataset("data/demo_0/actions", data=np.zeros((4, 7)))
        f.create_dataset("data/demo_0/obs/q", data=np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"obs\.h5: data/demo_0: /data/demo_0/obs/q has shape \(3, 2\)"):
        load_data(tmp_path / "obs.h5", state_key="q")

    with h5py.File(tmp_path / "nodata.h5", "w") as f:
        f.create_dataset("actions", data=np.zeros((4, 7)))
    with pytest.raises(ValueError, match=r"nodata\.h5: no 'data' group.*'actions'"):
        load_data(tmp_path / "nodata.h5")

    eps = [e.copy() for e in episodes]
    eps[4][13, 2] = np.inf
    write_robomimic(tmp_path / "nan.hdf5", eps)
    with pytest.raises(ValueError, match=r"nan\.hdf5: NaN/inf action in episode 4 \(demo_4\) at step 13"):
        load_data(tmp_path / "nan.hdf5")

    full = (tmp_path / "k.hdf5").read_bytes()
    (tmp_path / "trunc.hdf5").write_bytes(full[: len(full) // 2])
    with pytest.raises(ValueError, match=r"trunc\.hdf5: cannot open the HDF5 file \(truncated"):
        load_data(tmp_path / "trunc.hdf5")
    (tmp_path / "text.h5").write_text("not hdf5 at all")
    with pytest.raises(ValueError, match=r"text\.h5: the extension '\.h5' says hdf5 but the file is not a"):
        load_data(tmp_path / "text.h5")


def test_zarr_bad_inputs(tmp_path, episodes):
    zarr = pytest.importorskip("zarr")
    root = zarr.open_group(str(tmp_path / "nokey.zarr"), mode="w", zarr_format=2)
    root.create_array("data/act", shape=(10, 2), dtype="float32")
    root.create_array("meta/episode_ends", shape=(1,), dtype="int64")[:] = [10]
    with pytest.raises(ValueError, match=r"nokey\.zarr: no data/action array.*'data/act'.*'meta/episode_"):
        load_data(tmp_path / "nokey.zarr")

    root = zarr.open_group(str(tmp_path / "noends.zarr"), mode="w", zarr_format=2)
    root.create_array("data/action", shape=(10, 2), dtype="float32")
    with pytest.raises(ValueError, match=r"noends\.zarr: no meta/episode_ends"):
        load_data(tmp_path / "noends.zarr")

    root = zarr.open_group(str(tmp_path / "ragged.zarr"), mode="w", zarr_format=2)
    root.create_array("data/action", shape=(10, 2), dtype="float32")
    root.create_array("meta/episode_ends", shape=(2,), dtype="int64")[:] = [4, 12]
    with pytest.raises(ValueError, match=r"ragged\.zarr: ragged episodes: episode_ends ends at 12 but there"):
        load_data(tmp_path / "ragged.zarr")

    write_zarr(tmp_path / "corrupt.zarr", episodes, chunk_rows=7)
    chunk = tmp_path / "corrupt.zarr" / "data" / "action" / "2.0"
    chunk.write_bytes(chunk.read_bytes()[:5])
    with pytest.raises(ValueError, match=r"corrupt\.zarr:data/action: could not read rows .*truncated or"):
        load_data(tmp_path / "corrupt.zarr")

    (tmp_path / "junk.zarr").mkdir()
    (tmp_path / "junk.zarr" / ".zgroup").write_text("{not json")
    with pytest.raises(ValueError, match=r"junk\.zarr: not a zarr store"):
        load_data(tmp_path / "junk.zarr")


def test_lerobot_bad_inputs(tmp_path, episodes):
    pa = pytest.importorskip("pyarrow")
    pq = pytest.importorskip("pyarrow.parquet")
    write_lerobot_v21(tmp_path / "ds", episodes)
    with pytest.raises(ValueError, match=r"feature\(s\) \['actions'\] not in meta/info.json.*'action'.*'ind"):
        load_data(tmp_path / "ds", action_key="actions")

    f0 = tmp_path / "ds" / "data" / "chunk-000" / "episode_000003.parquet"
    good = f0.read_bytes()
    f0.write_bytes(good[: len(good) // 2])
    with pytest.raises(ValueError, match=r"episode_000003\.parquet: not a readable parquet file"):
        load_data(tmp_path / "ds")

    pq.write_table(pa.table({"action": pa.array([[1.0, 2.0], [3.0]], type=pa.list_(pa.float32())),
                             "episode_index": pa.array([3, 3], pa.int64())}), f0)
    with pytest.raises(ValueError, match=r"episode_000003\.parquet: ragged column 'action': row 0 has 2 "
                                         r"values but row 1 has 1"):
        load_data(tmp_path / "ds")

    pq.write_table(pa.table({"act": pa.array([[1.0]], type=pa.list_(pa.float32())),
                             "episode_index": pa.array([3], pa.int64())}), f0)
    with pytest.raises(ValueError, match=r"episode_000003\.parquet: missing column\(s\) \['action'\]; "
                                         r"columns present: \['act', 'episode_index'\]"):
        load_data(tmp_path / "ds")

    pq.write_table(lerobot_table(episodes, [3], 0, fixed=False).slice(0, 0), f0)
    with pytest.raises(ValueError, match=r"episode_000003\.parquet: no rows \(an empty episode\)"):
        load_data(tmp_path / "ds")

    t = lerobot_table(episodes, [3], 0, fixed=False)
    act = np.asarray(t.column("action").to_pylist(), dtype=np.float32)
    act[2, 1] = np.nan
    t = t.set_column(0, "action", pa.array(list(act), type=pa.list_(pa.float32())))
    pq.write_table(t, f0)
    with pytest.raises(ValueError, match=r"ds: NaN/inf action in episode 3 at step 2"):
        load_data(tmp_path / "ds")

    info = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())
    info["codebase_version"] = "v1.6"
    (tmp_path / "ds" / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match=r"info\.json: LeRobot codebase_version 'v1.6' is not supported"):
        load_data(tmp_path / "ds")
    (tmp_path / "ds" / "meta" / "info.json").write_text('{"codebase_version": "v2.1", ')
    with pytest.raises(ValueError, match=r"info\.json: not valid JSON"):
        load_data(tmp_path / "ds")


def test_lerobot_noncontiguous_episode(tmp_path, episodes):
    pq = pytest.importorskip("pyarrow.parquet")
    write_lerobot_v30(tmp_path / "ds", episodes)
    t = lerobot_table(episodes, [0, 1, 0], 0, fixed=True)
    pq.write_table(t, tmp_path / "ds" / "data" / "chunk-000" / "file-000.parquet")
    with pytest.raises(ValueError, match=r"ds: episode_index 0 appears in non-contiguous rows"):
        load_data(tmp_path / "ds")


def test_memmap_bad_inputs(tmp_path, episodes):
    src = EpisodeData(np.concatenate(episodes), np.cumsum(LENGTHS))
    formats.write_memmap(tmp_path / "mm", src)
    (tmp_path / "mm" / "episode_ends.npy").rename(tmp_path / "mm" / "ends.npy")
    with pytest.raises(ValueError, match=r"mm: missing \['episode_ends.npy'\]; files present: "
                                         r"\['actions.npy', 'ends.npy'\]"):
        formats.read_memmap(tmp_path / "mm")
    (tmp_path / "mm" / "ends.npy").rename(tmp_path / "mm" / "episode_ends.npy")
    a = tmp_path / "mm" / "actions.npy"
    a.write_bytes(a.read_bytes()[:-40])
    with pytest.raises(ValueError, match=r"actions\.npy: not a readable \.npy file \(truncated"):
        load_data(tmp_path / "mm")
