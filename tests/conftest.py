import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from catok import get_preset
from catok.data import load_data
from catok.train import train

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def benchmark_script():
    """Loads ``benchmarks/NAME.py`` as a module (the benchmark scripts are not a package)."""

    def load(name: str):
        spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return load


@pytest.fixture(scope="session")
def mt10():
    return load_data("metaworld-mt10")


@pytest.fixture(scope="session")
def tiny_trained(mt10, tmp_path_factory):
    """A tiny CATok trained briefly on the bundled data (shared by the tests that only read it)."""
    preset = get_preset("tiny")
    out = tmp_path_factory.mktemp("tiny_tok")
    cfg = preset.train.replace(steps=60, eval_every=60, save_every=60)
    return train(mt10, preset.model, cfg, out, progress=False)


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.fixture
def two_ranks(tmp_path):
    """``run(body, port)``: torchrun ``body`` (a script whose argv[1] is an output folder; it must save
    ``vec{rank}_of2.pt``) with 2 CPU processes (gloo) -> (output folder, rank-0 vector, rank-1 vector)."""
    root = Path(__file__).resolve().parents[1]

    def run(body: str, port: int):
        script, out = tmp_path / "ddp.py", tmp_path / "out"
        script.write_text(body)
        env = {**os.environ, "PYTHONPATH": str(root / "src"), "OMP_NUM_THREADS": "1"}
        cmd = [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--nproc_per_node",
            "2",
            "--master_port",
            str(port),
        ]
        proc = subprocess.run(
            [*cmd, str(script), str(out)], env=env, capture_output=True, text=True, timeout=300
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
        return out, torch.load(out / "vec0_of2.pt", weights_only=True), torch.load(
            out / "vec1_of2.pt", weights_only=True
        )

    return run
