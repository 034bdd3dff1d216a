"""Train a VLA policy: teacher-forced cross-entropy on the action tokens, frozen action tokenizer.

The labels are precomputed once (``build_training_set``: every chunk of the training episodes,
stride 1, encoded under ``torch.no_grad`` by the frozen tokenizer), so no gradient can reach the
tokenizer and its parameters are never in the optimizer. AdamW with warm-up + cosine decay,
gradient clipping, JSONL logs, atomic checkpoints (``checkpoint/`` is itself a policy folder plus
``optimizer.pt`` and ``state.json``), exact resume (every step re-seeds its batch from
(seed, step, rank)), data parallel via Accelerate: the package's one loop, ``catok.loop``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..config import OptimConfig
from ..data.episodes import ChunkDataset, EpisodeData
from ..loop import CHECKPOINT_DIR, LoopConfig, open_checkpoint, run_loop
from .model import CONFIG_NAME, VLAPolicy

logger = logging.getLogger(__name__)

__all__ = ["CHECKPOINT_DIR", "PolicyTrainConfig", "build_training_set", "train_policy"]


@dataclass(frozen=True)
class PolicyTrainConfig(OptimConfig):
    """Settings of a policy training run (not saved with the policy's architecture); the optimizer's
    are ``OptimConfig``'s, with the policy's defaults."""

    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup_steps: int = 100
    min_lr_ratio: float = 0.1
    grad_clip: float = 1.0
    betas: tuple[float, float] = (0.9, 0.95)
    steps: int = 2000
    batch_size: int = 64
    seed: int = 0
    log_every: int = 50
    save_every: int = 500

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("steps", "batch_size", "log_every", "save_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                raise ValueError(f"PolicyTrainConfig.{name} must be a positive int, got {v!r}")

    def replace(self, **changes) -> PolicyTrainConfig:
        return dataclasses.replace(self, **changes)


@dataclass
class TrainingSet:
    """Precomputed training samples: N chunks, their states, instructions and LM target ids.

    Attributes:
        instructions: (N,) instruction of every chunk.
        states: (N, S) float32 observation at the chunk's first step.
        targets: (N, T) int64 LM ids of the suffix (action ids [+ EOS], PAD after).
        lengths: (N,) non-PAD targets per row.
        images: vision policies only: the data's (steps, h, w, 3) uint8 images (not copied).
        image_rows: (N,) row of ``images`` at each chunk's first step.
    """

    instructions: np.ndarray
    states: np.ndarray
    targets: torch.Tensor
    lengths: np.ndarray
    images: Any | None = None
    image_rows: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.states)


def episode_instructions(data: EpisodeData) -> np.ndarray:
    """(E,) instruction per episode: ``data.instructions`` or the task descriptions of ``task_names``."""
    if data.instructions is not None:
        return np.asarray(data.instructions).astype(str)
    if data.task_names is not None:
        from ..data.metaworld import TASK_DESCRIPTIONS

        return np.asarray([TASK_DESCRIPTIONS.get(str(t), str(t)) for t in data.task_names])
    raise ValueError(f"{data.source} has neither instructions nor task names; a policy needs one per episode")


def training_chunks(data: EpisodeData, horizon: int, episodes: np.ndarray | None = None) -> ChunkDataset:
    """Every chunk (stride 1) of the chosen episodes, padded at episode ends by the last action."""
    return ChunkDataset(data, episodes, horizon, stride=1)


def build_training_set(
    policy: VLAPolicy, data: EpisodeData, episodes: np.ndarray | None = None, batch: int = 4096
) -> TrainingSet:
    """Encode every training chunk once with the frozen tokenizer (no_grad) into LM target ids."""
    if data.observations is None:
        raise ValueError(f"{data.source} has no observations; the policy is state-conditioned")
    c = policy.config
    if data.action_dim != c.action_dim:
        raise ValueError(f"{data.source} has {data.action_dim}-D actions, the policy expects {c.action_dim}")
    ds = training_chunks(data, c.horizon, episodes)
    ep, start = ds.locate(np.arange(len(ds)))
    states = np.asarray(data.observations[start], np.float32)  # (N, S)
    if states.shape[1] != c.state_dim:
        raise ValueError(
            f"{data.source} has {states.shape[1]}-D observations, the policy expects {c.state_dim}"
        )
    instructions = episode_instructions(data)[ep]
    images = None
    if c.vision is not None:
        if data.images is None:
            raise ValueError(
                f"{data.source} has no images but the policy has a vision tower; record them with "
                f"`catok data metaworld --image-size {c.vision['render_size']}`"
            )
        got = tuple(data.images.shape[1:3])
        want = (c.vision["render_size"],) * 2
        if got != want:
            raise ValueError(f"{data.source} has {got} images, the policy expects {want} (its render_size)")
        images = data.images
    targets = []
    with torch.no_grad():
        for lo in range(0, len(ds), batch):
            chunks = ds.chunks(np.arange(lo, min(lo + batch, len(ds))))
            targets.append(policy.to_lm_ids(policy.action_tokenizer.encode(chunks)))
    tgt = torch.cat(targets)  # (N, T)
    lengths = (tgt != c.pad_id).sum(1).numpy()
    return TrainingSet(instructions, states, tgt, lengths, images, start if images is not None else None)


def _param_groups(policy: VLAPolicy, weight_decay: float) -> list[dict]:
    decay, no_decay = [], []
    for p in policy.trainable_parameters():
        (decay if p.dim() >= 2 else no_decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def sample_batch(policy: VLAPolicy, train_set: TrainingSet, rng: np.random.Generator, n: int):
    """(text ids (n, Lt), states (n, S), targets (n, T_batch), images (n, h, w, 3) uint8 or None),
    with trailing all-PAD target columns trimmed."""
    idx = rng.integers(0, len(train_set), n)
    t = int(train_set.lengths[idx].max())
    text = policy.encode_instructions(train_set.instructions[idx].tolist())
    images = None
    if train_set.images is not None:
        images = torch.from_numpy(np.asarray(train_set.images[train_set.image_rows[idx]]))
    return text, torch.from_numpy(train_set.states[idx]), train_set.targets[idx, :t], images


@dataclass
class PolicyTrainResult:
    policy: VLAPolicy
    out_dir: Path
    steps: int
    history: list[dict]


def publish_policy(policy: VLAPolicy, out: Path) -> None:
    """Make ``out`` itself a policy folder (each file or sub-folder replaced atomically)."""
    staging = out / ".policy-staging"
    policy.save_pretrained(staging)
    for entry in staging.iterdir():
        target = out / entry.name
        if entry.is_dir() and target.exists():
            old = out / f".{entry.name}.old-{os.getpid()}"
            os.replace(target, old)
            os.replace(entry, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(entry, target)
    staging.rmdir()


def train_policy(
    policy: VLAPolicy,
    train_set: TrainingSet,
    cfg: PolicyTrainConfig,
    out_dir: str | Path,
    *,
    resume: bool = False,
    stop_after: int | None = None,
    progress: bool = True,
    accelerator=None,
    callback: Callable[[int, VLAPolicy], bool | None] | None = None,
    save_at: Sequence[int] = (),
) -> PolicyTrainResult:
    """Train ``policy`` in place and write the policy folder to ``out_dir``.

    Args:
        policy: a built (``VLAPolicy.build``) or loaded policy; its action tokenizer stays frozen.
        train_set: from ``build_training_set``.
        out_dir: receives the policy files, ``log.jsonl`` and ``checkpoint/``.
        resume: continue exactly from ``out_dir/checkpoint``.
        stop_after: stop (with a checkpoint) after this many steps, e.g. to simulate an interruption.
        callback: ``callback(step, policy)`` after every step on the main process (e.g. closed-loop
            evaluation at chosen steps); returning True stops training.
        save_at: steps at which a snapshot policy folder ``out_dir/step_<n>`` is also written.
    """
    from accelerate import Accelerator
    from safetensors.torch import load_model

    acc = accelerator or Accelerator(cpu=not torch.cuda.is_available())
    world = acc.num_processes
    if cfg.batch_size % world:
        raise ValueError(f"batch_size {cfg.batch_size} is not divisible by the {world} processes")
    out = Path(out_dir)
    model = policy.model
    if resume:
        folder, _ = open_checkpoint(out)
        saved = json.loads((folder / CONFIG_NAME).read_text())
        if saved != policy.config.to_dict():
            raise ValueError(f"resume: {folder} holds a policy with a different config")
        load_model(model, str(folder / "model.safetensors"), strict=True)
    suffix = policy.suffix_ids.to(acc.device)
    local = cfg.batch_size // world

    def batch_fn(step: int, rng: np.random.Generator):
        text, states, targets, images = sample_batch(policy, train_set, rng, local)
        return (text.to(acc.device), states.to(acc.device), targets.to(acc.device),
                images.to(acc.device) if images is not None else None)

    def loss_fn(ddp_model, batch):
        text, states, targets, images = batch
        return ddp_model(text, states, suffix, targets, images), {}

    def step_callback(done: int) -> bool | None:
        if done in save_at:
            policy.save_pretrained(out / f"step_{done}")
        return callback(done, policy) if callback is not None else None

    loop_cfg = LoopConfig(
        steps=cfg.steps, optim=cfg.optim, log_every=cfg.log_every, save_every=cfg.save_every, seed=cfg.seed,
    )
    result = run_loop(
        model, _param_groups(policy, cfg.weight_decay), batch_fn, loss_fn, loop_cfg, out,
        write_model=policy.write_files, publish=lambda ema: publish_policy(policy, out),
        checkpoint_state={"train_config": dataclasses.asdict(cfg)}, resume=resume, accelerator=acc,
        stop_after=stop_after,
        callback=step_callback if (callback is not None or save_at) else None, progress=progress,
        desc="policy", samples_per_step=cfg.batch_size,
    )
    return PolicyTrainResult(policy, out, result.steps, result.history)
