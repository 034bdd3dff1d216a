import json
import socket
from pathlib import Path

import numpy as np
import pytest
import torch

from catok import CATokTokenizer, get_preset
from catok.config import OptimConfig
from catok.data import EpisodeData
from catok.data.episodes import EpisodeSplit
from catok.loop import LoopConfig, lr_factor, schedule_progress
from catok.train import train

ROOT = Path(__file__).resolve().parents[1]


def _factor(step, cfg, elapsed=0.0):
    return lr_factor(step, schedule_progress(step, elapsed, cfg), cfg.optim.warmup_steps,
                     cfg.optim.min_lr_ratio)


def test_lr_schedule_by_steps():
    cfg = LoopConfig(steps=100, optim=OptimConfig(lr=1.0, warmup_steps=10, min_lr_ratio=0.1))
    assert _factor(0, cfg) == pytest.approx(0.1)
    assert _factor(9, cfg) == pytest.approx(1.0)
    assert _factor(10, cfg) == pytest.approx(1.0)
    assert _factor(55, cfg) == pytest.approx(0.55)  # half-way through the cosine: (1 + 0.1) / 2
    assert _factor(100, cfg) == pytest.approx(0.1)


def test_lr_schedule_by_wall_clock():
    """With schedule_seconds the cosine follows elapsed time; warm-up still counts steps."""
    cfg = LoopConfig(steps=10**9, optim=OptimConfig(lr=1.0, warmup_steps=10), schedule_seconds=100.0)
    assert _factor(0, cfg, elapsed=0.0) == pytest.approx(0.1)  # warm-up: (0 + 1) / 10
    assert _factor(5, cfg, elapsed=50.0) == pytest.approx(0.5)  # min(warm-up 0.6, cosine 0.5)
    assert _factor(500, cfg, elapsed=25.0) == pytest.approx(0.5 * (1 + np.cos(np.pi * 0.25)))
    assert _factor(500, cfg, elapsed=50.0) == pytest.approx(0.5)
    assert _factor(500, cfg, elapsed=150.0) == pytest.approx(0.0)  # clamped past the budget
    # a step cap reached before the time is up ends the schedule too
    capped = LoopConfig(steps=1000, optim=OptimConfig(lr=1.0, warmup_steps=0), schedule_seconds=100.0)
    assert schedule_progress(750, 10.0, capped) == pytest.approx(0.75)


def test_tiny_preset_overfits_a_handful_of_chunks(tmp_path):
    rng = np.random.default_rng(0)
    t = np.linspace(0, 1, 20)[:, None]
    chunks = np.stack([np.sin(2 * np.pi * (f * t + p)) * 0.8 for f, p in rng.uniform(0.3, 1.5, (6, 2))])
    chunks = np.repeat(chunks[..., :1], 4, axis=-1) * np.array([1.0, -0.5, 0.3, 0.9])  # (6, 20, 4)
    data = EpisodeData(chunks.reshape(-1, 4).astype(np.float32), np.arange(1, 7) * 20, source="handful")
    preset = get_preset("tiny")
    cfg = preset.train.replace(
        steps=1200, val_fraction=0.0, stride=20, lr=3e-3, warmup_steps=20, save_every=1200, log_every=100
    )
    # 1200 steps: at 600 the result swung from 0.12 to 0.72 of the baseline with the seed and even
    # with the float rounding (thread count, attention kernel); at 1200 seeds 0 to 3 reach 0.02-0.04.
    result = train(data, preset.model, cfg, tmp_path, progress=False)
    tok = result.tokenizer
    x = tok.normalizer.normalize(torch.from_numpy(chunks.astype(np.float32)))
    rec = tok.decode_normalized(tok.encode_normalized(x), num_steps=1)
    mse = float(((rec - x) ** 2).mean())
    baseline = float(((x - x.mean(0)) ** 2).mean())  # the best prediction that ignores the tokens
    # A decoder that ignores its tokens reaches 1.
    assert mse < 0.2 * baseline, (mse, baseline)


def test_resume_equals_uninterrupted(mt10, tmp_path):
    preset = get_preset("tiny")
    cfg = preset.train.replace(steps=24, eval_every=12, save_every=12, log_every=12)
    full = train(mt10, preset.model, cfg, tmp_path / "full", progress=False)
    part = train(mt10, preset.model, cfg, tmp_path / "part", progress=False, stop_after=12)
    assert part.steps == 12
    assert json.loads((tmp_path / "part/checkpoint/state.json").read_text())["step"] == 12
    resumed = train(mt10, preset.model, cfg, tmp_path / "part", resume=True, progress=False)
    assert resumed.steps == 24
    a, b = full.tokenizer.model.state_dict(), resumed.tokenizer.model.state_dict()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    logged = [json.loads(line)["step"] for line in (tmp_path / "part/log.jsonl").read_text().splitlines()]
    assert logged == [12, 24]
    again = CATokTokenizer.from_pretrained(tmp_path / "part")
    assert torch.equal(again.model.quantizer.codebook, full.tokenizer.model.quantizer.codebook)


def test_resume_without_checkpoint_errors(mt10, tmp_path):
    preset = get_preset("tiny")
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        train(mt10, preset.model, preset.train, tmp_path, resume=True, progress=False)


def test_action_dim_mismatch_errors(mt10, tmp_path):
    preset = get_preset("tiny")
    with pytest.raises(ValueError, match="action_dim=7"):
        train(mt10, preset.model.replace(action_dim=7), preset.train, tmp_path, progress=False)


