"""The README's results table is what benchmarks/headline.py writes from headline.json."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "headline.py"
JSON = ROOT / "benchmarks" / "results" / "headline.json"


def run_check(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(SCRIPT), "--check", *args], capture_output=True, text=True, cwd=ROOT, timeout=60
    )


def test_readme_table_and_json_are_current():
    done = run_check()
    assert done.returncode == 0, done.stderr


def test_check_fails_on_a_tampered_readme(tmp_path):
    readme = tmp_path / "README.md"
    text = (ROOT / "README.md").read_text()
    row = next(line for line in text.splitlines() if line.startswith("| metaworld-mt10 |"))
    cells = row.split(" | ")
    cells[3] = "0.999" if cells[3] != "0.999" else "0.998"  # the VRR@0.02 cell
    readme.write_text(text.replace(row, " | ".join(cells)))
    done = run_check("--readme", str(readme))
    assert done.returncode == 1
    assert "differs" in done.stderr


def test_check_fails_on_a_stale_json(tmp_path):
    stale = json.loads(JSON.read_text())
    stale["reconstruction"]["metaworld-mt10"]["fast"]["mse"] *= 2
    path = tmp_path / "headline.json"
    path.write_text(json.dumps(stale))
    done = run_check("--json", str(path))
    assert done.returncode == 1
    assert "result files" in done.stderr


def test_format_and_sources():
    headline = json.loads(JSON.read_text())
    assert set(headline) == {"reconstruction", "closed_loop", "default_tokenizer"}
    assert set(headline["reconstruction"]) == {
        "metaworld-mt10", "metaworld-mt50", "synthetic-joint", "synthetic-teleop", "synthetic-small",
        "synthetic-bimanual",
    }
    assert set(headline["closed_loop"]) == {"mt10", "mt50-hard"}
    for rows in headline["reconstruction"].values():
        assert "fast" in rows
        for entry in rows.values():
            if entry is not None:
                assert set(entry) == {"vrr@0.02", "vrr@0.05", "vrr@0.02_10steps", "mse", "tokens_per_chunk",
                                      "file"}
                assert (ROOT / entry["file"]).is_file()
    for rows in headline["closed_loop"].values():
        for entry in rows.values():
            if entry is not None:
                assert set(entry) == {"success_mean", "seeds", "latency_ms", "file"}
                assert (ROOT / entry["file"]).is_file()
    assert headline["default_tokenizer"] in headline["reconstruction"]["metaworld-mt10"]


def test_unmeasured_rows_read_not_measured():
    """A row without a result file renders as "not measured", never as a number."""
    sys.path.insert(0, str(SCRIPT.parent))
    try:
        import headline as script
    finally:
        sys.path.remove(str(SCRIPT.parent))
    headline = json.loads(JSON.read_text())
    tasks = next(iter(headline["closed_loop"]))
    headline["closed_loop"][tasks]["fast"] = None
    row = next(line for line in script.render(headline).splitlines()
               if line.startswith("|  | FAST |") and "not measured" in line)
    assert row.split(" | ")[2] == "not measured"


def test_copied_readme_passes_unchanged(tmp_path):
    readme = tmp_path / "README.md"
    shutil.copy(ROOT / "README.md", readme)
    assert run_check("--readme", str(readme)).returncode == 0
