"""Train a CATok tokenizer: AdamW with warm-up + cosine decay, gradient clipping, periodic validation
on held-out episodes, JSONL logs, atomic checkpoints, exact resume, data parallel via Accelerate.

Every step re-seeds torch and numpy from (seed, step, rank), so a resumed run draws exactly the
batches, flow times, noise and dead-code restarts the uninterrupted run would have drawn.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tqdm.auto import tqdm

from . import metrics
from ._io import atomic_write_bytes, atomic_write_dir, atomic_write_json
from .config import CATokConfig, TrainConfig
from .data.episodes import ChunkDataset, EpisodeData, split_episodes
from .model import CATokModel
from .normalize import QuantileNormalizer
from .tokenizer import CATokTokenizer

logger = logging.getLogger(__name__)

CHECKPOINT_DIR = "checkpoint"
LOG_NAME = "log.jsonl"
MAX_NORMALIZER_ROWS = 2_000_000


@dataclass
class TrainResult:
    tokenizer: CATokTokenizer
    out_dir: Path
    steps: int
    history: list[dict]
    split: dict


def lr_lambda(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up to 1, then cosine decay to ``min_lr_ratio`` at ``cfg.steps``."""
    if step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    progress = min((step - cfg.warmup_steps) / max(cfg.steps - cfg.warmup_steps, 1), 1.0)
    return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


def open_run(
    acc, out: Path, *, resume: bool, start_step: int, steps: int, stop_after: int | None, desc: str,
    progress: bool,
) -> tuple[Path, int, tqdm]:
    """The shared start of a training loop: ``out/log.jsonl`` (emptied unless resuming, main process
    only), the last step of this call and a tqdm bar over the steps -> (log path, end step, bar)."""
    log_path = out / LOG_NAME
    if acc.is_main_process:
        out.mkdir(parents=True, exist_ok=True)
        if not resume:
            log_path.write_text("")
    end_step = steps if stop_after is None else min(steps, start_step + stop_after)
    bar = tqdm(
        range(start_step, end_step),
        initial=start_step,
        total=steps,
        desc=desc,
        disable=not (progress and acc.is_main_process),
        dynamic_ncols=True,
    )
    return log_path, end_step, bar