def test_explicit_split_is_used_and_checked(mt10, tmp_path):
    preset = get_preset("tiny")
    cfg = preset.train.replace(steps=4, eval_every=4, save_every=4, log_every=4)
    given = EpisodeSplit(np.array([5, 1, 3]), np.array([0, 2]), seed=0, val_fraction=0.0)
    res = train(mt10, preset.model, cfg, tmp_path / "run", progress=False, split=given, stop_after=2)
    assert res.split["train"] == [1, 3, 5] and res.split["val"] == [0, 2]
    assert json.loads((tmp_path / "run/split.json").read_text())["val"] == [0, 2]
    resumed = train(mt10, preset.model, cfg, tmp_path / "run", resume=True, progress=False, split=given)
    assert resumed.steps == 4
    other = EpisodeSplit(np.array([1, 3]), np.array([0, 2]), seed=0, val_fraction=0.0)
    with pytest.raises(ValueError, match="another episode split"):
        train(mt10, preset.model, cfg, tmp_path / "run", resume=True, progress=False, split=other)
    for bad, match in (
        (EpisodeSplit(np.array([1, 2]), np.array([2]), 0, 0.0), r"episodes \[2\] are both"),
        (EpisodeSplit(np.array([1, 10_000]), np.array([0]), 0, 0.0), "outside 0..199"),
        (EpisodeSplit(np.array([], np.int64), np.array([0]), 0, 0.0), "nothing"),
    ):
        with pytest.raises(ValueError, match=match):
            train(mt10, preset.model, cfg, tmp_path / "bad", progress=False, split=bad)


def test_validation_metrics_logged(tiny_trained):
    last = tiny_trained.history[-1]
    for key in (
        "val_mse_steps1",
        "val_vrr_steps1",
        "val_vrr_steps10",
        "val_codes_used",
        "val_perplexity",
        "samples_per_s",
        "train_mse_steps1",
        "lr",
        "grad_norm",
    ):
        assert key in last
    assert set(last["val_vrr_steps1"]) == {"0.005", "0.01", "0.02", "0.05"}
    split = tiny_trained.split
    assert not set(split["train"]) & set(split["val"])


def free_port() -> int:
    """A TCP port that is free on 127.0.0.1 now (the OS picks it), for torchrun's rendezvous."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_process_data_parallel(two_ranks):
    """torchrun with 2 CPU processes (gloo) through Accelerate: ranks stay identical."""
    out, v0, v1 = two_ranks(
        "import sys, torch\n"
        "torch.set_num_threads(1)\n"
        "import torch.distributed as dist\n"
        "from catok import get_preset\n"
        "from catok.data import load_data\n"
        "from catok.train import train\n"
        "p = get_preset('tiny')\n"
        "r = train(load_data('metaworld-mt10'), p.model, p.train.replace(steps=6, eval_every=6, save_every=6,"
        " log_every=3), sys.argv[1], progress=False)\n"
        "m = r.tokenizer.model\n"
        "vec = torch.cat([t.detach().flatten() for t in list(m.parameters()) + list(m.buffers())])\n"
        "torch.save(vec, f'{sys.argv[1]}/vec{dist.get_rank()}_of{dist.get_world_size()}.pt')\n",
        free_port(),
    )
    assert torch.equal(v0, v1)
    init = torch.cat(
        [t.detach().flatten() for t in list(CATokTokenizer.from_pretrained(out).model.parameters())]
    )
    assert torch.equal(init, v0[: init.numel()])  # rank 0 saved what the ranks hold
    assert len((out / "log.jsonl").read_text().splitlines()) == 2  # only rank 0 logs


def test_capacity_warning_for_codebooks_not_for_grids():
    from catok import get_preset
    from catok.sizing import check_capacity

    small = get_preset("small").model
    warning = check_capacity(small, 400)  # 20 chunks x 16 tokens: 320 vectors for 4096 codes
    assert warning is not None and "codebook_size 4096 is far too large for 400 training steps" in warning
    assert check_capacity(small, 10**6) is None
    assert check_capacity(get_preset("small-rvq").model, 400) is None  # a fixed grid: nothing to fill


def test_codebook_size_auto_keeps_a_grid(tmp_path, capsys):
    import json

    from catok.cli import main

    out = tmp_path / "grid"
    argv = ["train", "--data", "metaworld-mt10", "--preset", "small-rvq", "--codebook-size", "auto",
            "--steps", "1", "--out", str(out), "--no-progress", "--no-eval", "--eval-max-chunks", "64"]
    assert main(argv) == 0
    assert "quantizer is a fixed grid whose entries need no training data; keeping its 4096 codes" in (
        capsys.readouterr().out)
    assert json.loads((out / "config.json").read_text())["quantizer"]["codebook_size"] == 4096
    # small-rvq records the discrete dims (MT10's gripper: -1, 0, 0.6, 1); --discrete-levels 0 does not
    levels = json.loads((out / "normalizer.json").read_text())["levels"]
    assert list(levels) == ["3"] and [round(v, 3) for v in levels["3"]] == [-1.0, 0.0, 0.6, 1.0]
    assert main(argv[:-6] + ["--discrete-levels", "0", "--out", str(tmp_path / "off"), "--no-progress",
                             "--no-eval", "--eval-max-chunks", "64"]) == 0
    assert "levels" not in json.loads((tmp_path / "off" / "normalizer.json").read_text())
