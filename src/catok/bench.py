"""``catok bench``: every tokenizer fitted on the same training episodes, scored on the same held-out ones.

The comparison of the paper's Section 4.4 / Figure 6 (metrics as in Appendix B), measured in one run:

- fidelity and compression: tokens per chunk (mean, max), CR = H * D / mean tokens, MSE/MAE
  (normalized and raw units), VRR at each sigma, VRR x CR at sigma = 0.02;
- encode / decode throughput (chunks/s) at batch 1 and 256, flow decoders also at 10 steps;
- decodability under token errors (``drop_last``, ``replace_one``, ``random``), per decode mode;
- prefix decoding (ordered tokenizers: OAT, CATok): error vs number of tokens kept;
- a token-budget sweep of CATok (``catok-k8``, ``catok-k32``, ... next to ``catok``).

Scoring units. One quantile normalizer (q01/q99 -> [-1, 1]) is fitted on the rows of the training
chunks -- exactly what every tokenizer's own ``fit`` fits -- and every tokenizer is scored with it:
the target is the clipped normalized chunk (what the tokenizers see), the prediction the decoded raw
chunk mapped through the same affine map *without* clipping, so overshoot counts as error.

Token errors. Each corrupted sequence is derived from the clean ids of a held-out chunk (seeded):
``drop_last`` removes the last id; a fixed-length decoder always receives exactly K ids (a policy
with constrained decoding emits K), so for fixed-length tokenizers the dropped last position is
filled with a uniformly random valid id (the same rule for BIN, OAT and every CATok variant).
``replace_one`` replaces one uniformly chosen position by a uniformly random *different* valid id.
``random`` draws every id uniformly from the vocabulary, with the length of the clean sequence.
A sequence "decodes" when ``decode_with_validity`` marks it valid; the error of those that do is
measured against the ground-truth chunk.

Axes: N chunks, H horizon, D action dims, K tokens.
"""

from __future__ import annotations

import argparse
import logging
import math
import re
import time
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch

from . import metrics
from ._io import atomic_write_json
from .baselines import (
    DECODE_MODES,
    TOKENIZERS,
    ActionTokenizer,
    load_tokenizer,
    make_tokenizer,
    tokenizer_class,
)
from .data import ChunkDataset, EpisodeData, load_data, split_episodes
from .normalize import QuantileNormalizer
from .presets import get_preset

logger = logging.getLogger(__name__)

CORRUPTIONS = ("drop_last", "replace_one", "random")
HEADLINE_SIGMA = 0.02
FIT_INFO_NAME = "bench_fit.json"  # written next to a tokenizer saved by --save-tokenizers
_K_NAME = re.compile(r"catok-k(\d+)")
_CHUNK = 1024  # chunks per encode/decode call in the fidelity passes
_VERSIONED = ("catok", "torch", "numpy", "scipy", "tokenizers", "vector-quantize-pytorch", "matplotlib")


# ---- which tokenizers ----------------------------------------------------------------------------
@dataclass(frozen=True)
class TokenizerSpec:
    """One entry of ``--tokenizers``.

    Attributes:
        name: the key of its results (``"fast"``, ``"catok-k8"``, ``"catok-2h"``).
        kind: registry name it is built from (``"catok"`` for ``catok-k8``); None when loaded.
        folder: a tokenizer folder to load instead of fitting (``name=FOLDER``).
        num_tokens: K of a ``catok-kN`` entry (the preset's K otherwise).
    """

    name: str
    kind: str | None
    folder: str | None = None
    num_tokens: int | None = None

    @property
    def learned(self) -> bool:
        return self.kind not in ("bin", "fast")


def parse_tokenizers(text: str | Sequence[str], sweep_k: Sequence[int] = (),
                     base_k: int | None = None) -> list[TokenizerSpec]:
    """``"bin,fast,catok-k8,catok-2h=runs/x"`` (+ ``sweep_k``) -> specs, in order.

    Entries are registry names (fitted here), ``catok-kN`` (CATok with K = N tokens) or
    ``name=FOLDER`` (loaded). ``sweep_k`` adds ``catok-kN`` for each N, except N = ``base_k`` when
    ``catok`` itself is listed (that run is the sweep's K = base_k point).
    """
    entries = [e.strip() for e in (text.split(",") if isinstance(text, str) else text) if e.strip()]
    if not entries:
        raise ValueError("no tokenizers given; expected e.g. 'bin,fast,oat,catok'")
    specs: list[TokenizerSpec] = []
    for entry in entries:
        name, sep, folder = entry.partition("=")
        name, folder = name.strip(), folder.strip()
        if sep:
            if not name or not folder:
                raise ValueError(f"tokenizer entry {entry!r}: write NAME=FOLDER, e.g. "
                                 f"catok=runs/core_curve/run")
            specs.append(TokenizerSpec(name, None, folder))
        elif m := _K_NAME.fullmatch(name):
            k = int(m.group(1))
            if k < 1:
                raise ValueError(f"tokenizer entry {entry!r}: K must be a positive int")
            specs.append(TokenizerSpec(name, "catok", None, k))
        else:
            tokenizer_class(name)  # raises "unknown tokenizer ... Did you mean ..."
            specs.append(TokenizerSpec(name, name))
    names = [s.name for s in specs]
    for k in sweep_k:
        k = int(k)
        if k < 1:
            raise ValueError(f"--sweep-k values must be positive ints, got {k}")
        if f"catok-k{k}" in names or (k == base_k and "catok" in names):
            continue
        specs.append(TokenizerSpec(f"catok-k{k}", "catok", None, k))
        names.append(f"catok-k{k}")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"tokenizer names must be unique, got {dup} more than once")
    return specs