def _param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict]:
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        (decay if p.dim() >= 2 and "pos" not in name and "queries" not in name else no_decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def fit_normalizer(data: EpisodeData, episodes: np.ndarray, seed: int) -> QuantileNormalizer:
    """q01/q99 per dim on the training episodes' actions (a random sample of rows if very large)."""
    starts, ends = data.episode_starts[episodes], data.episode_ends[episodes]
    total = int((ends - starts).sum())
    if total <= MAX_NORMALIZER_ROWS:
        rows = np.concatenate([np.asarray(data.actions[s:e]) for s, e in zip(starts, ends, strict=True)])
    else:
        ds = ChunkDataset(data, episodes, horizon=1)
        rows = ds.sample(np.random.default_rng(seed), MAX_NORMALIZER_ROWS)[:, 0]
    return QuantileNormalizer.fit(rows)


def validation_metrics(
    model: CATokModel, x_val: torch.Tensor, decode_steps: tuple[int, ...] = (1, 10)
) -> dict:
    """Held-out loss (fixed seed), MSE/VRR (normalized units) and codebook usage."""
    model.eval()
    with torch.no_grad():
        state = torch.get_rng_state()
        torch.manual_seed(12345)
        val_loss = float(model.loss(x_val).loss)
        torch.set_rng_state(state)
        ids = model.encode(x_val)
        out: dict = {
            "val_loss": val_loss,
            **{
                f"val_{k}": v for k, v in metrics.codebook_stats(ids.numpy(), model.config.vocab_size).items()
            },
        }
        for steps in decode_steps:
            rec = metrics.reconstruction_metrics(model.decode(ids, steps).numpy(), x_val.numpy())
            out[f"val_mse_steps{steps}"] = rec["mse"]
            out[f"val_vrr_steps{steps}"] = rec["vrr"]
        out["live_codes"] = int(
            (model.quantizer.ema_count >= model.config.quantizer.dead_code_threshold).sum()
        )
    model.train()
    return out


def _save_checkpoint(
    out: Path,
    step: int,
    model: CATokModel,
    optimizer,
    scheduler,
    normalizer: QuantileNormalizer,
    model_cfg: CATokConfig,
    train_cfg: TrainConfig,
    split: dict,
) -> None:
    def write(tmp: Path) -> None:
        save_file(
            {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()},
            str(tmp / "model.safetensors"),
        )
        torch.save(
            {"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict()}, tmp / "optimizer.pt"
        )
        (tmp / "config.json").write_text(json.dumps(model_cfg.to_dict(), indent=2))
        (tmp / "train_config.json").write_text(json.dumps(dataclasses.asdict(train_cfg), indent=2))
        normalizer.save(tmp / "normalizer.json")
        (tmp / "state.json").write_text(json.dumps({"step": step, "split": split}))

    atomic_write_dir(out / CHECKPOINT_DIR, write)


def _save_tokenizer_files(out: Path, tok: CATokTokenizer) -> None:
    """Make ``out`` itself a tokenizer folder: each file replaced atomically."""
    staging = out / ".tokenizer-staging"
    tok.save_pretrained(staging)
    for name in ("config.json", "model.safetensors", "normalizer.json"):
        atomic_write_bytes(out / name, (staging / name).read_bytes())
    for f in staging.iterdir():
        f.unlink()
    staging.rmdir()


def train(
    data: EpisodeData,
    model_config: CATokConfig,
    train_config: TrainConfig,
    out_dir: str | Path,
    resume: bool = False,
    progress: bool = True,
    accelerator=None,
    stop_after: int | None = None,
    max_seconds: float | None = None,
    callback: Callable[[int, CATokModel, QuantileNormalizer], bool | None] | None = None,
) -> TrainResult:
    """Train on ``data`` and write the tokenizer folder to ``out_dir``.

    Args:
        data: episodes; ``model_config.action_dim`` must equal ``data.action_dim``.
        model_config, train_config: architecture and run settings.
        out_dir: receives config.json / model.safetensors / normalizer.json, ``log.jsonl`` and
            ``checkpoint/`` (everything needed to resume).
        resume: continue from ``out_dir/checkpoint`` exactly where it stopped.
        accelerator: an ``accelerate.Accelerator``; one is created if None (it picks up
            multi-process settings from ``accelerate launch`` / ``torchrun``).
        stop_after: stop (with a checkpoint) after this many steps of the schedule, e.g. to
            simulate an interruption; the schedule still runs to ``train_config.steps``.
        max_seconds: stop (with a checkpoint) once this much wall time has passed.
        callback: called as ``callback(step, model, normalizer)`` after every step on the main
            process (e.g. for time-based evaluation); returning True stops training.
    """
    from accelerate import Accelerator

    cfg = train_config
    if model_config.action_dim != data.action_dim:
        raise ValueError(
            f"the model config has action_dim={model_config.action_dim} but {data.source} has "
            f"{data.action_dim}-D actions"
        )
    acc = accelerator or Accelerator(cpu=not torch.cuda.is_available())
    rank, world = acc.process_index, acc.num_processes
    if cfg.batch_size % world:
        raise ValueError(f"batch_size {cfg.batch_size} is not divisible by the {world} processes")
    out = Path(out_dir)
    ckpt = out / CHECKPOINT_DIR
    start_step = 0
    if resume:
        if not (ckpt / "state.json").is_file():
            raise FileNotFoundError(f"--resume: no checkpoint in {ckpt}")
        saved = CATokConfig.from_dict(json.loads((ckpt / "config.json").read_text()))
        if saved != model_config:
            raise ValueError(f"--resume: {ckpt} was trained with a different model config")
        state = json.loads((ckpt / "state.json").read_text())
        start_step, split = state["step"], state["split"]
        train_eps, val_eps = np.asarray(split["train"], np.int64), np.asarray(split["val"], np.int64)
        normalizer = QuantileNormalizer.load(ckpt / "normalizer.json")
    else:
        train_eps, val_eps = split_episodes(
            data.num_episodes, cfg.val_fraction, cfg.seed, groups=data.episode_source
        )
        split = {"train": train_eps.tolist(), "val": val_eps.tolist(), "seed": cfg.seed}
        normalizer = fit_normalizer(data, train_eps, cfg.seed)
    if normalizer.constant_dims and acc.is_main_process:
        logger.warning("action dims %s are constant in the training data", normalizer.constant_dims)
    train_ds = ChunkDataset(data, train_eps, model_config.horizon, cfg.stride)
    val_ds = ChunkDataset(data, val_eps, model_config.horizon, cfg.stride) if len(val_eps) else None
    if len(train_ds) == 0:
        raise ValueError(f"{data.source}: no training chunks")
    if acc.is_main_process:
        logger.info(
            "split (seed %d): %d train episodes (%d chunks), %d val episodes (%d chunks)",
            cfg.seed,
            len(train_eps),
            len(train_ds),
            len(val_eps),
            len(val_ds) if val_ds else 0,
        )
        if data.source_names:
            per_source = np.bincount(data.episode_source[val_eps], minlength=len(data.source_names)).tolist()
            logger.info("val episodes per source: %s", dict(zip(data.source_names, per_source, strict=True)))
    x_val = None
    if val_ds is not None:
        pick = np.linspace(0, len(val_ds) - 1, min(cfg.eval_max_chunks, len(val_ds))).astype(np.int64)
        x_val = normalizer.normalize(torch.from_numpy(val_ds.chunks(pick)))

    torch.manual_seed(cfg.seed)
    model = CATokModel(model_config)
    optimizer = torch.optim.AdamW(_param_groups(model, cfg.weight_decay), lr=cfg.lr, betas=cfg.betas)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_lambda(s, cfg))
    if resume:
        model.load_state_dict(load_file(str(ckpt / "model.safetensors")))
        opt_state = torch.load(ckpt / "optimizer.pt", weights_only=False)
        optimizer.load_state_dict(opt_state["optimizer"])
        scheduler.load_state_dict(opt_state["scheduler"])
    ddp_model, optimizer = acc.prepare(model, optimizer)
    model.train()

    history: list[dict] = []
    log_path, end_step, bar = open_run(
        acc, out, resume=resume, start_step=start_step, steps=cfg.steps, stop_after=stop_after,
        desc="train", progress=progress,
    )
    local_batch = cfg.batch_size // world
    t_last, n_last = time.perf_counter(), 0
    t_start = time.perf_counter()
    step = start_step
    stop = False
    for step in bar:
        torch.manual_seed(cfg.seed * 1_000_003 + step * 7919 + rank)
        rng = np.random.default_rng([cfg.seed, step, rank])
        x1 = normalizer.normalize(torch.from_numpy(train_ds.sample(rng, local_batch))).to(acc.device)
        out_loss = ddp_model(x1)
        optimizer.zero_grad(set_to_none=True)
        acc.backward(out_loss.loss)
        grad_norm = acc.clip_grad_norm_(ddp_model.parameters(), cfg.grad_clip)
        optimizer.step()
        scheduler.step()
        if cfg.schedule_seconds:  # time-based schedule: progress = elapsed / schedule_seconds
            frac = min((time.perf_counter() - t_start) / cfg.schedule_seconds, 1.0)
            cosine = cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * frac))
            factor = min((step + 1) / cfg.warmup_steps, cosine) if step < cfg.warmup_steps else cosine
            for group in optimizer.param_groups:
                group["lr"] = cfg.lr * factor
            if frac >= 1:
                stop = True
        n_last += cfg.batch_size
        done = step + 1
        if acc.is_main_process and (done % cfg.log_every == 0 or done == end_step):
            dt = time.perf_counter() - t_last
            rec = {
                "step": done,
                **out_loss.metrics,
                "grad_norm": float(grad_norm),
                "lr": optimizer.param_groups[0]["lr"],
                "chunks_per_s": n_last / max(dt, 1e-9),
                "time": time.time(),
            }
            t_last, n_last = time.perf_counter(), 0
            bar.set_postfix(
                loss=f"{rec['loss']:.4f}",
                codes=int(rec["batch_codes_used"]),
                cps=f"{rec['chunks_per_s']:.0f}",
            )
            if x_val is not None and (done % cfg.eval_every == 0 or done == cfg.steps):
                rec.update(validation_metrics(model, x_val))
                logger.info(
                    "step %d: val mse %.5f (1 step) VRR@0.02 %.3f (1 step) / %.3f (10 steps), %d codes",
                    done,
                    rec["val_mse_steps1"],
                    rec["val_vrr_steps1"]["0.02"],
                    rec["val_vrr_steps10"]["0.02"],
                    rec["val_codes_used"],
                )
            history.append(rec)
            with log_path.open("a") as f:
                f.write(json.dumps(rec) + "\n")
        if acc.is_main_process and callback is not None and callback(done, model, normalizer):
            stop = True
        if max_seconds is not None and time.perf_counter() - t_start >= max_seconds:
            stop = True
        if world > 1 and (max_seconds is not None or callback is not None):  # ranks must agree to stop
            flag = torch.tensor([float(stop)], device=acc.device)
            stop = bool(acc.reduce(flag, reduction="sum").item() > 0)
        if stop:
            end_step = done
        if done % cfg.save_every == 0 or done == end_step:
            acc.wait_for_everyone()
            if acc.is_main_process:
                _save_checkpoint(out, done, model, optimizer, scheduler, normalizer, model_config, cfg, split)
        if stop:
            break
    bar.close()
    tok = CATokTokenizer(model_config, normalizer, model)
    acc.wait_for_everyone()
    if acc.is_main_process:
        _save_tokenizer_files(out, tok)
        atomic_write_json(out / "split.json", split)
    model.eval()
    return TrainResult(tok, out, end_step, history, split)
