"""The one training loop of the package: the tokenizer trainer, the policy trainer and OAT all run it.

It owns what every trainer needs and nothing model-specific:

- the learning-rate schedule (linear warm-up, then cosine decay to a floor), laid over steps or
  over wall-clock seconds (``LoopConfig.schedule_seconds``);
- gradient clipping, an optional exponential moving average (EMA) of the weights;
- logging: metrics stay tensors until a log step reads them (no host sync per step), JSONL records;
- atomic checkpoints with a checksum manifest, the previous good one kept as ``checkpoint.prev``,
  and exact resume (every step re-seeds torch and numpy from (seed, step, rank));
- stopping in agreement across data-parallel ranks (Accelerate);
- publishing the finished folder (``publish(folder)`` is the caller's, called once on rank 0).

A trainer passes a model, a batch function ``batch_fn(step, rng) -> batch`` and a loss function
``loss_fn(batch) -> (loss, metrics)``. Wall-clock schedules are not exactly resumable (elapsed time
restarts at the resume); step schedules are.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tqdm.auto import tqdm

from .config import OptimConfig

logger = logging.getLogger(__name__)

CHECKPOINT_DIR = "checkpoint"
PREVIOUS_CHECKPOINT_DIR = "checkpoint.prev"
LOG_NAME = "log.jsonl"
STATE_NAME = "state.json"
OPTIMIZER_NAME = "optimizer.pt"
EMA_NAME = "ema.safetensors"


class CheckpointError(RuntimeError):
    """A checkpoint folder that is missing, truncated or corrupted."""


@dataclass(frozen=True)
class LoopConfig:
    """What the loop needs of a run's settings (each trainer maps its own train config onto it).

    ``schedule_seconds``: lay warm-up + cosine over wall-clock seconds instead of ``steps`` and stop
    when the time is up (or at ``steps``, whichever comes first; progress is the larger fraction).
    ``ema_decay``: 0 turns the weight EMA off; otherwise the EMA's decay after its warm-up
    (decay_n = min(ema_decay, (1 + n) / (10 + n)) at update n).
    """

    steps: int
    optim: OptimConfig = field(default_factory=OptimConfig)
    log_every: int = 50
    save_every: int = 1000
    seed: int = 0
    schedule_seconds: float | None = None
    ema_decay: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.steps, int) or self.steps <= 0:
            raise ValueError(f"steps must be a positive int, got {self.steps!r}")
        if not isinstance(self.optim, OptimConfig):
            raise ValueError(f"LoopConfig.optim must be an OptimConfig, got {self.optim!r}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay!r}")
        if self.schedule_seconds is not None and not self.schedule_seconds > 0:
            raise ValueError(f"schedule_seconds must be positive, got {self.schedule_seconds!r}")


def lr_factor(step: int, progress: float, warmup_steps: int, min_lr_ratio: float = 0.0) -> float:
    """Multiplier of the peak lr at ``step`` (0-based): linear warm-up over ``warmup_steps`` steps,
    then cosine decay from 1 to ``min_lr_ratio`` as ``progress`` goes 0 -> 1 (clamped)."""
    cosine = min_lr_ratio + (1 - min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * min(max(progress, 0.0), 1.0)))
    if step < warmup_steps:
        return min((step + 1) / warmup_steps, cosine)
    return cosine


def schedule_progress(step: int, elapsed: float, cfg: LoopConfig) -> float:
    """Fraction of the schedule done after ``step`` steps and ``elapsed`` seconds.

    By steps, the cosine starts after the warm-up: (step - warmup) / (steps - warmup). By wall
    clock, elapsed / schedule_seconds (the warm-up is still counted in steps).
    """
    warmup = cfg.optim.warmup_steps
    by_steps = (step - warmup) / max(cfg.steps - warmup, 1)
    if cfg.schedule_seconds is None:
        return by_steps
    return max(elapsed / cfg.schedule_seconds, step / cfg.steps)


class WeightEMA:
    """EMA of a module's floating-point parameters (buffers are taken live from the module)."""

    def __init__(self, module: torch.nn.Module, decay: float) -> None:
        self.decay = decay
        self.num_updates = 0
        self.shadow = {n: p.detach().clone() for n, p in module.named_parameters()}

    @torch.no_grad()
    def update(self, module: torch.nn.Module) -> None:
        self.num_updates += 1
        d = min(self.decay, (1 + self.num_updates) / (10 + self.num_updates))
        names = list(self.shadow)
        params = dict(module.named_parameters())
        torch._foreach_lerp_([self.shadow[n] for n in names], [params[n].detach() for n in names], 1 - d)

    def state_dict(self, module: torch.nn.Module) -> dict[str, torch.Tensor]:
        """The module's state dict with its parameters replaced by their averages."""
        state = module.state_dict()
        return {k: self.shadow.get(k, v).detach().cpu().contiguous() for k, v in state.items()}

    @contextlib.contextmanager
    def applied(self, module: torch.nn.Module):
        """Temporarily swap the averaged weights into ``module`` (restored on exit)."""
        params = dict(module.named_parameters())
        backup = {n: p.detach().clone() for n, p in params.items()}
        with torch.no_grad():
            for n, p in params.items():
                p.copy_(self.shadow[n])
        try:
            yield module
        finally:
            with torch.no_grad():
                for n, p in params.items():
                    p.copy_(backup[n])