# ---- data ----------------------------------------------------------------------------------------
def split_chunks(data: EpisodeData, horizon: int, val_fraction: float = 0.1, seed: int = 0,
                 stride: int = 1) -> tuple[np.ndarray, np.ndarray, dict]:
    """Seeded episode split (the one ``catok train`` makes) -> (train (N, H, D), val (M, H, D), split)."""
    train_eps, val_eps = split_episodes(data.num_episodes, val_fraction, seed)
    train = ChunkDataset(data, train_eps, horizon, stride).chunks()
    val = ChunkDataset(data, val_eps, horizon, stride).chunks()
    if len(train) == 0 or len(val) == 0:
        raise ValueError(f"{data.source}: the split has {len(train)} training and {len(val)} held-out chunks "
                         f"of horizon {horizon}; need episodes on both sides")
    split = {"seed": seed, "val_fraction": val_fraction, "stride": stride, "train_episodes": len(train_eps),
             "val_episodes": len(val_eps), "train_chunks": len(train), "val_chunks": len(val),
             "val_episode_ids": val_eps.tolist()}
    return train, val, split


def _subsample(n: int, limit: int) -> np.ndarray:
    """Evenly spaced indices of at most ``limit`` of n items (all when limit <= 0)."""
    if limit <= 0 or n <= limit:
        return np.arange(n)
    return np.linspace(0, n - 1, limit).astype(np.int64)


class Scorer:
    """Scores decoded raw chunks against the ground truth in one shared normalized space."""

    def __init__(self, normalizer: QuantileNormalizer) -> None:
        self.normalizer = normalizer
        lo, hi = normalizer.q_low.astype(np.float64), normalizer.q_high.astype(np.float64)
        half = (hi - lo) / 2
        self.center, self.half = (hi + lo) / 2, np.where(half < normalizer.eps, 1.0, half)

    def unclipped(self, raw: np.ndarray) -> np.ndarray:
        return (np.asarray(raw, np.float64) - self.center) / self.half

    def target(self, raw: np.ndarray) -> np.ndarray:
        return np.clip(self.unclipped(raw), -1.0, 1.0)

    def score(self, pred_raw: np.ndarray, gt_raw: np.ndarray, sigmas: Sequence[float]) -> dict:
        out = metrics.reconstruction_metrics(self.unclipped(pred_raw), self.target(gt_raw), sigmas)
        diff = np.asarray(pred_raw, np.float64) - np.asarray(gt_raw, np.float64)
        out.update(mse_raw=float((diff**2).mean()), mae_raw=float(np.abs(diff).mean()))
        return out


# ---- per-tokenizer measurements ------------------------------------------------------------------
def _slices(n: int, size: int = _CHUNK):
    return [slice(i, min(i + size, n)) for i in range(0, n, size)]


def encode_all(tok: ActionTokenizer, chunks: np.ndarray) -> list[np.ndarray] | np.ndarray:
    parts = [tok.encode(chunks[s]) for s in _slices(len(chunks))]
    if tok.fixed_length:
        return np.concatenate(parts)
    return [ids for part in parts for ids in part]


