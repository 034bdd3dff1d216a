"""Train a CATok tokenizer on the package's one training loop (``catok.loop.run_loop``).

``train`` takes episodes (it splits them, fits the normalizer on the training episodes and
validates on held-out ones); ``train_on_chunks`` takes in-memory chunks (the baselines' interface).
Both run AdamW with warm-up + cosine decay, gradient clipping, an optional weight EMA, periodic
validation, JSONL logs, atomic checkpoints and exact resume (every step re-seeds torch and numpy
from (seed, step, rank)), data parallel via Accelerate.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from . import sizing
from ._io import atomic_write_bytes, atomic_write_json
from .config import CATokConfig, TrainConfig
from .data.episodes import ChunkDataset, EpisodeData, EpisodeSplit, split_data
from .evaluate import _fit_mse, validation_metrics
from .lincode import LinearCodeState, fit_linear_code
from .loop import LoopConfig, WeightEMA, open_checkpoint, run_loop
from .model import CATokModel
from .normalize import QuantileNormalizer
from .sizing import SIZING_NAME
from .tokenizer import CATokTokenizer

logger = logging.getLogger(__name__)

MAX_NORMALIZER_ROWS = 2_000_000
BEST_NAME = "best.safetensors"
# Warn when the held-out MSE is this many times the training MSE (and above OVERFIT_MIN_MSE).
OVERFIT_RATIO = 3.0
OVERFIT_MIN_MSE = 1e-3
# Training chunks the linear code (quantizer.kind "linear") is fitted on: evenly spaced over the set.
LINEAR_CODE_CHUNKS = 20_000


@dataclass
class TrainResult:
    tokenizer: CATokTokenizer
    out_dir: Path | None
    steps: int
    history: list[dict]
    split: dict
    best_step: int | None = None
    sizing: dict | None = None  # how K was chosen, with num_tokens="auto" (catok.sizing)


class ArrayChunks:
    """In-memory chunks (N, H, D) behind the ``ChunkDataset`` sampling interface."""

    def __init__(self, chunks: np.ndarray) -> None:
        self.array = np.ascontiguousarray(chunks, dtype=np.float32)

    def __len__(self) -> int:
        return len(self.array)

    def chunks(self, idx: np.ndarray | None = None) -> np.ndarray:
        return self.array if idx is None else self.array[np.asarray(idx, np.int64)]

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        return self.array[rng.integers(0, len(self.array), size=n)]


def param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict]:
    """AdamW groups: weight decay on matrices, none on biases, norms and position/query embeddings."""
    groups: dict[bool, list] = {True: [], False: []}
    for name, p in model.named_parameters():
        groups[p.dim() >= 2 and "pos" not in name and "queries" not in name].append(p)
    return [{"params": ps, "weight_decay": weight_decay if decay else 0.0} for decay, ps in groups.items()]


def fit_normalizer(
    data: EpisodeData, episodes: np.ndarray, seed: int, max_levels: int = 0
) -> QuantileNormalizer:
    """q01/q99 per dim on the training episodes' actions (a random sample of rows if very large),
    and the dims with at most ``max_levels`` distinct values there (``QuantileNormalizer.with_levels``)."""
    starts, ends = data.episode_starts[episodes], data.episode_ends[episodes]
    total = int((ends - starts).sum())
    if total <= MAX_NORMALIZER_ROWS:
        rows = np.concatenate([np.asarray(data.actions[s:e]) for s, e in zip(starts, ends, strict=True)])
    else:
        ds = ChunkDataset(data, episodes, horizon=1)
        rows = ds.sample(np.random.default_rng(seed), MAX_NORMALIZER_ROWS)[:, 0]
    return QuantileNormalizer.fit(rows, max_levels=max_levels)


def _save_tokenizer_files(out: Path, tok: CATokTokenizer) -> None:
    """Make ``out`` itself a tokenizer folder: each file replaced atomically."""
    staging = out / ".tokenizer-staging"
    tok.save_pretrained(staging)
    for f in sorted(staging.iterdir()):
        atomic_write_bytes(out / f.name, f.read_bytes())
        f.unlink()
    staging.rmdir()


def _state_dict(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().clone().contiguous() for k, v in model.state_dict().items()}


def _fit_lincode(train_ds, normalizer: QuantileNormalizer, config: CATokConfig, cfg: TrainConfig,
                 log: bool) -> LinearCodeState:
    """The linear code of evenly spaced training chunks (the same on every rank)."""
    pick = np.linspace(0, len(train_ds) - 1, min(LINEAR_CODE_CHUNKS, len(train_ds))).astype(np.int64)
    chunks = normalizer.normalize(torch.from_numpy(train_ds.chunks(pick)))
    q = config.quantizer
    state = fit_linear_code(chunks, config.num_tokens, q.code_dim, q.codebook_size, normalizer.discrete_dims,
                            cfg.linear_code_margin, coarse_tokens=q.coarse_tokens)
    if log:
        info, rows = state.info, state.component_token_levels
        if state.discrete_dims:
            logger.info("discrete dims %s: token 0 codes their patterns (%d distinct in the training chunks, "
                        "the %d most frequent kept, %.4f of the chunks)", list(state.discrete_dims),
                        info["patterns"], info["patterns_kept"], info["pattern_coverage"])
        bits = [round(math.log2(math.prod(row))) for row in rows]
        logger.info("linear code: %d principal components of %d training chunks (%.4f of their variance); "
                    "%d bits in %d tokens (bits per token %s)", info["components"], len(chunks),
                    info["explained_variance"], sum(bits), len(rows), bits)
    return state


def _run(
    train_ds,
    x_val: torch.Tensor | None,
    normalizer: QuantileNormalizer,
    model_config: CATokConfig,
    cfg: TrainConfig,
    out: Path | None,
    split: dict,
    *,
    resume: bool,
    progress: bool,
    accelerator,
    stop_after: int | None,
    max_seconds: float | None,
    callback: Callable[[int, CATokModel, QuantileNormalizer], bool | None] | None,
    num_rows: int,
    choice: dict | None = None,
) -> TrainResult:
    """The CATok-specific parts around ``run_loop``: batches, loss, validation, best weights, publish."""
    from accelerate import Accelerator

    acc = accelerator or Accelerator(cpu=not torch.cuda.is_available())
    world = acc.num_processes
    if cfg.batch_size % world:
        raise ValueError(f"batch_size {cfg.batch_size} is not divisible by the {world} processes")
    warning = sizing.check_capacity(model_config, num_rows)
    if warning and acc.is_main_process:
        logger.warning(warning)
    if normalizer.constant_dims and acc.is_main_process:
        logger.warning("action dims %s are constant in the training data", normalizer.constant_dims)
    if normalizer.levels and acc.is_main_process:
        logger.info("discrete action dims (decoding snaps them to these raw values): %s",
                    "; ".join(f"{dim}: {list(values)}" for dim, values in normalizer.levels))

    lincode = None
    if resume:
        folder, state = open_checkpoint(out)
        saved = CATokConfig.from_dict(json.loads((folder / "config.json").read_text()))
        if saved != model_config:
            raise ValueError(f"--resume: {folder} was trained with a different model config")
        lincode = CATokModel.for_folder(saved, folder).lincode
    elif model_config.quantizer.kind == "linear":
        lincode = _fit_lincode(train_ds, normalizer, model_config, cfg, acc.is_main_process)
    torch.manual_seed(cfg.seed)
    model = CATokModel(model_config, lincode)
    best: dict = {"step": None, "mse": math.inf, "state": None}
    ckpt_state: dict = {"split": split}
    if resume:
        model.load_state_dict(load_file(str(folder / "model.safetensors")))
        if state.get("best") and (folder / BEST_NAME).is_file():
            best.update(step=state["best"]["step"], mse=state["best"]["mse"],
                        state=load_file(str(folder / BEST_NAME)))
    elif lincode is not None and cfg.keep_best and x_val is not None:
        # The linear start (the model before any step: the decoder's output layer is zero) is a
        # candidate of keep_best, so a decoder that does not beat it on the validation chunks is not
        # kept (docs/training.md, "The published weights").
        start = validation_metrics(model, x_val.to(acc.device))
        best.update(step=0, mse=start["val_mse_steps1"], state=_state_dict(model))
        ckpt_state["best"] = {"step": 0, "mse": best["mse"]}
        if acc.is_main_process:
            logger.info("step 0 (the linear start): val mse %.5f (1 step) VRR@0.02 %.3f",
                        start["val_mse_steps1"], start["val_vrr_steps1"]["0.02"])
    local_batch = cfg.batch_size // world
    x_fit = None
    if x_val is not None:  # as many training chunks as held-out ones, to compare the two errors
        pick = np.linspace(0, len(train_ds) - 1, min(len(x_val), len(train_ds))).astype(np.int64)
        x_fit = normalizer.normalize(torch.from_numpy(train_ds.chunks(pick)))

    def batch_fn(step: int, rng: np.random.Generator) -> torch.Tensor:
        return normalizer.normalize(torch.from_numpy(train_ds.sample(rng, local_batch))).to(acc.device)

    def loss_fn(ddp_model, x1):
        out_loss = ddp_model(x1)
        return out_loss.loss, out_loss.metrics

    def on_log(done: int, rec: dict, ema: WeightEMA | None, is_last: bool) -> None:
        if x_val is None or not (done % cfg.eval_every == 0 or is_last):
            return
        ctx = ema.applied(model) if ema is not None else contextlib.nullcontext(model)
        with ctx:
            rec.update(validation_metrics(model, x_val.to(acc.device)))
            rec["train_mse_steps1"] = _fit_mse(model, x_fit.to(acc.device))
            if cfg.keep_best and rec["val_mse_steps1"] < best["mse"]:
                best.update(step=done, mse=rec["val_mse_steps1"], state=_state_dict(model))
                ckpt_state["best"] = {"step": done, "mse": best["mse"]}
        logger.info(
            "step %d: val mse %.5f (1 step) VRR@0.02 %.3f (1 step) / %.3f (10 steps), %d codes",
            done, rec["val_mse_steps1"], rec["val_vrr_steps1"]["0.02"], rec["val_vrr_steps10"]["0.02"],
            rec["val_codes_used"],
        )
        ratio = rec["val_mse_steps1"] / max(rec["train_mse_steps1"], 1e-12)
        if ratio > OVERFIT_RATIO and rec["val_mse_steps1"] > OVERFIT_MIN_MSE:
            logger.warning(
                "step %d: held-out MSE %.5f is %.1fx the training MSE %.5f: the tokenizer overfits "
                "(fewer steps, a smaller codebook or more data would help)",
                done, rec["val_mse_steps1"], ratio, rec["train_mse_steps1"],
            )

    def write_model(folder: Path) -> None:
        save_file(_state_dict(model), str(folder / "model.safetensors"))
        (folder / "config.json").write_text(json.dumps(model_config.to_dict(), indent=2))
        (folder / "train_config.json").write_text(json.dumps(asdict(cfg), indent=2))
        normalizer.save(folder / "normalizer.json")
        model.save_fitted(folder)
        if choice is not None:  # how K was chosen (catok.sizing), beside the config it sized
            (folder / SIZING_NAME).write_text(json.dumps(choice, indent=2))
        if best["state"] is not None:
            save_file(best["state"], str(folder / BEST_NAME))

    ema = WeightEMA(model, cfg.ema_decay) if cfg.ema_decay > 0 else None

    def user_callback(done: int) -> bool | None:  # sees the weights that would be published
        with ema.applied(model) if ema is not None else contextlib.nullcontext(model):
            return callback(done, model, normalizer) if callback is not None else None

    published: dict = {}

    def publish(ema: WeightEMA | None) -> None:
        final = ema.state_dict(model) if ema is not None else _state_dict(model)
        published["best_step"] = None
        if cfg.keep_best and best["state"] is not None:
            final = best["state"]
            published["best_step"] = best["step"]
        pub = CATokModel(model_config, lincode)
        pub.load_state_dict(final)
        published["model"] = pub.eval()
        if out is not None:
            published_tok = CATokTokenizer(model_config, normalizer, pub)
            published_tok.sizing = choice
            _save_tokenizer_files(out, published_tok)
            atomic_write_json(out / "split.json", split)

    loop_cfg = LoopConfig(
        steps=cfg.steps, optim=cfg.optim, log_every=cfg.log_every, save_every=cfg.save_every, seed=cfg.seed,
        schedule_seconds=cfg.schedule_seconds, ema_decay=cfg.ema_decay,
    )
    result = run_loop(
        model, param_groups(model, cfg.weight_decay), batch_fn, loss_fn, loop_cfg, out,
        write_model=write_model, publish=publish, checkpoint_state=ckpt_state, resume=resume,
        accelerator=acc, stop_after=stop_after, max_seconds=max_seconds,
        on_log=on_log, callback=user_callback if callback is not None else None,
        progress=progress, desc="train", samples_per_step=cfg.batch_size, ema=ema,
    )
    final_model = published.get("model", model.eval())
    tok = CATokTokenizer(model_config, normalizer, final_model)
    tok.sizing = choice
    return TrainResult(tok, out, result.steps, result.history, split, published.get("best_step"), choice)


def _check_split(split: EpisodeSplit, data: EpisodeData) -> EpisodeSplit:
    """``split`` with sorted int64 ids; raises unless it names disjoint, in-range episodes of ``data``
    with some to train on."""
    tr = np.sort(np.asarray(split.train, np.int64).reshape(-1))
    va = np.sort(np.asarray(split.val, np.int64).reshape(-1))
    for name, ids in (("train", tr), ("val", va)):
        if ids.size and (ids.min() < 0 or ids.max() >= data.num_episodes):
            raise ValueError(
                f"split.{name} names episode ids outside 0..{data.num_episodes - 1} of {data.source}: "
                f"{ids.min()}..{ids.max()}"
            )
    if tr.size == 0:
        raise ValueError(f"split.train is empty: there is nothing of {data.source} to train on")
    both = np.intersect1d(tr, va)
    if both.size:
        raise ValueError(f"split: episodes {both[:10].tolist()} are both trained on and held out")
    return EpisodeSplit(tr, va, int(split.seed), float(split.val_fraction), bool(split.by_source))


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
    split: EpisodeSplit | None = None,
    num_tokens: int | str | None = None,
    target_vrr: float | None = None,
    vocab_sizes=None,
) -> TrainResult:
    """Train on ``data`` and write the tokenizer folder to ``out_dir``.

    Args:
        data: episodes; ``model_config.action_dim`` must equal ``data.action_dim``.
        model_config, train_config: architecture and run settings.
        out_dir: receives config.json / model.safetensors / normalizer.json, ``split.json``,
            ``log.jsonl`` and ``checkpoint/`` (everything needed to resume).
        resume: continue from ``out_dir/checkpoint`` exactly where it stopped.
        accelerator: an ``accelerate.Accelerator``; one is created if None (it picks up
            multi-process settings from ``accelerate launch`` / ``torchrun``).
        stop_after: stop (with a checkpoint) after this many steps of the schedule, e.g. to
            simulate an interruption; the schedule still runs to ``train_config.steps``.
        max_seconds: stop (with a checkpoint) once this much wall time has passed.
        callback: called as ``callback(step, model, normalizer)`` after every step on the main
            process (e.g. for time-based evaluation), with the EMA weights swapped in when the run
            keeps an EMA; returning True stops training.
        split: train on ``split.train`` and hold out ``split.val`` instead of the seeded split
            ``split_data(data, val_fraction, seed)`` (e.g. to add training episodes while keeping a
            fixed held-out set). On resume the stored split is used and must equal this one.
        num_tokens: K instead of ``model_config.num_tokens``; ``"auto"`` chooses it on the
            validation episodes (``catok.sizing``: the smallest K whose linear start reaches
            ``target_vrr``, by default FAST's VRR@0.02 and VRR@0.05 on the same chunks). On resume
            the checkpoint's K is kept.
        vocab_sizes: with ``num_tokens="auto"``, codebook sizes to choose the vocabulary from as K
            is chosen (``catok.sizing.VOCAB_SIZES``, ``--codebook-size auto``); None keeps
            ``model_config``'s.
    """
    cfg = train_config
    if model_config.action_dim != data.action_dim:
        raise ValueError(
            f"the model config has action_dim={model_config.action_dim} but {data.source} has "
            f"{data.action_dim}-D actions"
        )
    out = Path(out_dir)
    given_split = split
    if given_split is not None:
        given_split = _check_split(given_split, data)
    if resume:
        folder, state = open_checkpoint(out)
        split = state["split"]
        train_eps, val_eps = np.asarray(split["train"], np.int64), np.asarray(split["val"], np.int64)
        if given_split is not None and not (
            np.array_equal(given_split.train, train_eps) and np.array_equal(given_split.val, val_eps)
        ):
            raise ValueError(f"{out}: the checkpoint was trained on another episode split than the one given")
        normalizer = QuantileNormalizer.load(folder / "normalizer.json")
    else:
        episode_split = split_data(data, cfg.val_fraction, cfg.seed) if given_split is None else given_split
        train_eps, val_eps = episode_split.train, episode_split.val
        split = episode_split.to_dict()
        transform = data.extra.get("action_transform")  # catok.action_transform: dims, relative, mode
        if transform is None:
            normalizer = fit_normalizer(data, train_eps, cfg.seed, cfg.discrete_levels)
        else:
            normalizer = transform.fit_normalizer(
                data, train_eps, cfg.seed, cfg.discrete_levels, model_config.horizon
            )
    train_ds = ChunkDataset(data, train_eps, model_config.horizon, cfg.stride)
    val_ds = ChunkDataset(data, val_eps, model_config.horizon, cfg.stride) if len(val_eps) else None
    if len(train_ds) == 0:
        raise ValueError(f"{data.source}: no training chunks")
    logger.info(
        "split (seed %d): %d train episodes (%d chunks), %d val episodes (%d chunks)",
        cfg.seed, len(train_eps), len(train_ds), len(val_eps), len(val_ds) if val_ds else 0,
    )
    if data.source_names:
        per_source = np.bincount(data.episode_source[val_eps], minlength=len(data.source_names)).tolist()
        logger.info("val episodes per source: %s", dict(zip(data.source_names, per_source, strict=True)))
    model_config, choice = sizing.resolve_num_tokens(model_config, num_tokens, target_vrr, out, resume,
                                                     train_ds, val_ds, normalizer, cfg.linear_code_margin,
                                                     vocab_sizes)
    x_val = None
    if val_ds is not None:
        pick = np.linspace(0, len(val_ds) - 1, min(cfg.eval_max_chunks, len(val_ds))).astype(np.int64)
        x_val = normalizer.normalize(torch.from_numpy(val_ds.chunks(pick)))
    num_rows = int((data.episode_ends[train_eps] - data.episode_starts[train_eps]).sum())
    return _run(
        train_ds, x_val, normalizer, model_config, cfg, out, split, resume=resume, progress=progress,
        accelerator=accelerator, stop_after=stop_after, max_seconds=max_seconds, callback=callback,
        num_rows=num_rows, choice=choice,
    )


def train_on_chunks(
    train_chunks: np.ndarray,
    model_config: CATokConfig,
    train_config: TrainConfig,
    *,
    normalizer: QuantileNormalizer,
    val_chunks: np.ndarray | None = None,
    out_dir: str | Path | None = None,
    progress: bool = False,
    accelerator=None,
    max_seconds: float | None = None,
    num_tokens: int | str | None = None,
    target_vrr: float | None = None,
) -> TrainResult:
    """Train on in-memory raw chunks (N, H, D) with a normalizer already fitted on them.

    No episode split is made: ``val_chunks`` (raw units), if given, are the held-out chunks used for
    validation and ``keep_best``. Without ``out_dir`` nothing is written to disk. ``num_tokens``:
    K instead of the config's; ``"auto"`` chooses it (``catok.sizing``) on the last
    ``train_config.val_fraction`` of ``train_chunks`` (consecutive chunks, most of them from other
    episodes than the rest), never on ``val_chunks``; training then uses every chunk.
    """
    chunks = np.asarray(train_chunks, np.float32)
    if chunks.ndim != 3 or chunks.shape[1:] != (model_config.horizon, model_config.action_dim):
        raise ValueError(
            f"train_chunks must be (N, {model_config.horizon}, {model_config.action_dim}), got {chunks.shape}"
        )
    if train_config.discrete_levels and not normalizer.levels:
        rows = chunks.reshape(-1, chunks.shape[-1])  # (N*H, D)
        normalizer = normalizer.with_levels(rows, train_config.discrete_levels)
    x_val = None
    if val_chunks is not None and len(val_chunks):
        v = np.asarray(val_chunks, np.float32)
        pick = np.linspace(0, len(v) - 1, min(train_config.eval_max_chunks, len(v))).astype(np.int64)
        x_val = normalizer.normalize(torch.from_numpy(v[pick]))
    choice = None
    if sizing.parse_num_tokens(num_tokens) == "auto":
        model_config, choice = sizing.size_on_chunks(model_config, chunks, normalizer,
                                                     margin=train_config.linear_code_margin,
                                                     target_vrr=target_vrr)
    elif num_tokens is not None:
        model_config = model_config.with_num_tokens(sizing.parse_num_tokens(num_tokens))
    split = {"train": "<in-memory chunks>", "num_train_chunks": len(chunks),
             "num_val_chunks": 0 if val_chunks is None else len(val_chunks)}
    # The capacity rule counts rows: N chunks a step apart span about N rows.
    return _run(
        ArrayChunks(chunks), x_val, normalizer, model_config, train_config,
        Path(out_dir) if out_dir is not None else None, split, resume=False, progress=progress,
        accelerator=accelerator, stop_after=None, max_seconds=max_seconds, callback=None,
        num_rows=len(chunks), choice=choice,
    )
