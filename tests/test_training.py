"""The one training loop: crash safety (SIGKILL mid-run, then resume), checkpoint integrity, EMA."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from catok import get_preset
from catok.data import load_data
from catok.data.episodes import ChunkDataset
from catok.loop import (
    CHECKPOINT_DIR,
    PREVIOUS_CHECKPOINT_DIR,
    CheckpointError,
    WeightEMA,
    verify_checkpoint,
)
from catok.train import train, validation_metrics

ROOT = Path(__file__).resolve().parents[1]
STEPS, SAVE_EVERY = 60, 10

CHILD = f"""
import sys, time, torch
torch.set_num_threads(1)
from catok import get_preset
from catok.data import load_data
from catok.data.episodes import ChunkDataset
from catok.train import train, validation_metrics
p = get_preset("tiny")
cfg = p.train.replace(steps={STEPS}, save_every={SAVE_EVERY}, eval_every={STEPS}, log_every=5)
slow = (lambda step, model, norm: time.sleep(0.05)) if sys.argv[2] == "slow" else None
train(load_data("metaworld-mt10"), p.model, cfg, sys.argv[1], progress=False, callback=slow,
      resume=sys.argv[3] == "resume")
"""


def _cfg():
    p = get_preset("tiny")
    return p, p.train.replace(steps=STEPS, save_every=SAVE_EVERY, eval_every=STEPS, log_every=5)


def _child(out: Path, speed: str, mode: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src"), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-c", CHILD, str(out), speed, mode], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _checkpoint_step(out: Path) -> int:
    try:
        return json.loads((out / CHECKPOINT_DIR / "state.json").read_text())["step"]
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        return 0


@pytest.mark.slow
def test_sigkill_mid_run_then_resume_equals_uninterrupted(tmp_path):
    p, cfg = _cfg()
    full = train(load_data("metaworld-mt10"), p.model, cfg, tmp_path / "full", progress=False)
    out = tmp_path / "killed"
    proc = _child(out, "slow", "fresh")
    deadline = time.monotonic() + 120
    while _checkpoint_step(out) < 2 * SAVE_EVERY and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the child finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = _checkpoint_step(out)
    assert SAVE_EVERY <= killed_at < STEPS
    resumed = _child(out, "fast", "resume")
    _, err = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, err.decode()[-2000:]
    a = load_file(str(tmp_path / "full" / "model.safetensors"))
    b = load_file(str(out / "model.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert torch.equal(a["quantizer.codebook"], full.tokenizer.model.quantizer.codebook)


def test_corrupted_checkpoint_is_detected_and_previous_kept(tmp_path):
    p, cfg = _cfg()
    data = load_data("metaworld-mt10")
    train(data, p.model, cfg.replace(steps=30), tmp_path, progress=False, stop_after=20)
    ckpt, prev = tmp_path / CHECKPOINT_DIR, tmp_path / PREVIOUS_CHECKPOINT_DIR
    assert verify_checkpoint(ckpt)["step"] == 20
    assert verify_checkpoint(prev)["step"] == 10  # the checkpoint before is kept
    weights = ckpt / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])  # truncate
    with pytest.raises(CheckpointError, match=r"model\.safetensors does not match its checksum") as e:
        train(data, p.model, cfg.replace(steps=30), tmp_path, resume=True, progress=False)
    assert "checkpoint.prev (step 10) is intact" in str(e.value)
    assert verify_checkpoint(prev)["step"] == 10  # the failed resume did not touch it
    (ckpt / "state.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        verify_checkpoint(ckpt)


def test_resume_from_previous_when_crash_fell_between_renames(tmp_path):
    p, cfg = _cfg()
    data = load_data("metaworld-mt10")
    train(data, p.model, cfg, tmp_path / "full", progress=False)
    part = tmp_path / "part"
    train(data, p.model, cfg, part, progress=False, stop_after=20)
    os.rename(part / CHECKPOINT_DIR, tmp_path / "lost")  # as if killed between the two renames
    r = train(data, p.model, cfg, part, resume=True, progress=False)
    assert r.steps == STEPS
    a, b = load_file(str(tmp_path / "full/model.safetensors")), load_file(str(part / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_weight_ema_by_hand():
    lin = torch.nn.Linear(2, 1, bias=False)
    with torch.no_grad():
        lin.weight.fill_(1.0)
    ema = WeightEMA(lin, decay=0.9)
    with torch.no_grad():
        lin.weight.fill_(3.0)
    ema.update(lin)  # n=1: decay min(0.9, 2/11) = 2/11 -> 1 * 2/11 + 3 * 9/11
    assert torch.allclose(ema.shadow["weight"], torch.full((1, 2), (2 + 27) / 11))
    for _ in range(200):
        ema.update(lin)
    assert torch.allclose(ema.shadow["weight"], torch.full((1, 2), 3.0), atol=1e-6)
    with torch.no_grad():
        lin.weight.fill_(5.0)
    with ema.applied(lin):
        assert torch.allclose(lin.weight, torch.full((1, 2), 3.0), atol=1e-6)
    assert torch.equal(lin.weight, torch.full((1, 2), 5.0))  # restored


def test_ema_run_publishes_averaged_weights_and_resumes_exactly(tmp_path):
    p, cfg = _cfg()
    cfg = cfg.replace(ema_decay=0.95, keep_best=False)
    data = load_data("metaworld-mt10")
    full = train(data, p.model, cfg, tmp_path / "full", progress=False)
    part = train(data, p.model, cfg, tmp_path / "part", progress=False, stop_after=20)
    assert (tmp_path / "part" / CHECKPOINT_DIR / "ema.safetensors").is_file()
    resumed = train(data, p.model, cfg, tmp_path / "part", resume=True, progress=False)
    a, b = full.tokenizer.model.state_dict(), resumed.tokenizer.model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    raw = load_file(str(tmp_path / "full" / CHECKPOINT_DIR / "model.safetensors"))  # live weights
    published = load_file(str(tmp_path / "full" / "model.safetensors"))
    assert not torch.equal(raw["decoder.out.weight"], published["decoder.out.weight"])
    assert torch.equal(raw["quantizer.codebook"], published["quantizer.codebook"])  # buffers are live
    assert part.steps == 20


def test_keep_best_publishes_the_best_validation_step(tmp_path):
    p, cfg = _cfg()
    cfg = cfg.replace(steps=40, eval_every=10, log_every=10, save_every=40, lr=5e-2)  # lr high: unstable
    r = train(load_data("metaworld-mt10"), p.model, cfg, tmp_path, progress=False)
    evals = {h["step"]: h["val_mse_steps1"] for h in r.history if "val_mse_steps1" in h}
    assert sorted(evals) == [10, 20, 30, 40]
    assert r.best_step == min(evals, key=evals.get)
    data = load_data("metaworld-mt10")
    val = ChunkDataset(data, np.asarray(r.split["val"]), p.model.horizon, cfg.stride)
    pick = np.linspace(0, len(val) - 1, min(cfg.eval_max_chunks, len(val))).astype(np.int64)
    x_val = r.tokenizer.normalizer.normalize(torch.from_numpy(val.chunks(pick)))
    again = validation_metrics(r.tokenizer.model, x_val)["val_mse_steps1"]
    assert again == pytest.approx(evals[r.best_step], rel=1e-5)  # the published weights are the best


def test_betas_and_grad_clip_reach_the_optimizer(tmp_path, monkeypatch):
    """OptimConfig.betas go to AdamW and grad_clip to the gradient clipping of every step (None:
    no clipping): the fields exist for the trainers that share the loop, and no preset changes them."""
    import accelerate

    seen = {"betas": [], "clip": []}
    adamw = torch.optim.AdamW

    def spy_adamw(params, **kw):
        seen["betas"].append(kw["betas"])
        return adamw(params, **kw)

    clip = accelerate.Accelerator.clip_grad_norm_

    def spy_clip(self, parameters, max_norm, *a, **kw):
        seen["clip"].append(max_norm)
        return clip(self, parameters, max_norm, *a, **kw)

    monkeypatch.setattr(torch.optim, "AdamW", spy_adamw)
    monkeypatch.setattr(accelerate.Accelerator, "clip_grad_norm_", spy_clip)
    p = get_preset("tiny")
    data = load_data("metaworld-mt10")
    cfg = p.train.replace(steps=3, eval_every=3, save_every=3, log_every=1, betas=(0.8, 0.95), grad_clip=0.25)
    train(data, p.model, cfg, tmp_path / "a", progress=False)
    assert seen["betas"] == [(0.8, 0.95)] and seen["clip"] == [0.25] * 3
    seen["clip"].clear()
    train(data, p.model, cfg.replace(grad_clip=None), tmp_path / "b", progress=False)
    assert seen["clip"] == []