def decode_all(tok: ActionTokenizer, ids, mode: str = "strict",
               num_steps: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(raw actions (N, H, D), valid (N,)) in slices of ``_CHUNK``."""
    outs = [tok.decode_with_validity(ids[s], mode=mode, num_steps=num_steps) for s in _slices(len(ids))]
    return np.concatenate([o.actions for o in outs]), np.concatenate([o.valid for o in outs])


def is_flow_decoder(tok: ActionTokenizer) -> bool:
    """True for decoders whose output depends on the number of ODE steps (catok, catok-b)."""
    cfg = getattr(tok, "model_config", None)
    return cfg is not None and cfg.decoder.objective != "direct"


def corrupt(ids: list[np.ndarray], kind: str, vocab_size: int, fixed_length: bool,
            rng: np.random.Generator) -> list[np.ndarray]:
    """Corrupted copies of clean id sequences (see the module docstring for the rules)."""
    if kind not in CORRUPTIONS:
        raise ValueError(f"corruption must be one of {CORRUPTIONS}, got {kind!r}")
    out = []
    for seq in ids:
        s = np.array(seq, dtype=np.int64, copy=True)
        if kind == "drop_last" and len(s):
            if fixed_length:  # K ids always arrive: the missing last one is a random valid id
                s[-1] = rng.integers(vocab_size)
            else:
                s = s[:-1]
        elif kind == "replace_one" and len(s) and vocab_size > 1:
            pos = rng.integers(len(s))
            s[pos] = (s[pos] + rng.integers(1, vocab_size)) % vocab_size  # uniform over the other ids
        elif kind == "random":
            s = rng.integers(0, vocab_size, len(s)).astype(np.int64)
        out.append(s)
    return out


def decodability(tok: ActionTokenizer, ids, gt_raw: np.ndarray, scorer: Scorer, seed: int,
                 num_steps: int = 1) -> dict:
    """{mode: {corruption: {valid_fraction, mse_valid, mae_valid, vrr_valid}}} incl. a ``clean`` row."""
    seqs = [np.asarray(s, np.int64) for s in ids]
    out: dict = {}
    rows: dict[str, Any] = {"clean": seqs}
    for kind in CORRUPTIONS:  # the same corrupted sequences for both modes
        rng = np.random.default_rng([seed, zlib.crc32(kind.encode()), zlib.crc32(tok.name.encode())])
        rows[kind] = corrupt(seqs, kind, tok.vocab_size, tok.fixed_length, rng)
    for mode in DECODE_MODES:
        out[mode] = {}
        for kind, rows_k in rows.items():
            batch = np.stack(rows_k) if tok.fixed_length else rows_k
            pred, valid = decode_all(tok, batch, mode=mode, num_steps=num_steps)
            entry: dict = {"valid_fraction": float(valid.mean()), "num_chunks": int(len(valid))}
            if valid.any():
                s = scorer.score(pred[valid], gt_raw[valid], (HEADLINE_SIGMA,))
                entry.update(mse_valid=s["mse"], mae_valid=s["mae"], vrr_valid=s["vrr"][metrics.sigma_key(
                    HEADLINE_SIGMA)])
            else:
                entry.update(mse_valid=None, mae_valid=None, vrr_valid=None)
            out[mode][kind] = entry
    return out


def measure_throughput(tok: ActionTokenizer, chunks: np.ndarray, batches: Sequence[int] = (1, 256),
                       flow_steps: Sequence[int] = (1, 10), min_seconds: float = 0.5) -> tuple[dict, dict]:
    """(encode, decode) chunks/s of the raw-unit API, keyed ``batch{B}`` (decode at 1 step) and, for
    flow decoders, ``batch{B}_steps{S}`` for each S."""
    reps = math.ceil(max(batches) / len(chunks))
    pool = np.concatenate([chunks] * reps) if reps > 1 else chunks
    enc, dec = {}, {}
    for b in batches:
        x = pool[:b]
        ids = tok.encode(x)
        enc[f"batch{b}"] = metrics.throughput(lambda x=x: tok.encode(x), b, min_seconds)
        dec[f"batch{b}"] = metrics.throughput(lambda i=ids: tok.decode(i), b, min_seconds)
        if is_flow_decoder(tok):
            for s in flow_steps:
                dec[f"batch{b}_steps{s}"] = dec[f"batch{b}"] if s == 1 else metrics.throughput(
                    lambda i=ids, s=s: tok.decode(i, num_steps=s), b, min_seconds)
    return enc, dec


def prefix_curve(tok: ActionTokenizer, ids: np.ndarray, gt_raw: np.ndarray, scorer: Scorer,
                 num_steps: int = 1) -> dict:
    """MSE and VRR(0.02) vs the number k of leading tokens kept (k = 0 .. K, at most 17 points)."""
    k_all = tok.num_tokens
    ks = list(range(k_all + 1)) if k_all <= 16 else sorted(
        {0, k_all, *(2**i for i in range(k_all.bit_length()) if 2**i <= k_all),
         *range(0, k_all + 1, max(k_all // 8, 1))})
    mse, vrr = [], []
    for k in ks:
        pred = np.concatenate([tok.prefix_decode(ids[s], k, num_steps=num_steps) for s in _slices(len(ids))])
        s = scorer.score(pred, gt_raw, (HEADLINE_SIGMA,))
        mse.append(s["mse"])
        vrr.append(s["vrr"][metrics.sigma_key(HEADLINE_SIGMA)])
    return {"k": ks, "mse": mse, "vrr": vrr, "num_chunks": int(len(ids)), "num_steps": num_steps}


# ---- fitting ---------------------------------------------------------------------------------------
def _json_file(path: Path) -> dict | None:
    import json

    return json.loads(path.read_text()) if path.is_file() else None


def build_and_fit(spec: TokenizerSpec, horizon: int, action_dim: int, train_chunks: np.ndarray, *,
                  budget_seconds: float | None, steps: int | None, seed: int, preset: str,
                  tokenizer_kwargs: dict[str, dict] | None = None, progress: bool = False
                  ) -> tuple[ActionTokenizer, dict]:
    """Load (``name=FOLDER``) or build and fit one tokenizer; -> (tokenizer, fit record)."""
    if spec.folder is not None:
        tok = load_tokenizer(spec.folder)
        if (tok.horizon, tok.action_dim) != (horizon, action_dim):
            raise ValueError(f"{spec.folder} holds a tokenizer for H={tok.horizon}, D={tok.action_dim}; "
                             f"this benchmark uses H={horizon}, D={action_dim}")
        return tok, {"loaded_from": str(spec.folder), "fitted_here": False,
                     "fit": _json_file(Path(spec.folder) / FIT_INFO_NAME)}
    assert spec.kind is not None
    kwargs = dict((tokenizer_kwargs or {}).get(spec.name, (tokenizer_kwargs or {}).get(spec.kind, {})))
    if spec.kind.startswith("catok"):
        p = get_preset(preset)
        model = kwargs.pop("model_config", p.model)
        if spec.num_tokens is not None:
            model = model.replace(num_tokens=spec.num_tokens)
        kwargs.update(model_config=model, train_config=kwargs.get("train_config", p.train))
    tok = make_tokenizer(spec.kind, horizon, action_dim, **kwargs)
    logger.info("fitting %s on %d training chunks%s", spec.name, len(train_chunks),
                f" (budget {budget_seconds:.0f} s)" if spec.learned and budget_seconds else "")
    start = time.perf_counter()
    tok.fit(train_chunks, budget_seconds=budget_seconds if spec.learned else None,
            steps=steps if spec.learned else None, seed=seed, progress=progress)
    info = getattr(tok, "fit_info", {}) if spec.learned else {}
    record = {"fitted_here": True, "seconds": time.perf_counter() - start,
              "steps": info.get("steps"), "train_loss": info.get("train_loss"),
              "budget_seconds": budget_seconds if spec.learned else None,
              "step_cap": steps if spec.learned else None}
    if spec.kind.startswith("catok"):
        record["preset"] = preset
    return tok, record


def describe(tok: ActionTokenizer) -> dict:
    out: dict = {"class": type(tok).__name__, "variant": tok.name, "fixed_length": tok.fixed_length,
                 "vocab_size": int(tok.vocab_size), "num_tokens_max": int(tok.num_tokens)}
    for attr in ("model_config", "config"):
        cfg = getattr(tok, attr, None)
        if cfg is not None and hasattr(cfg, "width"):
            out["width"] = cfg.width
            params = getattr(getattr(tok, "tokenizer", None), "model", None) or getattr(tok, "model", None)
            if params is not None:
                out["parameters"] = int(sum(p.numel() for p in params.parameters()))
            break
    if tok.name == "fast":
        out.update(scale=tok.scale, requested_vocab_size=tok.requested_vocab_size)
    return out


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
    head = blocks[str(decode_steps[0])]
    key = metrics.sigma_key(HEADLINE_SIGMA)
    res.update(decode_steps=decode_steps[0], mse=head["mse"], mae=head["mae"], mse_raw=head["mse_raw"],
               mae_raw=head["mae_raw"], vrr=head["vrr"], vrr_x_cr=head["vrr"][key] * res["cr"],
               valid_fraction=head["valid_fraction"], by_decode_steps=blocks)
    if tok.fixed_length:
        res["codebook"] = metrics.codebook_stats(np.asarray(ids), tok.vocab_size)
    sub = _subsample(len(val_chunks), max_corrupt_chunks)
    sub_ids = [ids[i] for i in sub]
    detail = decodability(tok, sub_ids, val_chunks[sub], scorer, seed, num_steps=decode_steps[0])
    res["decodability"] = {k: detail["strict"][k]["valid_fraction"] for k in CORRUPTIONS}
    res["decodability_relaxed"] = {k: detail["relaxed"][k]["valid_fraction"] for k in CORRUPTIONS}
    res["decodability_detail"] = detail
    if tok.supports_prefix:
        psub = _subsample(len(val_chunks), max_prefix_chunks)
        res["prefix"] = prefix_curve(tok, np.asarray(ids)[psub], val_chunks[psub], scorer, decode_steps[0])
    enc, dec = measure_throughput(tok, val_chunks, throughput_batches, decode_steps, min_seconds)
    res.update(encode_chunks_per_s=enc, decode_chunks_per_s=dec)
    return res


# ---- the whole benchmark ---------------------------------------------------------------------------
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
    import os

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
              preset: str = "small", horizon: int | None = None, val_fraction: float = 0.1, seed: int = 0,
              sigmas: Sequence[float] = metrics.SIGMAS, decode_steps: Sequence[int] = (1, 10),
              max_eval_chunks: int = 0, max_corrupt_chunks: int = 1024, max_prefix_chunks: int = 1024,
              throughput_batches: Sequence[int] = (1, 256), min_seconds: float = 0.5,
              tokenizer_kwargs: dict[str, dict] | None = None, save_tokenizers: str | Path | None = None,
              plots: bool = True, progress: bool = False) -> dict:
    """Fit (or load) every tokenizer, measure everything, write ``results.json``, ``results.md``, PNGs.

    Args:
        data: a data spec (``load_data``) or loaded episodes.
        tokenizers: ``"bin,fast,oat,catok"``; see ``parse_tokenizers`` (``catok-kN``, ``name=FOLDER``).
        budget_minutes: wall-clock training budget of each learned tokenizer (OAT, CATok variants).
        steps: optional step cap of the learned tokenizers (the budget still bounds them).
        sweep_k: extra CATok runs with these K (token-budget sweep).
        preset: CATok preset the CATok variants are built from (architecture and optimizer).
        horizon: H (default: the preset's).
        decode_steps: flow steps; the first is the headline decode, the others are reported too.
        max_eval_chunks: held-out chunks scored (0: all, evenly subsampled otherwise).
        max_corrupt_chunks, max_prefix_chunks: held-out chunks of the decodability / prefix passes.
        tokenizer_kwargs: constructor kwargs per entry name or registry name (``model_config``
            replaces the preset's architecture of CATok variants).
        save_tokenizers: a folder to save every fitted tokenizer in (``DIR/NAME``, with its fit record).
    """
    start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if not budget_minutes > 0:
        raise ValueError(f"budget_minutes must be positive, got {budget_minutes!r}")
    decode_steps = [int(s) for s in decode_steps]
    if not decode_steps or min(decode_steps) < 1:
        raise ValueError(f"decode_steps must be positive ints, got {decode_steps!r}")
    spec_str = data if isinstance(data, str) else str(getattr(data, "source", "<memory>"))
    episodes = load_data(data) if isinstance(data, str | Path) else data
    p = get_preset(preset)
    h = int(horizon or p.model.horizon)
    specs = parse_tokenizers(tokenizers, sweep_k, base_k=p.model.num_tokens)
    train_chunks, val_all, split = split_chunks(episodes, h, val_fraction, seed)
    val_chunks = val_all[_subsample(len(val_all), max_eval_chunks)]
    split["val_chunks_scored"] = len(val_chunks)
    scorer = Scorer(QuantileNormalizer.fit(train_chunks.reshape(-1, episodes.action_dim)))
    logger.info("bench: %d training chunks, %d held-out chunks scored; %s", len(train_chunks),
                len(val_chunks), ", ".join(s.name for s in specs))
    result: dict = {
        "data": _data_info(episodes, spec_str), "split": split, "horizon": h,
        "action_dim": episodes.action_dim,
        "budget_minutes": budget_minutes, "step_cap": steps, "preset": preset, "seed": seed,
        "sigmas": [metrics.sigma_key(s) for s in sigmas], "headline_sigma": metrics.sigma_key(HEADLINE_SIGMA),
        "decode_steps": decode_steps, "throughput_batches": list(throughput_batches),
        "normalizer": scorer.normalizer.to_dict(), "versions": versions(), "tokenizers": {},
    }
    budget = budget_minutes * 60
    for spec in specs:
        tok, record = build_and_fit(spec, h, episodes.action_dim, train_chunks, budget_seconds=budget,
                                    steps=steps, seed=seed, preset=preset, tokenizer_kwargs=tokenizer_kwargs,
                                    progress=progress)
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
        logger.info("%s: %.1f tokens/chunk, MSE %.5f, VRR@0.02 %.3f, VRR x CR %.2f, decodability %s",
                    spec.name, res["tokens_per_chunk_mean"], res["mse"], res["vrr"]["0.02"], res["vrr_x_cr"],
                    res["decodability"])
        atomic_write_json(out / "results.json", _clean(result))  # partial results survive a crash
    result["sweep"] = token_budget_sweep(result, specs)
    result["targets"] = check_targets(result)
    result["machine"] = {**metrics.machine_info(), "load_average_at_end": _load_average()}
    result["total_seconds"] = time.perf_counter() - start
    figures = bench_figures(result, out) if plots else {}
    result["figures"] = figures
    result = _clean(result)
    atomic_write_json(out / "results.json", result)
    (out / "results.md").write_text(results_markdown(result))
    return result


def render(out_dir: str | Path) -> dict:
    """Redraw the figures and rewrite ``results.md`` from an existing ``results.json`` (no re-measuring)."""
    import json

    out = Path(out_dir)
    result = json.loads((out / "results.json").read_text())
    result["figures"] = bench_figures(result, out)
    atomic_write_json(out / "results.json", result)
    (out / "results.md").write_text(results_markdown(result))
    return result


def training_record(fit: dict) -> dict | None:
    """How a tokenizer was trained: this run's fit record, or the one saved next to a loaded folder
    by ``--save-tokenizers`` (None when unknown, e.g. a folder from ``catok train``)."""
    return fit if fit.get("fitted_here") else fit.get("fit")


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


def check_targets(result: dict) -> list[dict]:
    """The issue's targets, for every CATok (variant ``catok``) entry against FAST."""
    toks = result["tokenizers"]
    fast = toks.get("fast")
    out = []
    for name, r in toks.items():
        if r.get("variant") != "catok":
            continue
        if fast is not None:
            ratio = r["vrr"]["0.02"] / fast["vrr"]["0.02"] if fast["vrr"]["0.02"] > 0 else math.inf
            out.append({"tokenizer": name,
                        "target": "VRR(0.02) >= 0.95 x FAST's with fewer tokens than FAST's mean",
                        "measured": f"VRR {r['vrr']['0.02']:.3f} vs FAST {fast['vrr']['0.02']:.3f} "
                                    f"(ratio {ratio:.2f}); tokens {r['tokens_per_chunk_mean']:.1f} vs FAST "
                                    f"{fast['tokens_per_chunk_mean']:.1f}",
                        "met": bool(ratio >= 0.95
                                    and r["tokens_per_chunk_mean"] < fast["tokens_per_chunk_mean"])})
        best = max(toks, key=lambda n: toks[n]["vrr_x_cr"])
        out.append({"tokenizer": name, "target": "VRR x CR (0.02) the highest of all tokenizers",
                    "measured": f"{r['vrr_x_cr']:.2f}; highest: {best} {toks[best]['vrr_x_cr']:.2f}",
                    "met": bool(r["vrr_x_cr"] >= toks[best]["vrr_x_cr"])})
        worst = min(min(r["decodability"].values()), min(r["decodability_relaxed"].values()))
        fast_txt = "" if fast is None else ("; FAST strict " + ", ".join(
            f"{k} {v:.2f}" for k, v in fast["decodability"].items()))
        out.append({"tokenizer": name, "target": "decodes 100% of corrupted sequences",
                    "measured": f"lowest fraction {worst:.3f}{fast_txt}", "met": bool(worst == 1.0)})
        if fast is not None and "batch256" in fast["decode_chunks_per_s"]:
            mine, theirs = r["decode_chunks_per_s"]["batch256"], fast["decode_chunks_per_s"]["batch256"]
            out.append({"tokenizer": name,
                        "target": "1-step decode at batch 256 >= FAST's decode at batch 256",
                        "measured": f"{mine:,.0f} vs {theirs:,.0f} chunks/s", "met": bool(mine >= theirs)})
    return out


# ---- figures and markdown --------------------------------------------------------------------------
def bench_figures(result: dict, out: Path) -> dict[str, str]:
    """Write the benchmark figures (PNG) into ``out``; -> {title: file name}."""
    from .plots import _plt

    plt = _plt()
    toks = result["tokenizers"]
    names = list(toks)
    files: dict[str, str] = {}
    colors = {n: plt.get_cmap("tab10")(i % 10) for i, n in enumerate(names)}

    def save(fig, name: str, title: str) -> None:
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        files[title] = name

    # VRR vs sigma (Fig. 6a)
    fig, ax = plt.subplots(figsize=(6, 4))
    for n in names:
        sig = sorted(toks[n]["vrr"], key=float)
        ax.plot([float(s) for s in sig], [toks[n]["vrr"][s] for s in sig], marker="o", color=colors[n],
                label=n)
    ax.set(xscale="log", xlabel="sigma (normalized units)", ylabel="VRR", title="VRR vs sigma",
           ylim=(-0.02, 1.02))
    ax.legend(fontsize=7)
    save(fig, "vrr_sigma.png", "VRR vs sigma (Fig. 6a)")

    # VRR x CR bars (Fig. 6c)
    fig, ax = plt.subplots(figsize=(max(5, 0.8 * len(names)), 3.8))
    ax.bar(names, [toks[n]["vrr_x_cr"] for n in names], color=[colors[n] for n in names])
    for i, n in enumerate(names):
        ax.text(i, toks[n]["vrr_x_cr"], f"{toks[n]['vrr_x_cr']:.2f}", ha="center", va="bottom", fontsize=7)
    ax.set(ylabel="VRR(0.02) x CR", title="VRR x CR (sigma = 0.02)")
    ax.tick_params(axis="x", rotation=30, labelsize=8)
    save(fig, "vrr_x_cr.png", "VRR x CR (Fig. 6c)")

    # tokens per chunk vs VRR(0.02) (Fig. 6b)
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for n in names:
        r = toks[n]
        ax.scatter(r["tokens_per_chunk_mean"], r["vrr"]["0.02"], color=colors[n], s=40)
        ax.annotate(n, (r["tokens_per_chunk_mean"], r["vrr"]["0.02"]), fontsize=7, xytext=(4, 3),
                    textcoords="offset points")
    lengths = [toks[n]["tokens_per_chunk_mean"] for n in names]
    ticks = [t for t in (2, 4, 8, 16, 32, 64, 128, 256, 512) if min(lengths) / 1.5 <= t <= max(lengths) * 1.5]
    ax.set(xscale="log", xlabel="tokens per chunk (mean)", ylabel="VRR(0.02)", title="fidelity vs length")
    ax.minorticks_off()
    ax.set_xticks(ticks, [str(t) for t in ticks])
    save(fig, "tokens_vs_vrr.png", "Tokens per chunk vs VRR (Fig. 6b)")

    # throughput, log-scale bars (Fig. 6d-e)
    fig, axes = plt.subplots(1, 2, figsize=(max(10, 1.4 * len(names)), 4))
    panels = ((axes[0], "encode_chunks_per_s", "encode"), (axes[1], "decode_chunks_per_s", "decode"))
    for ax, key, title in panels:
        keys = sorted({k for n in names for k in toks[n][key] if not k.endswith("_steps1")},
                      key=lambda k: (k.count("_"), len(k), k))  # "_steps1" repeats the 1-step "batch{B}"
        width = 0.8 / max(len(keys), 1)
        for j, k in enumerate(keys):
            xs = [i + j * width for i, n in enumerate(names) if k in toks[n][key]]
            ys = [toks[n][key][k] for n in names if k in toks[n][key]]
            ax.bar(xs, ys, width=width, label=k)
        ax.set_xticks([i + 0.4 - width / 2 for i in range(len(names))], names, rotation=30, fontsize=8)
        ax.set(yscale="log", ylabel="chunks / s",
               title=f"{title} throughput ({result['machine']['torch_threads']} thread(s))")
        ax.legend(fontsize=7)
    save(fig, "throughput.png", "Encode / decode throughput (Fig. 6d-e)")

    # decodability under token errors
    fig, axes = plt.subplots(1, 2, figsize=(max(10, 1.4 * len(names)), 4), sharey=True)
    rows = ("clean", *CORRUPTIONS)
    width = 0.8 / len(rows)
    for ax, mode in zip(axes, DECODE_MODES, strict=True):
        for j, kind in enumerate(rows):
            ax.bar([i + j * width for i in range(len(names))],
                   [toks[n]["decodability_detail"][mode][kind]["valid_fraction"] for n in names],
                   width=width, label=kind)
        ax.set_xticks([i + 0.4 - width / 2 for i in range(len(names))], names, rotation=30, fontsize=8)
        ax.set(ylim=(0, 1.18), ylabel="fraction decoded to a valid [H, D] chunk",
               title=f"decodability ({mode})")
        ax.legend(fontsize=7, loc="upper center", ncol=len(rows))
    save(fig, "decodability.png", "Decodability under token errors")

    # prefix decoding
    pre = [n for n in names if "prefix" in toks[n]]
    if pre:
        fig, ax = plt.subplots(figsize=(6, 4))
        for n in pre:
            pr = toks[n]["prefix"]
            ax.plot(pr["k"], pr["mse"], marker="o", ms=3, color=colors[n], label=n)
        ax.set(yscale="log", xlabel="tokens kept k", ylabel="MSE (normalized)", title="prefix decoding")
        ax.legend(fontsize=7)
        save(fig, "prefix.png", "Prefix decoding: error vs tokens kept")

    # token-budget sweep
    if result.get("sweep"):
        sw = result["sweep"]
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.8))
        ks = [r["num_tokens"] for r in sw]
        axes[0].plot(ks, [r["mse"] for r in sw], marker="o")
        axes[0].set(xscale="log", xlabel="K", ylabel="MSE (normalized)", title="CATok: error vs K")
        axes[1].plot(ks, [r["vrr_x_cr"] for r in sw], marker="o", label="VRR x CR")
        axes[1].plot(ks, [r["vrr"] for r in sw], marker="s", label="VRR(0.02)")
        axes[1].set(xscale="log", xlabel="K", title="CATok: VRR(0.02) and VRR x CR vs K")
        axes[1].legend(fontsize=7)
        for ax in axes:
            ax.minorticks_off()
            ax.set_xticks(ks, [str(k) for k in ks])
        save(fig, "sweep.png", "Token-budget sweep (CATok)")
    return files


def _f(v: Any, fmt: str = ".3f") -> str:
    return "n/a" if v is None else format(v, fmt)


def results_markdown(result: dict) -> str:
    toks, d, sp = result["tokenizers"], result["data"], result["split"]
    v, m = result["versions"], result["machine"]
    lines = [f"# Tokenizer benchmark on `{d['spec']}`", "",
             "Every number below was measured in this run (`catok bench`).", "",
             f"- **Data**: `{d['source']}`: {d['episodes']} episodes, {d['steps']} steps, "
             f"{d['action_dim']}-D actions"
             + (f", {d['tasks']} tasks" if "tasks" in d else "") + ".",
             f"- **Split**: seeded episode split (seed {sp['seed']}, {sp['val_fraction']:.0%} held out, "
             f"the split `catok train` makes): {sp['train_episodes']} training episodes "
             f"({sp['train_chunks']} chunks), {sp['val_episodes']} held-out episodes ({sp['val_chunks']} "
             f"chunks, {sp['val_chunks_scored']} scored); "
             f"H = {result['horizon']}, stride {sp['stride']}.",
             f"- **Budgets**: {result['budget_minutes']:g} wall-clock minutes per learned tokenizer "
             f"(OAT, CATok variants)"
             + (f", at most {result['step_cap']} steps" if result["step_cap"] else "")
             + f"; CATok variants use the `{result['preset']}` preset; BIN and FAST fit in seconds.",
             f"- **Units**: one q01/q99 normalizer fitted on the training chunks' rows scores every "
             f"tokenizer (target clipped to [-1, 1], prediction not). VRR = fraction of chunks with "
             f"||A_hat - A||_2 / H < sigma; CR = H x D / mean tokens per chunk; CATok decodes with "
             f"{result['decode_steps'][0]} flow step(s) unless stated.",
             f"- **Machine**: {m['platform']}, {m['cpu_count']} CPUs, {m['torch_threads']} torch thread(s)"
             + (f", GPU {m['gpu']}" if "gpu" in m else "")
             + (f", load average {m['load_average_at_end'][0]:.1f} at the end (other processes share the "
                f"machine: timings and the work done in a wall-clock budget depend on it)"
                if m.get("load_average_at_end") else "")
             + f"; python {m['python']}; "
             + ", ".join(f"{k} {val}" for k, val in v.items() if val) + ".", ""]
    loaded = {n: r["fit"]["loaded_from"] for n, r in toks.items() if not r["fit"]["fitted_here"]}
    if loaded:
        listing = "; ".join(f"`{n}` from `{f}`" for n, f in loaded.items())
        lines += [f"Loaded, not trained in this run: {listing}.", ""]
    sig = result["sigmas"]
    lines += ["## Fidelity and compression (Figure 6 a-c)", "",
              "| tokenizer | tokens/chunk mean (max) | CR | MSE | MAE | MSE raw | "
              + " | ".join(f"VRR@{s}" for s in sig) + " | VRR x CR | fit |",
              "|---|---|---|---|---|---|" + "---|" * len(sig) + "---|---|"]
    for n, r in toks.items():
        fit = r["fit"]
        rec = training_record(fit)
        how = "" if rec is None else (f"{rec['seconds']:.0f} s"
                                      + (f", {rec['steps']} steps" if rec.get("steps") else ""))
        if not fit["fitted_here"]:
            how = "loaded" + (f" (trained by an earlier `catok bench`: {how})" if how else "")
        lines.append(f"| {n} | {r['tokens_per_chunk_mean']:.1f} ({r['tokens_per_chunk_max']}) | "
                     f"{r['cr']:.2f} | {r['mse']:.2e} | {r['mae']:.4f} | {r['mse_raw']:.2e} | "
                     + " | ".join(f"{r['vrr'][s]:.3f}" for s in sig) + f" | {r['vrr_x_cr']:.2f} | {how} |")
    multi = [(n, s, b) for n, r in toks.items() if len(r["by_decode_steps"]) > 1
             for s, b in r["by_decode_steps"].items()]
    if multi:
        lines += ["", "Flow decoders at each number of decode steps:", "",
                  "| tokenizer | steps | MSE | " + " | ".join(f"VRR@{s}" for s in sig) + " |",
                  "|---|---|---|" + "---|" * len(sig)]
        lines += [f"| {n} | {s} | {b['mse']:.2e} | " + " | ".join(f"{b['vrr'][x]:.3f}" for x in sig) + " |"
                  for n, s, b in multi]
    fast_valid = toks.get("fast", {}).get("valid_fraction")
    if fast_valid is not None and fast_valid < 1:
        lines += ["", f"FAST (strict) decodes {fast_valid:.1%} of the *clean* held-out sequences; the rest "
                      f"are the zeros fallback and are scored as such."]
    lines += ["", f"## Throughput (chunks/s, {m['torch_threads']} thread(s); Figure 6 d-e)", "",
              "Raw-unit API (normalization included); decode at 1 flow step unless the column says "
              "10 steps.", "",
              "| tokenizer | " + " | ".join(f"encode {b}" for b in result["throughput_batches"])
              + " | " + " | ".join(f"decode {b}" for b in result["throughput_batches"])
              + " | decode, 10 steps |", "|---|" + "---|" * (2 * len(result["throughput_batches"]) + 1)]
    batches = result["throughput_batches"]
    for n, r in toks.items():
        enc, dec = r["encode_chunks_per_s"], r["decode_chunks_per_s"]
        ten = ", ".join(f"{k.split('_')[0]} {val:,.0f}" for k, val in dec.items() if k.endswith("_steps10"))
        lines.append(f"| {n} | " + " | ".join(f"{enc[f'batch{b}']:,.0f}" for b in batches)
                     + " | " + " | ".join(f"{dec[f'batch{b}']:,.0f}" for b in batches) + f" | {ten or '-'} |")
    lines += ["", "## Decodability under token errors", "",
              "Fraction of corrupted held-out sequences that decode to a valid [H, D] chunk, and the MSE "
              "(normalized, vs the ground-truth chunk) of those that do. `drop_last` removes the last id; "
              "a fixed-length decoder always receives K ids, so there the dropped position is filled with a "
              "random valid id. `replace_one`: one random position gets a random different id. `random`: "
              "all ids random, of the clean sequence's length. Seeded.", "",
              "| tokenizer | mode | clean | drop_last | replace_one | random |", "|---|---|---|---|---|---|"]
    for n, r in toks.items():
        for mode in DECODE_MODES:
            det = r["decodability_detail"][mode]
            cells = [f"{det[k]['valid_fraction']:.3f} (MSE {_f(det[k]['mse_valid'], '.2e')})"
                     for k in ("clean", *CORRUPTIONS)]
            lines.append(f"| {n} | {mode} | " + " | ".join(cells) + " |")
    pre = {n: r["prefix"] for n, r in toks.items() if "prefix" in r}
    if pre:
        lines += ["", "## Prefix decoding (ordered tokenizers)", "",
                  "MSE (normalized) decoding from the first k tokens only (OAT: the rest are its mask token; "
                  "CATok: zero embeddings).", ""]
        for n, pr in pre.items():
            errs = ", ".join(f"k={k}: {e:.2e}" for k, e in zip(pr["k"], pr["mse"], strict=True))
            lines.append(f"- `{n}`: {errs}")
    if result.get("sweep"):
        lines += ["", "## Token-budget sweep (CATok, same budget)", "",
                  "| K | name | CR | MSE | VRR@0.02 | VRR x CR | steps |", "|---|---|---|---|---|---|---|"]
        lines += [f"| {r['num_tokens']} | {r['name']} | {r['cr']:.2f} | {r['mse']:.2e} | {r['vrr']:.3f} | "
                  f"{r['vrr_x_cr']:.2f} | {r['fit_steps']} |" for r in result["sweep"]]
    if result.get("targets"):
        lines += ["", "## Targets of the issue", "", "| tokenizer | target | measured | met |",
                  "|---|---|---|---|"]
        lines += [f"| {t['tokenizer']} | {t['target']} | {t['measured']} | {'yes' if t['met'] else 'no'} |"
                  for t in result["targets"]]
    lines += ["", f"Total run time {result['total_seconds'] / 60:.1f} min.", ""]
    for title, path in result.get("figures", {}).items():
        lines += [f"## {title}", "", f"![{title}]({path})", ""]
    return "\n".join(lines)


# ---- command line ----------------------------------------------------------------------------------
def _ints(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError as e:
        raise ValueError(f"expected comma-separated ints, got {text!r}") from e


def cmd_bench(args: argparse.Namespace) -> int:
    if args.threads:
        torch.set_num_threads(args.threads)
    result = run_bench(
        args.data, args.tokenizers, args.out, budget_minutes=args.budget_minutes, steps=args.steps,
        sweep_k=_ints(args.sweep_k), preset=args.preset, horizon=args.horizon, val_fraction=args.val_fraction,
        seed=args.seed, decode_steps=_ints(args.decode_steps), max_eval_chunks=args.max_eval_chunks,
        max_corrupt_chunks=args.max_corrupt_chunks, max_prefix_chunks=args.max_prefix_chunks,
        save_tokenizers=args.save_tokenizers, plots=not args.no_plots, progress=not args.no_progress)
    print(f"{'tokenizer':12s} {'tokens':>7s} {'CR':>6s} {'MSE':>9s} {'VRR@.02':>8s} {'VRRxCR':>7s} "
          f"{'dec256/s':>9s}  decodability (strict: drop_last, replace_one, random)")
    for name, r in result["tokenizers"].items():
        dec = r["decodability"]
        print(f"{name:12s} {r['tokens_per_chunk_mean']:7.1f} {r['cr']:6.2f} {r['mse']:9.2e} "
              f"{r['vrr']['0.02']:8.3f} {r['vrr_x_cr']:7.2f} "
              f"{r['decode_chunks_per_s'].get('batch256', float('nan')):9,.0f}  "
              + ", ".join(f"{dec[k]:.2f}" for k in CORRUPTIONS))
    for t in result["targets"]:
        print(f"[{'met' if t['met'] else 'NOT met'}] {t['tokenizer']}: {t['target']}: {t['measured']}")
    print(f"wrote {args.out}/results.json, results.md and figures")
    return 0


def add_bench_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``bench`` sub-command to the ``catok`` parser's sub-parsers."""
    b = sub.add_parser("bench", help="benchmark tokenizers on the same split: fidelity, speed, decodability",
                       description="Fit or train each tokenizer on the same training episodes with the same "
                                   "budget, score all on the same held-out episodes; writes "
                                   "OUT/results.json, results.md and PNG figures.")
    b.add_argument("--data", required=True, help="a path or a bundled name (metaworld-mt10)")
    b.add_argument("--tokenizers", default="bin,fast,oat,catok",
                   help=f"comma-separated: registry names ({', '.join(TOKENIZERS)}), catok-kN (CATok with "
                        f"K=N tokens) or NAME=FOLDER to load one trained elsewhere")
    b.add_argument("--out", required=True, help="output folder")
    b.add_argument("--budget-minutes", type=float, default=4.0, help="training budget per learned tokenizer")
    b.add_argument("--steps", type=int, help="optional step cap of the learned tokenizers")
    b.add_argument("--sweep-k", default="",
                   help="token-budget sweep: extra CATok runs with these K, e.g. 8,32")
    b.add_argument("--preset", default="small", help="CATok preset of the CATok variants")
    b.add_argument("--horizon", type=int, help="H (default: the preset's)")
    b.add_argument("--val-fraction", type=float, default=0.1)
    b.add_argument("--seed", type=int, default=0, help="split, training and corruption seed")
    b.add_argument("--decode-steps", default="1,10", help="flow steps; the first is the headline decode")
    b.add_argument("--max-eval-chunks", type=int, default=0, help="held-out chunks scored (0: all)")
    b.add_argument("--max-corrupt-chunks", type=int, default=1024, help="chunks of the decodability test")
    b.add_argument("--max-prefix-chunks", type=int, default=1024, help="chunks of the prefix-decoding curve")
    b.add_argument("--save-tokenizers", help="save every fitted tokenizer to DIR/NAME")
    b.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    b.add_argument("--no-plots", action="store_true")
    b.add_argument("--no-progress", action="store_true")
    b.set_defaults(fn=cmd_bench)
    return b
