"""The whole benchmark: every measurement of one tokenizer, the run over all of them, the summaries.

Axes: N chunks, H horizon, D action dims, K tokens.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from .. import metrics
from .._io import atomic_write_json
from ..baselines import ActionTokenizer
from ..breakdown import error_breakdown
from ..data import EpisodeData, load_data
from ..normalize import QuantileNormalizer
from ..presets import get_preset
from ..search import check_search
from ..sizing import DEFAULT_PRESET
from ..tokenizer import CATokTokenizer
from .corruption import CORRUPTIONS, decodability
from .fit import FIT_INFO_NAME, TokenizerSpec, build_and_fit, describe, parse_tokenizers, training_record
from .report import bench_figures, results_markdown
from .scoring import HEADLINE_SIGMA, Scorer, decode_all, encode_all, is_flow_decoder, prefix_curve
from .split import sizing_chunks, split_chunks, subsample
from .throughput import measure_throughput

logger = logging.getLogger(__name__)

_VERSIONED = ("catok", "torch", "numpy", "scipy", "tokenizers", "vector-quantize-pytorch", "matplotlib")


def evaluate_one(tok: ActionTokenizer, val_chunks: np.ndarray, scorer: Scorer, *, sigmas: Sequence[float],
                 decode_steps: Sequence[int], seed: int, max_corrupt_chunks: int, max_prefix_chunks: int,
                 throughput_batches: Sequence[int], min_seconds: float) -> dict:
    """Every measurement of one fitted tokenizer on the held-out chunks (raw (N, H, D))."""
    h, d = tok.horizon, tok.action_dim
    ids = encode_all(tok, val_chunks)
    if tok.fixed_length:
        lengths = np.full(len(val_chunks), tok.num_tokens)
    else:
        lengths = np.array([len(s) for s in ids])
    tokens_mean = float(lengths.mean())
    res: dict = {**describe(tok), "tokens_per_chunk_mean": tokens_mean,
                 "tokens_per_chunk_max": int(lengths.max()), "tokens_per_chunk_min": int(lengths.min()),
                 "cr": metrics.compression_rate(h, d, tokens_mean)}
    steps = list(decode_steps) if is_flow_decoder(tok) else list(decode_steps[:1])
    blocks = {}
    for s in steps:
        pred, valid = decode_all(tok, ids, "strict", s)
        blocks[str(s)] = {**scorer.score(pred, val_chunks, sigmas), "valid_fraction": float(valid.mean())}
        if s == decode_steps[0]:
            res["error_breakdown"] = error_breakdown(
                scorer.unclipped(pred), scorer.target(val_chunks), HEADLINE_SIGMA
            )
    head = blocks[str(decode_steps[0])]
    key = metrics.sigma_key(HEADLINE_SIGMA)
    res.update(decode_steps=decode_steps[0], mse=head["mse"], mae=head["mae"], mse_raw=head["mse_raw"],
               mae_raw=head["mae_raw"], vrr=head["vrr"], vrr_x_cr=head["vrr"][key] * res["cr"],
               valid_fraction=head["valid_fraction"], by_decode_steps=blocks)
    if tok.fixed_length:
        res["codebook"] = metrics.codebook_stats(np.asarray(ids), tok.vocab_size)
    sub = subsample(len(val_chunks), max_corrupt_chunks)
    sub_ids = [ids[i] for i in sub]
    detail = decodability(tok, sub_ids, val_chunks[sub], scorer, seed, num_steps=decode_steps[0])
    res["decodability"] = {k: detail["strict"][k]["valid_fraction"] for k in CORRUPTIONS}
    res["decodability_relaxed"] = {k: detail["relaxed"][k]["valid_fraction"] for k in CORRUPTIONS}
    res["decodability_detail"] = detail
    if tok.supports_prefix:
        psub = subsample(len(val_chunks), max_prefix_chunks)
        res["prefix"] = prefix_curve(tok, np.asarray(ids)[psub], val_chunks[psub], scorer, decode_steps[0])
    enc, dec = measure_throughput(tok, val_chunks, throughput_batches, decode_steps, min_seconds)
    res.update(encode_chunks_per_s=enc, decode_chunks_per_s=dec)
    return res


def versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {}
    for pkg in _VERSIONED:
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    return out


def _data_info(data: EpisodeData, spec: str) -> dict:
    source = Path(str(data.source))
    if source.is_absolute() and source.is_relative_to(Path.cwd()):
        source = source.relative_to(Path.cwd())
    info = {"spec": spec, "source": str(source), "episodes": int(data.num_episodes),
            "steps": int(data.num_steps), "action_dim": int(data.action_dim)}
    if data.task_names is not None:
        info["tasks"] = len(set(np.asarray(data.task_names).tolist()))
    return info


def _load_average() -> list[float] | None:
    """1, 5 and 15-minute load averages (other processes on the machine skew the timings)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:  # pragma: no cover - not on every platform
        return None


