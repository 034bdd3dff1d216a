"""examples/swap_tokenizer.py end to end on the tiny preset: CATok and FAST through AutoProcessor."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from catok.processor import CATokProcessor

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "swap_tokenizer.py"


def run_example(tmp_path: Path, *args: str) -> dict:
    out = tmp_path / "report.json"
    env = {
        **os.environ,
        "HF_MODULES_CACHE": str(tmp_path / "modules"),
        "HF_HUB_OFFLINE": "1",
        "OMP_NUM_THREADS": "1",
    }
    proc = subprocess.run(
        [sys.executable, str(EXAMPLE), *args, "--json", str(out)],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "undecodable_chunks" in proc.stdout
    return json.loads(out.read_text())


@pytest.fixture(scope="module")
def catok_folder(tiny_trained, tmp_path_factory):
    return CATokProcessor(tiny_trained.tokenizer).save_pretrained(tmp_path_factory.mktemp("ex") / "tiny")


def test_swap_tokenizer_catok(catok_folder, tmp_path):
    r = run_example(tmp_path, "--tokenizer", "catok", "--folder", str(catok_folder), "--chunks", "16")
    assert r["processor"] == "CATokProcessor" and r["fixed_length"] and r["chunks"] == 16
    assert r["tokens_per_chunk"] == {"mean": 8.0, "min": 8, "max": 8} and r["generated_tokens_per_chunk"] == 8
    assert r["undecodable_chunks"] == 0  # every K in-range ids decode
    assert r["teacher_forcing_loss"]["last"] < r["teacher_forcing_loss"]["first"] / 2
    assert r["generated_ids_matching_targets"] > 0.5  # teacher forcing took
    assert np.isfinite(r["mae_generated"]) and np.isfinite(r["mae_tokenizer_round_trip"])


def test_swap_tokenizer_fast_and_a_fresh_catok(tmp_path):
    r = run_example(tmp_path, "--tokenizer", "fast", "--chunks", "16", "--steps", "20")
    assert r["tokenizer"] == "fast" and not r["fixed_length"]
    tpc = r["tokens_per_chunk"]
    assert tpc["min"] < tpc["max"] < 20 * 4  # variable length, compressed
    assert 0 <= r["undecodable_chunks"] <= 16
    assert r["mae_tokenizer_round_trip"] < 0.05  # FAST alone is close to lossless here
    r = run_example(tmp_path, "--tokenizer", "catok", "--train-steps", "10", "--chunks", "4", "--steps", "2")
    assert r["folder"] == "(made here: catok)" and r["undecodable_chunks"] == 0
