"""Tests for the Meta-World expert-demonstration generator (catok.data.metaworld)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("metaworld")

from catok.data import metaworld as mwdata  # noqa: E402

EXPECTED_KEYS = {"actions", "observations", "episode_ends", "task_names", "instructions", "format_version"}


def _assert_equal_arrays(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert set(a) == set(b)
    for key in a:
        assert a[key].dtype == b[key].dtype, key
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def _check_format(arrays: dict[str, np.ndarray]) -> None:
    assert set(arrays) == EXPECTED_KEYS
    actions, obs, ends = arrays["actions"], arrays["observations"], arrays["episode_ends"]
    assert actions.dtype == np.float32 and actions.ndim == 2 and actions.shape[1] == 4
    assert obs.dtype == np.float32 and obs.shape == (len(actions), 39)
    assert ends.dtype == np.int64 and ends.ndim == 1
    assert np.all(np.diff(ends) > 0) and ends[0] > 0 and ends[-1] == len(actions)
    assert arrays["task_names"].dtype.kind == "U" and arrays["task_names"].shape == ends.shape
    assert arrays["instructions"].dtype.kind == "U" and arrays["instructions"].shape == ends.shape
    for task, instr in zip(arrays["task_names"], arrays["instructions"], strict=True):
        assert mwdata.TASK_DESCRIPTIONS[str(task)] == str(instr)
    assert arrays["format_version"].shape == () and arrays["format_version"].dtype == np.int64
    assert int(arrays["format_version"]) == 1
    assert np.all(np.isfinite(actions)) and np.all(np.isfinite(obs))
    assert actions.min() >= -1.0 and actions.max() <= 1.0


@pytest.fixture(scope="module")
def reach_run() -> tuple[dict[str, np.ndarray], dict]:
    return mwdata.generate_metaworld("reach-v3", 2, seed=0, progress=False)


def test_task_lists_match_installed_metaworld() -> None:
    from metaworld.policies import ENV_POLICY_MAP

    assert len(mwdata.MT10_TASKS) == 10 and len(mwdata.MT50_TASKS) == 50
    assert set(mwdata.MT50_TASKS) == set(ENV_POLICY_MAP)
    assert set(mwdata.MT10_TASKS) <= set(mwdata.MT50_TASKS)
    assert set(mwdata.TASK_DESCRIPTIONS) == set(mwdata.MT50_TASKS)
    assert all(isinstance(v, str) and v for v in mwdata.TASK_DESCRIPTIONS.values())


def test_resolve_tasks() -> None:
    assert mwdata.resolve_tasks("mt10") == list(mwdata.MT10_TASKS)
    assert len(mwdata.resolve_tasks("mt10")) == 10
    assert len(mwdata.resolve_tasks("MT50")) == 50
    assert mwdata.resolve_tasks("reach") == ["reach-v3"]
    assert mwdata.resolve_tasks("reach-v3, push") == ["reach-v3", "push-v3"]
    assert mwdata.resolve_tasks(["push", "reach-v3", "push-v3"]) == ["push-v3", "reach-v3"]
    with pytest.raises(ValueError, match="push-v3"):
        mwdata.resolve_tasks("pusj-v3")
    with pytest.raises(ValueError, match="pusj"):
        mwdata.resolve_tasks("reach,pusj")
    with pytest.raises(ValueError):
        mwdata.resolve_tasks("")


def test_generate_format_and_success(reach_run: tuple[dict[str, np.ndarray], dict]) -> None:
    arrays, summary = reach_run
    _check_format(arrays)
    assert len(arrays["episode_ends"]) == 2
    assert list(arrays["task_names"]) == ["reach-v3", "reach-v3"]
    stats = summary["reach-v3"]
    assert stats["successes"] == 2 and stats["attempts"] >= 2
    assert stats["success_rate"] == pytest.approx(2 / stats["attempts"])
    assert stats["mean_length"] == pytest.approx(len(arrays["actions"]) / 2)
    assert summary["total_episodes"] == 2 and summary["total_steps"] == len(arrays["actions"])


def test_generate_is_reproducible(reach_run: tuple[dict[str, np.ndarray], dict]) -> None:
    again, _ = mwdata.generate_metaworld("reach", 2, seed=0, progress=False)
    _assert_equal_arrays(reach_run[0], again)


def test_noise_is_seeded_and_stored() -> None:
    a, sa = mwdata.generate_metaworld("reach-v3", 1, seed=1, noise_std=0.1, progress=False)
    b, _ = mwdata.generate_metaworld("reach-v3", 1, seed=1, noise_std=0.1, progress=False)
    c, _ = mwdata.generate_metaworld("reach-v3", 1, seed=1, noise_std=0.0, progress=False)
    _assert_equal_arrays(a, b)
    _check_format(a)
    assert sa["reach-v3"]["successes"] == 1
    n = min(len(a["actions"]), len(c["actions"]))
    assert not np.array_equal(a["actions"][:n], c["actions"][:n])


def test_workers_give_identical_arrays() -> None:
    tasks = ["reach-v3", "button-press-topdown-v3"]
    serial, s1 = mwdata.generate_metaworld(tasks, 2, seed=3, workers=1, progress=False)
    parallel, s2 = mwdata.generate_metaworld(tasks, 2, seed=3, workers=2, progress=False)
    _assert_equal_arrays(serial, parallel)
    assert s1 == s2
    _check_format(serial)
    assert list(serial["task_names"]) == ["reach-v3"] * 2 + ["button-press-topdown-v3"] * 2
    # A task's data does not depend on the other requested tasks.
    alone, _ = mwdata.generate_metaworld("button-press-topdown", 2, seed=3, progress=False)
    np.testing.assert_array_equal(alone["actions"], serial["actions"][serial["episode_ends"][1] :])


def test_more_than_50_episodes_are_all_distinct() -> None:
    # A benchmark seed holds 50 variants and the scripted policy is deterministic: past 50 attempts
    # the generator must draw new variants, or it would record the same episodes again.
    run, _ = mwdata.generate_metaworld("reach-v3", 53, seed=0, progress=False)
    ends = run["episode_ends"]
    starts = np.concatenate([[0], ends[:-1]])
    episodes = {run["actions"][s:e].tobytes() for s, e in zip(starts, ends, strict=True)}
    assert len(ends) == 53 and len(episodes) == 53


def test_generate_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError):
        mwdata.generate_metaworld("reach", 0, progress=False)
    with pytest.raises(ValueError, match="push-v3"):
        mwdata.generate_metaworld("pusj", 1, progress=False)


def test_save_npz_roundtrip(tmp_path: Path, reach_run: tuple[dict[str, np.ndarray], dict]) -> None:
    path = tmp_path / "sub" / "dir" / "demo.npz"
    assert mwdata.save_npz(path, reach_run[0]) == path
    assert sorted(p.name for p in path.parent.iterdir()) == ["demo.npz"]  # no temp file left
    with np.load(path) as data:
        _assert_equal_arrays(reach_run[0], {k: data[k] for k in data.files})


def test_bundled_mt10_file() -> None:
    path = mwdata.BUNDLED_MT10
    assert path.is_file()
    assert path.stat().st_size < 1_000_000
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    _check_format(arrays)
    names, counts = np.unique(arrays["task_names"], return_counts=True)
    assert set(names) == set(mwdata.MT10_TASKS)
    assert np.all(counts == 20)
    assert len(arrays["episode_ends"]) == 200


def test_bundled_extra_episodes_are_new_mt10_episodes_without_states() -> None:
    from catok.data import load_data

    path = mwdata.BUNDLED_MT10.with_name("metaworld-mt10-extra.npz")
    assert path.stat().st_size < 2_000_000
    with np.load(path) as data:
        assert "observations" not in data.files  # actions only: they are training episodes for tokenizers
        names, counts = np.unique(data["task_names"], return_counts=True)
    assert set(names) == set(mwdata.MT10_TASKS) and np.all(counts == 100)
    base, extra = load_data("metaworld-mt10"), load_data("metaworld-mt10-extra")
    a, b = np.asarray(base.actions), np.asarray(extra.actions)
    seen = {a[s:e].tobytes() for s, e in zip(base.episode_starts, base.episode_ends, strict=True)}
    new = {b[s:e].tobytes() for s, e in zip(extra.episode_starts, extra.episode_ends, strict=True)}
    assert len(new) == 1000 and not new & seen  # all distinct, none repeats a bundled episode
    assert np.abs(b).max() <= 1.0 + 1e-6  # the scripted experts' clipped actions, like the bundled set