# ---- checkpoints ------------------------------------------------------------------------------
def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_checkpoint(out: Path, write: Callable[[Path], None], state: Mapping[str, Any]) -> Path:
    """Write ``out/checkpoint`` atomically: ``write(tmp)`` fills the files, then ``state.json`` with a
    sha256 manifest of them is written last. The checkpoint it replaces becomes ``checkpoint.prev``."""
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{CHECKPOINT_DIR}.tmp-", dir=out))
    try:
        write(tmp)
        files = sorted(p.name for p in tmp.iterdir() if p.is_file())
        manifest = {name: _sha256(tmp / name) for name in files}
        (tmp / STATE_NAME).write_text(json.dumps({**state, "manifest": manifest}))
        ckpt, prev = out / CHECKPOINT_DIR, out / PREVIOUS_CHECKPOINT_DIR
        if ckpt.exists():
            if prev.exists():
                shutil.rmtree(prev)
            os.replace(ckpt, prev)
        os.replace(tmp, ckpt)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out / CHECKPOINT_DIR


def verify_checkpoint(folder: Path) -> dict[str, Any]:
    """The checkpoint's ``state.json`` after checking every file against its manifest.

    Raises ``CheckpointError`` naming the bad file and, where one is intact, the previous checkpoint.
    """
    folder = Path(folder)

    def fail(why: str) -> CheckpointError:
        prev = folder.parent / PREVIOUS_CHECKPOINT_DIR
        hint = ""
        if folder.name == CHECKPOINT_DIR and prev.is_dir():
            try:
                step = verify_checkpoint(prev)["step"]
                hint = (f"; the previous checkpoint {prev} (step {step}) is intact: "
                        f"move it to {folder} to resume")
            except CheckpointError:
                pass
        return CheckpointError(f"checkpoint {folder} is unusable: {why}{hint}")

    state_path = folder / STATE_NAME
    if not state_path.is_file():
        raise fail(f"{STATE_NAME} is missing")
    try:
        state = json.loads(state_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise fail(f"{STATE_NAME} is not valid JSON ({e})") from None
    manifest = state.get("manifest")
    if not isinstance(manifest, dict) or "step" not in state:
        raise fail(f"{STATE_NAME} has no manifest or step")
    for name, digest in manifest.items():
        path = folder / name
        if not path.is_file():
            raise fail(f"{name} is missing")
        if _sha256(path) != digest:
            raise fail(f"{name} does not match its checksum (truncated or corrupted)")
    return state


def open_checkpoint(out: Path) -> tuple[Path, dict[str, Any]]:
    """(folder, verified state) of the checkpoint a resumed run under ``out`` starts from."""
    folder = find_checkpoint(out)
    return folder, verify_checkpoint(folder)


def find_checkpoint(out: Path) -> Path:
    """``out/checkpoint``, or ``out/checkpoint.prev`` if a crash fell between the two renames."""
    ckpt, prev = Path(out) / CHECKPOINT_DIR, Path(out) / PREVIOUS_CHECKPOINT_DIR
    if ckpt.is_dir():
        return ckpt
    if prev.is_dir():
        logger.warning("%s is missing; resuming from %s", ckpt, prev)
        return prev
    raise FileNotFoundError(f"resume: no checkpoint in {ckpt}")


# ---- the loop ---------------------------------------------------------------------------------
@dataclass
class LoopResult:
    steps: int
    history: list[dict] = field(default_factory=list)
    ema: WeightEMA | None = None
    stopped_early: bool = False


def _to_float(value: Any) -> float:
    return float(value.detach()) if isinstance(value, torch.Tensor) else float(value)


def run_loop(
    model: torch.nn.Module,
    param_groups: list[dict],
    batch_fn: Callable[[int, np.random.Generator], Any],
    loss_fn: Callable[[torch.nn.Module, Any], tuple[torch.Tensor, Mapping[str, Any]]],
    cfg: LoopConfig,
    out: Path | None,
    *,
    write_model: Callable[[Path], None],
    publish: Callable[[WeightEMA | None], None] | None = None,
    checkpoint_state: Mapping[str, Any] | None = None,
    resume: bool = False,
    accelerator=None,
    stop_after: int | None = None,
    max_seconds: float | None = None,
    on_log: Callable[[int, dict, WeightEMA | None, bool], None] | None = None,
    callback: Callable[[int], bool | None] | None = None,
    progress: bool = True,
    desc: str = "train",
    samples_per_step: int | None = None,
    ema: WeightEMA | None = None,
) -> LoopResult:
    """Train ``model`` with AdamW over ``param_groups`` and write checkpoints / the log under ``out``.

    Args:
        batch_fn: ``batch_fn(step, rng)`` -> this rank's batch; ``rng`` and torch are seeded from
            (seed, step, rank) just before, so a resumed run draws exactly the same batches.
        loss_fn: ``loss_fn(wrapped_model, batch)`` -> (scalar loss, metrics of 0-d tensors or floats).
        write_model: writes the model's own files (weights, configs) into a checkpoint folder.
        publish: called once on the main process at the end with the EMA (or None) to write the
            finished folder.
        checkpoint_state: extra JSON saved in every checkpoint's ``state.json`` (e.g. the split).
        resume: load model, optimizer and EMA from ``out/checkpoint`` (the caller has
            already loaded the model weights it needs to rebuild; this loads them again, verified).
        stop_after: stop (with a checkpoint) after this many steps of this call.
        max_seconds: stop (with a checkpoint) once this much wall time has passed.
        on_log: ``on_log(step, record, ema, is_last)`` on log steps of the main process (always on
            the last step of the call); may add entries (e.g. validation metrics) to ``record``.
        callback: ``callback(step)`` after every step on the main process; True stops training.
        samples_per_step: global batch size, for the throughput column of the log.
        ema: the caller's ``WeightEMA`` of ``model`` (so that its callbacks can use it); one is made
            from ``cfg.ema_decay`` if None.
    """
    from accelerate import Accelerator

    acc = accelerator or Accelerator(cpu=not torch.cuda.is_available())
    rank, world = acc.process_index, acc.num_processes
    out = Path(out) if out is not None else None  # None: in memory only, no log file or checkpoints
    if resume and out is None:
        raise ValueError("resume needs an output folder")
    opt = cfg.optim
    optimizer = torch.optim.AdamW(param_groups, lr=opt.lr, betas=opt.betas)
    if ema is None and cfg.ema_decay > 0:
        ema = WeightEMA(model, cfg.ema_decay)
    start_step = 0
    if resume:
        ckpt = find_checkpoint(out)
        state = verify_checkpoint(ckpt)
        start_step = int(state["step"])
        opt_state = torch.load(ckpt / OPTIMIZER_NAME, weights_only=True)
        optimizer.load_state_dict(opt_state["optimizer"])
        if ema is not None:
            if not (ckpt / EMA_NAME).is_file():
                raise CheckpointError(f"{ckpt} has no {EMA_NAME} but this run keeps a weight EMA")
            ema.shadow = {k: v for k, v in load_file(str(ckpt / EMA_NAME)).items() if k in ema.shadow}
            ema.num_updates = int(state.get("ema_updates", start_step))
    ddp_model, optimizer = acc.prepare(model, optimizer)
    model.train()

    log_path = out / LOG_NAME if out is not None else None
    if acc.is_main_process and log_path is not None:
        out.mkdir(parents=True, exist_ok=True)
        if not resume:
            log_path.write_text("")
    end_step = cfg.steps if stop_after is None else min(cfg.steps, start_step + stop_after)
    show = progress and acc.is_main_process
    if cfg.schedule_seconds is not None:  # a time budget: the bar runs over seconds, not steps
        bar = tqdm(total=round(cfg.schedule_seconds), unit="s", desc=desc, disable=not show,
                   dynamic_ncols=True)
    else:
        bar = tqdm(total=cfg.steps, initial=start_step, desc=desc, disable=not show, dynamic_ncols=True)

    def save(step: int) -> None:
        def write(tmp: Path) -> None:
            write_model(tmp)
            torch.save({"optimizer": optimizer.state_dict()}, tmp / OPTIMIZER_NAME)
            if ema is not None:
                save_file({k: v.contiguous() for k, v in ema.shadow.items()}, str(tmp / EMA_NAME))

        state = {"step": step, **(checkpoint_state or {})}
        if ema is not None:
            state["ema_updates"] = ema.num_updates
        write_checkpoint(out, write, state)

    history: list[dict] = []
    sums: dict[str, torch.Tensor] = {}
    n_window, t_window = 0, time.perf_counter()
    t_start = time.perf_counter()
    done, stopped_early, shown = start_step, False, 0.0
    grad_norm = torch.zeros(())
    for step in range(start_step, end_step):
        elapsed = time.perf_counter() - t_start
        frac = schedule_progress(step, elapsed, cfg)
        factor = lr_factor(step, frac, opt.warmup_steps, opt.min_lr_ratio)
        for group in optimizer.param_groups:
            group["lr"] = opt.lr * factor
        torch.manual_seed(cfg.seed * 1_000_003 + step * 7919 + rank)
        rng = np.random.default_rng([cfg.seed, step, rank])
        batch = batch_fn(step, rng)
        loss, metrics = loss_fn(ddp_model, batch)
        optimizer.zero_grad(set_to_none=True)
        acc.backward(loss)
        if opt.grad_clip is not None:
            grad_norm = acc.clip_grad_norm_(ddp_model.parameters(), opt.grad_clip)
        optimizer.step()
        if ema is not None:
            ema.update(model)
        done = step + 1
        for k, v in {"loss": loss, **metrics}.items():  # tensors: no host sync until a log step
            v = v.detach() if isinstance(v, torch.Tensor) else torch.tensor(float(v))
            sums[k] = sums[k] + v if k in sums else v.clone()
        n_window += 1
        elapsed = time.perf_counter() - t_start
        if cfg.schedule_seconds is not None:
            bar.update(min(elapsed, cfg.schedule_seconds) - shown)
            shown = min(elapsed, cfg.schedule_seconds)
            bar.set_postfix(step=done)
        else:
            bar.update(1)
        stop = False
        if cfg.schedule_seconds is not None and elapsed >= cfg.schedule_seconds:
            stop = True
        if max_seconds is not None and elapsed >= max_seconds:
            stop = True
        is_last = stop or done == end_step
        if acc.is_main_process and (done % cfg.log_every == 0 or is_last):
            dt = time.perf_counter() - t_window
            rec = {
                "step": done,
                **{k: float(v) / n_window for k, v in sums.items()},
                "grad_norm": _to_float(grad_norm),
                "lr": optimizer.param_groups[0]["lr"],
                "steps_per_s": n_window / max(dt, 1e-9),
                "elapsed_s": elapsed,
                "time": time.time(),
            }
            if samples_per_step:
                rec["samples_per_s"] = rec["steps_per_s"] * samples_per_step
            if on_log is not None:
                on_log(done, rec, ema, is_last)
                model.train()
            sums, n_window = {}, 0
            bar.set_postfix(loss=f"{rec['loss']:.4f}", step=done)
            history.append(rec)
            if log_path is not None:
                with log_path.open("a") as f:
                    f.write(json.dumps(rec) + "\n")
            t_window = time.perf_counter()
        if acc.is_main_process and callback is not None:
            t_cb = time.perf_counter()
            if callback(done):
                stop = True
            model.train()
            t_window += time.perf_counter() - t_cb  # evaluation time is not training throughput
        if world > 1:  # ranks must agree to stop (clocks and callbacks differ across ranks)
            flag = torch.tensor([float(stop)], device=acc.device)
            stop = bool(acc.reduce(flag, reduction="sum").item() > 0)
        if stop:
            stopped_early = done < cfg.steps
            end_step = done
        if out is not None and (done % cfg.save_every == 0 or done == end_step):
            acc.wait_for_everyone()
            if acc.is_main_process:
                save(done)
        if stop:
            break
    bar.close()
    acc.wait_for_everyone()
    if acc.is_main_process and publish is not None:
        publish(ema)
    model.eval()
    return LoopResult(done, history, ema, stopped_early)
