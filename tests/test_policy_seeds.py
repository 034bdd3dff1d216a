"""benchmarks/policy_seeds.py: closed-loop result folders of several seeds pooled into one table."""

import json
from pathlib import Path

import pytest


def _tok(name: str, final: float, curve: list[float]) -> dict:
    points = [{"step": s, "success": v} for s, v in zip((50, 100), curve, strict=True)]
    final_row = {"success": {"mean": final}}
    return {"name": name, "spec": name, "final": final_row, "curve": points, "final_loss": 1.0}


def _run(folder: Path, seed: int, catok: float, oat: float, steps: int = 100, tasks=("reach-v3", "push-v3")):
    setup = {
        "data": "d",
        "tasks": list(tasks),
        "backbone": "b",
        "vision": None,
        "horizon": 20,
        "n_execute": 10,
        "episodes_per_task_final": 10,
        "train": {"steps": steps, "batch_size": 8, "lr": 1e-3, "seed": seed},
    }
    res = {
        "setup": setup,
        "tokenizers": {"catok8": _tok("catok", catok, [oat, catok]), "oat": _tok("oat", oat, [0.1, oat])},
        "variants": {"fast, relaxed": {"label": "fast relaxed", "success": {"mean": 0.3}}},
    }
    folder.mkdir(parents=True)
    (folder / "results.json").write_text(json.dumps(res))
    return folder


def test_seeds_are_pooled_and_the_targets_judged_on_the_means(tmp_path, benchmark_script):
    ps = benchmark_script("policy_seeds")
    runs = [
        ps.parse_run(str(_run(tmp_path / f"s{s}", s, c, o))) for s, c, o in ((0, 0.8, 0.6), (1, 0.6, 0.7))
    ]
    res = ps.aggregate(runs)
    catok, oat = res["rows"]["catok8"], res["rows"]["oat"]
    assert catok["mean"] == pytest.approx(0.7) and oat["mean"] == pytest.approx(0.65)
    assert (catok["successes"], catok["episodes"]) == (28, 40)  # 2 tasks x 10 episodes x 2 seeds
    assert catok["mean_curve"] == {50: pytest.approx(0.65), 100: pytest.approx(0.7)}
    t = res["targets"]
    assert t["best_baseline"] == "oat" and t["highest_mean_success"]["met"]
    # CATok's mean curve reaches OAT's final mean (0.65) at step 50 of 100: half the steps.
    assert t["steps_to_best_baseline"]["step"] == 50 and t["steps_to_best_baseline"]["met"]
    assert res["rows"]["fast relaxed"]["kind"] == "fast"
    assert "| catok8 | 0.80 | 0.60 | **0.700** ± 0.141 | 28/40" in ps.markdown(res, "t")


def test_labels_kept_and_renamed_and_mismatches_refused(tmp_path, benchmark_script):
    ps = benchmark_script("policy_seeds")
    a = _run(tmp_path / "a", 0, 0.8, 0.6)
    res = ps.aggregate([ps.parse_run(f"{a}:oat=OAT")])
    assert list(res["rows"]) == ["OAT"]
    with pytest.raises(SystemExit, match=r"no row \['bin'\]"):
        ps.aggregate([ps.parse_run(f"{a}:bin")])
    with pytest.raises(SystemExit, match="'catok8' already has seed 0"):
        ps.aggregate([ps.parse_run(str(a)), ps.parse_run(str(_run(tmp_path / "b", 0, 0.5, 0.5)))])
    with pytest.raises(SystemExit, match="tasks .* differs"):
        ps.aggregate(
            [ps.parse_run(str(a)), ps.parse_run(str(_run(tmp_path / "c", 1, 0.5, 0.5, tasks=("reach-v3",))))]
        )
    with pytest.raises(SystemExit, match="policy steps 200 differs"):
        ps.aggregate([ps.parse_run(str(a)), ps.parse_run(str(_run(tmp_path / "d", 1, 0.5, 0.5, steps=200)))])
    other = _run(tmp_path / "e", 1, 0.5, 0.5)
    res = json.loads((other / "results.json").read_text())
    res["tokenizers"]["catok8"]["spec"] = "runs/another-tokenizer"
    (other / "results.json").write_text(json.dumps(res))
    with pytest.raises(SystemExit, match="row 'catok8' is tokenizer 'runs/another-tokenizer' there"):
        ps.aggregate([ps.parse_run(str(a)), ps.parse_run(str(other))])
    (other / "results.json").write_text("{not json")
    with pytest.raises(SystemExit, match="is not a policy_compare.py result"):
        ps.aggregate([ps.parse_run(str(other))])
    with pytest.raises(SystemExit, match="no results.json"):
        ps.aggregate([ps.parse_run(str(tmp_path / "nowhere"))])
