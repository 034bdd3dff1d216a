"""``CATokProcessor.fit``: train a CATok processor from a list or array of action chunks, as FAST's
processor is trained (``AutoProcessor.from_pretrained(name).fit(chunks, time_horizon=, action_dim=)``).

A thin layer over ``catok.train.train_on_chunks`` with what ``catok train`` does by default: the
``small-lin`` preset with K chosen from the data (``catok.sizing``; an explicit ``preset`` or
``num_tokens`` overrides it). A seeded ``val_fraction`` of the chunks (the preset's, 10%) is held out
for choosing K, validation, best-step publishing and the model card's metrics; the normalizer
(q01/q99 per dim) is fitted on the rest. The chunks are raw units; FAST's ``scale`` has no meaning
here and is ignored; FAST's ``vocab_size`` is |C|, the ids per token.
"""

from __future__ import annotations

import dataclasses
import logging
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)


def _as_chunks(action_data: Any, time_horizon: int, action_dim: int) -> np.ndarray:
    """A list of (H, D) chunks or an (N, H, D) array -> float32 (N, H, D), checked."""
    try:
        items = action_data if isinstance(action_data, np.ndarray) else [np.asarray(a) for a in action_data]
        chunks = np.asarray(np.stack(items) if isinstance(items, list) else items, dtype=np.float32)
    except (ValueError, TypeError) as e:
        raise ValueError(f"action_data must be chunks of shape ({time_horizon}, {action_dim}): {e}") from e
    if chunks.ndim != 3 or chunks.shape[1:] != (time_horizon, action_dim):
        raise ValueError(f"action_data must be N chunks of shape (time_horizon={time_horizon}, "
                         f"action_dim={action_dim}), got an array of shape {chunks.shape}")
    if len(chunks) < 10:
        raise ValueError(f"action_data has {len(chunks)} chunks; training needs at least 10")
    if not np.isfinite(chunks).all():
        bad = int(np.flatnonzero(~np.isfinite(chunks).all(axis=(1, 2)))[0])
        raise ValueError(f"action_data: chunk {bad} holds NaN or inf")
    return chunks


def fit_processor(
    cls: type,
    action_data: Any,
    *,
    time_horizon: int,
    action_dim: int,
    preset: str | None = None,
    num_tokens: int | str | None = None,
    target_vrr: float | None = None,
    vocab_size: int | None = None,
    steps: int | None = None,
    budget_minutes: float | None = None,
    seed: int | None = None,
    out_dir: str | Path | None = None,
    progress: bool = True,
    scale: float | None = None,
    **processor_options: Any,
) -> Any:
    """Train a processor of class ``cls`` on ``action_data`` (see ``CATokProcessor.fit``)."""
    from .evaluate import evaluate_tokenizer
    from .normalize import QuantileNormalizer
    from .presets import get_preset
    from .sizing import DEFAULT_PRESET, VOCAB_SIZES, parse_num_tokens, size_config
    from .train import train_on_chunks

    chunks = _as_chunks(action_data, time_horizon, action_dim)
    if scale is not None:
        logger.info("fit: scale=%s is FAST's DCT scale; CATok has none and ignores it", scale)
    num_tokens = parse_num_tokens(num_tokens)
    if preset is None and num_tokens is None:  # the default: K chosen from the data
        num_tokens = "auto"
    p = get_preset(preset or DEFAULT_PRESET)
    model_cfg = p.model.replace(horizon=int(time_horizon), action_dim=int(action_dim))
    if isinstance(num_tokens, int):  # None: the preset's K
        model_cfg = model_cfg.with_num_tokens(num_tokens)
    if vocab_size is not None:  # None: the preset's codebook size
        quantizer = dataclasses.replace(model_cfg.quantizer, codebook_size=int(vocab_size))
        model_cfg = model_cfg.replace(quantizer=quantizer)
    train_cfg = p.train if seed is None else p.train.replace(seed=seed)
    if steps is not None:
        train_cfg = train_cfg.replace(steps=steps, eval_every=min(train_cfg.eval_every, steps),
                                      save_every=min(train_cfg.save_every, steps))
    rng = np.random.default_rng(train_cfg.seed)
    order = rng.permutation(len(chunks))
    n_val = int(round(train_cfg.val_fraction * len(chunks)))
    val, tr = chunks[order[:n_val]], chunks[order[n_val:]]
    normalizer = QuantileNormalizer.fit(tr.reshape(-1, action_dim))
    if train_cfg.discrete_levels:  # the discrete dims (a gripper's commands), as train_on_chunks finds them
        normalizer = normalizer.with_levels(tr.reshape(-1, action_dim), train_cfg.discrete_levels)
    choice = None
    if num_tokens == "auto":
        # The default chooses the vocabulary with K unless vocab_size is given.
        model_cfg, choice = size_config(model_cfg, tr, val, normalizer, margin=train_cfg.linear_code_margin,
                                        target_vrr=target_vrr,
                                        vocab_sizes=VOCAB_SIZES if vocab_size is None and preset is None else None)
        logger.info("fit: K=%d chosen from the data", choice["num_tokens"])
    out = Path(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix="catok-fit-"))
    result = train_on_chunks(
        tr, model_cfg, train_cfg, normalizer=normalizer, val_chunks=val if n_val else None, out_dir=out,
        progress=progress, max_seconds=None if budget_minutes is None else 60.0 * float(budget_minutes),
    )
    result.tokenizer.sizing = choice
    metrics = None
    if n_val:
        metrics = evaluate_tokenizer(result.tokenizer, val, measure_speed=False)
        metrics["data"] = f"{n_val} held-out chunks of the {len(chunks)} given to fit"
    command = (f"CATokProcessor.fit(<{len(chunks)} chunks>, time_horizon={time_horizon}, "
               f"action_dim={action_dim}, preset={p.name!r}, num_tokens={result.tokenizer.num_tokens}"
               + (" (chosen from the data)" if choice else "") + f", steps={result.steps})")
    return cls(result.tokenizer, training_data=f"{len(chunks)} chunks given to fit",
               training_command=command, metrics=metrics, **processor_options)
