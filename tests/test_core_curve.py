"""benchmarks/core_curve.py --rescore: a saved tokenizer of a curve scored with encode-time search."""

import json
from pathlib import Path

import pytest


def _curve_file(path: Path, tok_dir: Path, num_tokens: int) -> Path:
    split = json.loads((tok_dir / "split.json").read_text())
    vrr = {"0.005": 0.0, "0.01": 0.0, "0.02": 0.1, "0.05": 0.2}
    block = {"mse": 0.5, "vrr": vrr}
    result = {
        "preset": "tiny", "data": "metaworld-mt10", "num_tokens": num_tokens, "budget_minutes": 1.0,
        "threads": 1, "lr": 1e-3, "batch_size": 8, "seed": 0, "val_chunks": 1, "val_episodes": 1,
        "loadavg_start": [0.0, 0.0, 0.0],
        "machine": {"platform": "x", "cpu_count": 1, "torch": "t", "python": "p"},
        "split": {"val": split["val"], "seed": 0, "val_fraction": 0.1},
        "curve": [{"minutes": 1.0, "step": 60, "mse": 0.5, "vrr": vrr, "codes_used": 3,
                   "by_decode_steps": {"1": block, "10": block}}],
    }
    path.write_text(json.dumps(result))
    return path


def test_rescore_records_plain_and_searched_scores(tiny_trained, tmp_path, benchmark_script):
    tok_dir = Path(tiny_trained.out_dir)
    out = _curve_file(tmp_path / "core.json", tok_dir, tiny_trained.tokenizer.num_tokens)
    benchmark_script("core_curve").rescore(tok_dir, out, [2], threads=1)
    r = json.loads(out.read_text())["rescored"]
    assert r["final_milestone"]["step"] == 60 and r["folder"] == str(tok_dir)
    assert r["search"]["2"]["mse"] <= r["plain"]["mse"] + 1e-9  # the nearest code is always a candidate
    assert r["search"]["2"]["encode_seconds"] > 0 and "loadavg_end" in r
    assert "## Rescored" in out.with_suffix(".md").read_text()


def test_rescore_refuses_another_split_or_k(tiny_trained, tmp_path, benchmark_script):
    tok_dir = Path(tiny_trained.out_dir)
    out = _curve_file(tmp_path / "core.json", tok_dir, tiny_trained.tokenizer.num_tokens)
    data = json.loads(out.read_text())
    data["split"]["val"] = [0, 1, 2]
    out.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="another split"):
        benchmark_script("core_curve").rescore(tok_dir, out, [2], threads=1)
    out = _curve_file(tmp_path / "core2.json", tok_dir, tiny_trained.tokenizer.num_tokens + 1)
    with pytest.raises(ValueError, match="K="):
        benchmark_script("core_curve").rescore(tok_dir, out, [2], threads=1)


def test_rescore_without_a_curve_file_names_it(tiny_trained, tmp_path, benchmark_script):
    curve = benchmark_script("core_curve")
    with pytest.raises(FileNotFoundError, match="no_such.json does not exist"):
        curve.rescore(Path(tiny_trained.out_dir), tmp_path / "no_such.json", [2], threads=1)