def _clean(obj: Any) -> Any:
    """JSON-safe: numpy scalars to Python, NaN/inf to None."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def run_bench(data: str | EpisodeData, tokenizers: str | Sequence[str], out_dir: str | Path, *,
              budget_minutes: float = 4.0, steps: int | None = None, sweep_k: Sequence[int] = (),
              preset: str | None = None, horizon: int | None = None, val_fraction: float = 0.1, seed: int = 0,
              sigmas: Sequence[float] = metrics.SIGMAS, decode_steps: Sequence[int] = (1, 10),
              max_eval_chunks: int = 0, max_corrupt_chunks: int = 1024, max_prefix_chunks: int = 1024,
              throughput_batches: Sequence[int] = (1, 256), min_seconds: float = 0.5,
              tokenizer_kwargs: dict[str, dict] | None = None, save_tokenizers: str | Path | None = None,
              plots: bool = True, progress: bool = False, encode_search: Sequence[int] = (),
              codebook_size: int | str | None = None) -> dict:
    """Fit (or load) every tokenizer, measure everything, write ``results.json``, ``results.md``, PNGs.

    Args:
        data: a data spec (``load_data``) or loaded episodes.
        tokenizers: ``"bin,fast,oat,catok"``; see ``parse_tokenizers`` (``catok-kN``, ``name=FOLDER``).
        budget_minutes: wall-clock training budget of each learned tokenizer (OAT, CATok variants).
        steps: optional step cap of the learned tokenizers (the budget still bounds them).
        sweep_k: extra CATok runs with these K (token-budget sweep).
        preset: CATok preset the CATok variants are built from (architecture and optimizer); None:
            the default, ``small-lin`` with K chosen from the training chunks (``catok.sizing``) for
            every CATok entry that names no K.
        horizon: H (default: the preset's).
        decode_steps: flow steps; the first is the headline decode, the others are reported too.
        max_eval_chunks: held-out chunks scored (0: all, evenly subsampled otherwise).
        max_corrupt_chunks, max_prefix_chunks: held-out chunks of the decodability / prefix passes.
        tokenizer_kwargs: constructor kwargs per entry name or registry name (``model_config``
            replaces the preset's architecture of CATok variants).
        save_tokenizers: a folder to save every fitted tokenizer in (``DIR/NAME``, with its fit record).
        encode_search: for every CATok entry, also score the same trained tokenizer with encode-time
            search over M candidates per token (``catok.search``), once per M, as ``NAME+searchM``.
        codebook_size: |C| of the CATok entries, or ``"auto"``: chosen with K where K is
            (``catok.sizing.VOCAB_SIZES``); None: the preset's.
    """
    start = time.perf_counter()
    load_at_start = _load_average()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if not budget_minutes > 0:
        raise ValueError(f"budget_minutes must be positive, got {budget_minutes!r}")
    encode_search = [check_search(m) for m in encode_search]
    if 0 in encode_search:
        raise ValueError(f"encode_search: candidates per token must be ints >= 2, got {encode_search!r}")
    decode_steps = [int(s) for s in decode_steps]
    if not decode_steps or min(decode_steps) < 1:
        raise ValueError(f"decode_steps must be positive ints, got {decode_steps!r}")
    spec_str = data if isinstance(data, str) else str(getattr(data, "source", "<memory>"))
    episodes = load_data(data) if isinstance(data, str | Path) else data
    p = get_preset(preset or DEFAULT_PRESET)
    h = int(horizon or p.model.horizon)
    specs = parse_tokenizers(tokenizers, sweep_k, base_k=p.model.num_tokens if preset else None)
    train_chunks, val_all, split = split_chunks(episodes, h, val_fraction, seed)
    val_chunks = val_all[subsample(len(val_all), max_eval_chunks)]
    split["val_chunks_scored"] = len(val_chunks)
    scorer = Scorer(QuantileNormalizer.fit(train_chunks.reshape(-1, episodes.action_dim)))
    logger.info("bench: %d training chunks, %d held-out chunks scored; %s", len(train_chunks),
                len(val_chunks), ", ".join(s.name for s in specs))
    result: dict = {
        "data": _data_info(episodes, spec_str), "split": split, "horizon": h,
        "action_dim": episodes.action_dim,
        "budget_minutes": budget_minutes, "step_cap": steps, "preset": preset or f"{DEFAULT_PRESET}, K auto",
        "codebook_size": codebook_size,
        "seed": seed,
        "sigmas": [metrics.sigma_key(s) for s in sigmas], "headline_sigma": metrics.sigma_key(HEADLINE_SIGMA),
        "decode_steps": decode_steps, "throughput_batches": list(throughput_batches),
        "normalizer": scorer.normalizer.to_dict(), "versions": versions(), "tokenizers": {},
    }
    budget = budget_minutes * 60
    sizing = sizing_chunks(episodes, h, val_fraction, seed) if preset is None else None
    for spec in specs:
        tok, record = build_and_fit(spec, h, episodes.action_dim, train_chunks, budget_seconds=budget,
                                    steps=steps, seed=seed, preset=preset, tokenizer_kwargs=tokenizer_kwargs,
                                    progress=progress, sizing=sizing, codebook_size=codebook_size)
        if save_tokenizers is not None and record["fitted_here"]:
            folder = Path(save_tokenizers) / spec.name
            tok.save_pretrained(folder)
            atomic_write_json(folder / FIT_INFO_NAME, _clean(record))
        record["load_average_after_fit"] = _load_average()
        t0 = time.perf_counter()
        res = evaluate_one(tok, val_chunks, scorer, sigmas=sigmas, decode_steps=decode_steps, seed=seed,
                           max_corrupt_chunks=max_corrupt_chunks, max_prefix_chunks=max_prefix_chunks,
                           throughput_batches=throughput_batches, min_seconds=min_seconds)
        res.update(fit=record, eval_seconds=time.perf_counter() - t0, load_average_after_eval=_load_average())
        if spec.num_tokens is not None:
            res["sweep_k"] = spec.num_tokens
        result["tokenizers"][spec.name] = res
        searched = encode_search if isinstance(tok, CATokTokenizer) else []
        for m in searched:  # the same trained weights; only the choice of ids changes
            tok.encode_search = m
            t0 = time.perf_counter()
            try:
                extra = evaluate_one(tok, val_chunks, scorer, sigmas=sigmas, decode_steps=decode_steps,
                                     seed=seed, max_corrupt_chunks=max_corrupt_chunks,
                                     max_prefix_chunks=max_prefix_chunks,
                                     throughput_batches=throughput_batches, min_seconds=min_seconds)
            finally:
                tok.encode_search = 0
            extra.update(fit=record, eval_seconds=time.perf_counter() - t0,
                         load_average_after_eval=_load_average(),
                         encode_search={"candidates": m, "sweeps": tok.encode_sweeps, "of": spec.name})
            result["tokenizers"][f"{spec.name}+search{m}"] = extra
        for name in [spec.name] + [f"{spec.name}+search{m}" for m in searched]:
            r = result["tokenizers"][name]
            logger.info("%s: %.1f tokens/chunk, MSE %.5f, VRR@0.02 %.3f, VRR x CR %.2f, decodability %s",
                        name, r["tokens_per_chunk_mean"], r["mse"], r["vrr"]["0.02"], r["vrr_x_cr"],
                        r["decodability"])
        atomic_write_json(out / "results.json", _clean(result))  # partial results survive a crash
    result["sweep"] = token_budget_sweep(result, specs)
    result["machine"] = {
        **metrics.machine_info(),
        "load_average_at_start": load_at_start,
        "load_average_at_end": _load_average(),
    }
    result["total_seconds"] = time.perf_counter() - start
    figures = bench_figures(result, out) if plots else {}
    result["figures"] = figures
    result = _clean(result)
    atomic_write_json(out / "results.json", result)
    (out / "results.md").write_text(results_markdown(result))
    return result


def render(out_dir: str | Path) -> dict:
    """Redraw the figures and rewrite ``results.md`` from an existing ``results.json`` (no re-measuring)."""
    out = Path(out_dir)
    result = json.loads((out / "results.json").read_text())
    result["figures"] = bench_figures(result, out)
    atomic_write_json(out / "results.json", result)
    (out / "results.md").write_text(results_markdown(result))
    return result


def token_budget_sweep(result: dict, specs: Sequence[TokenizerSpec]) -> list[dict]:
    """CATok (variant ``catok``) runs trained with this run's budget and preset, by K.

    ``catok`` and ``catok-kN`` trained here, and loaded folders whose saved fit record (written by
    ``--save-tokenizers``) shows the same budget and preset.
    """
    rows = []
    for s in specs:
        r = result["tokenizers"][s.name]
        rec = training_record(r["fit"])
        if r.get("variant") != "catok" or rec is None or rec.get("budget_seconds") is None:
            continue
        same_budget = abs(rec["budget_seconds"] - 60 * result["budget_minutes"]) < 1e-6
        if not same_budget or rec.get("preset") != result["preset"]:
            continue
        rows.append({"name": s.name, "num_tokens": r["num_tokens_max"], "cr": r["cr"], "mse": r["mse"],
                     "vrr": r["vrr"]["0.02"], "vrr_x_cr": r["vrr_x_cr"], "fit_steps": rec.get("steps")})
    return sorted(rows, key=lambda r: r["num_tokens"]) if len(rows) > 1 else []
