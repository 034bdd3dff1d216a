"""The default tokenizer sizes itself from the data: the number of tokens K, chosen on validation.

``catok train`` with no preset and no K (``--num-tokens auto``) calls :func:`choose_num_tokens`
before step 1. On the training episodes it fits FAST (the baseline a user would otherwise run first)
and, for each candidate K, the linear code the default starts from (principal components on an
allocated grid, ``small-lin``; nothing is trained by gradient, so a candidate costs seconds). Both
are scored on the validation episodes, in the units every benchmark scores in (the q01/q99
normalizer of the training rows, target clipped to [-1, 1]). The smallest K whose VRR@0.02 and
VRR@0.05 reach the target is kept; the target is FAST's own figures on the same chunks unless
``target_vrr`` is given. Where no K up to the cap reaches it (held-out chunks beyond the training
range, for instance), the smallest K within ``PLATEAU`` of the best figure is kept, and the choice
says so.

The default chooses the vocabulary too (``vocab_sizes=VOCAB_SIZES``; ``--codebook-size auto``,
the default where no preset, K or codebook size is given): the smallest of ``VOCAB_SIZES`` whose
linear start with the cap's K comes within ``VOCAB_PLATEAU`` of the target, else the largest; K is
then chosen for it as above. A small policy learns a small vocabulary best (its embedding and
output layers are most of its parameters, and every id needs examples): on MT10 the default with
256 codes succeeds in closed loop in more episodes than with 1024 or 4096 (docs/recipe.md, "The
vocabulary"). A smaller vocabulary that does not come near the target costs one fit.

With few demonstrations one held-out episode is too few to choose on: where the validation split
has fewer than ``MIN_VAL_EPISODES`` episodes, the choice is cross-validated instead, over
``MAX_FOLDS`` folds of all the episodes (each scored by FAST and the linear code fitted on the
others, the predictions of every fold pooled), so that the target and the candidates are judged on
every episode rather than on one that may be easier or harder than the rest.

The ids are the linear start's and training only adds the decoder network's correction to its
decode, so the start's figures are a conservative estimate of the trained tokenizer's. The choice, with its
candidates and reasons, is returned as a dict that ``catok train`` prints, saves as ``sizing.json``
beside the weights and puts on the model card.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable

import numpy as np
import torch

from . import metrics

logger = logging.getLogger(__name__)

SIGMAS = (0.02, 0.05)
# A candidate within this of the best VRR seen counts as reaching the plateau (one chunk in 500).
PLATEAU = 0.002
# ... and within this fraction of its 99th-percentile chunk error.
PLATEAU_P99 = 0.05
MIN_TOKENS = 2
MAX_TOKENS = 128
# Cap on the candidates, as a multiple of FAST's mean tokens per chunk.
CAP_OVER_FAST = 2.0
# At most this many validation chunks are scored per candidate (evenly spaced).
MAX_VAL_CHUNKS = 4096
# Fewer held-out episodes than this: K is chosen by cross-validation over up to MAX_FOLDS folds.
MIN_VAL_EPISODES = 3
MAX_FOLDS = 5
# The vocabularies the default (and ``--codebook-size auto``) chooses from, smallest first.
VOCAB_SIZES = (256, 1024, 4096)
# A smaller vocabulary is kept where its linear start with the cap's K comes within this of the
# target VRRs (one chunk in 200): on MT10 the 256-code default, 0.004 short at the cap, succeeds in
# closed loop in more episodes than with 1024 or 4096 codes (docs/recipe.md, "The vocabulary").
VOCAB_PLATEAU = 0.005


def _score(pred: np.ndarray, gt: np.ndarray) -> dict:
    out = metrics.reconstruction_metrics(pred, gt, SIGMAS)
    errors = metrics.chunk_errors(pred, gt)
    return {"vrr@0.02": float(out["vrr"]["0.02"]), "vrr@0.05": float(out["vrr"]["0.05"]),
            "mse": float(out["mse"]), "p99_chunk_error": float(np.quantile(errors, 0.99))}


def fast_reference(folds, normalize: Callable[[np.ndarray], np.ndarray]) -> dict:
    """FAST (default scale and vocabulary) fitted on the training chunks of each (train, val) fold,
    scored on the validation chunks of all folds together: VRR@0.02, VRR@0.05, MSE, p99 chunk error
    and its mean tokens per chunk (relaxed decode, as lerobot)."""
    from .baselines.fast import FASTTokenizer

    preds, gts, lengths = [], [], []
    for train_raw, val_raw in folds:
        horizon, dim = train_raw.shape[1:]
        fast = FASTTokenizer(horizon, dim).fit(train_raw)
        ids = fast.encode(val_raw)
        decoded = fast.decode_with_validity(ids, mode="relaxed").actions
        preds.append(normalize(np.asarray(decoded, np.float32)))
        gts.append(np.clip(normalize(val_raw), -1.0, 1.0))
        lengths += [len(s) for s in ids]
    return {**_score(np.concatenate(preds), np.concatenate(gts)), "tokens_per_chunk": float(np.mean(lengths))}


def linear_start_score(model_config, num_tokens: int, folds, discrete_dims, margin: float) -> dict:
    """The linear code (``catok.lincode``) of ``model_config`` with ``num_tokens`` tokens, fitted on
    the training chunks of each (train, val) fold of normalized chunks and scored on the validation
    chunks of all folds together: what the default decodes before its first training step (the flow
    network's output starts at zero)."""
    from .lincode import LinearCode, fit_linear_code

    cfg = model_config.with_num_tokens(num_tokens)
    q = cfg.quantizer
    preds, gts = [], []
    for x_train, x_val in folds:
        state = fit_linear_code(x_train, num_tokens, q.code_dim, q.codebook_size, discrete_dims, margin,
                                coarse_tokens=q.coarse_tokens)
        code = LinearCode(cfg, state)
        with torch.no_grad():
            ids = code(x_val).indices
            preds.append(code.write_patterns(code.read(code.values(ids), None), ids, None).numpy())
        gts.append(x_val.clamp(-1, 1).numpy())
    return _score(np.concatenate(preds), np.concatenate(gts))


def _meets(score: dict, target: dict) -> bool:
    """Every VRR at least the target's and, where the target names one, the 99th-percentile chunk
    error at most the target's."""
    ok = all(score[f"vrr@{s}"] >= target[f"vrr@{s}"] for s in SIGMAS)
    return ok and score["p99_chunk_error"] <= target.get("p99_chunk_error", math.inf)


def search_smallest(evaluate: Callable[[int], dict], target: dict, low: int, high: int
                    ) -> tuple[int, dict, str]:
    """The smallest K in [low, high] whose score meets ``target``, by bisection over K (the linear
    start's precision grows with K); where ``high`` does not meet it, the smallest K within
    ``PLATEAU`` of ``high``'s figures. Returns (K, {K: score} of every candidate tried, reason)."""
    tried: dict[int, dict] = {}

    def at(k: int) -> dict:
        if k not in tried:
            tried[k] = evaluate(k)
        return tried[k]

    goal, reason = target, "the smallest K that reaches the target"
    if not _meets(at(high), target):
        best = at(high)
        goal = {f"vrr@{s}": best[f"vrr@{s}"] - PLATEAU for s in SIGMAS}
        if "p99_chunk_error" in target:
            goal["p99_chunk_error"] = best["p99_chunk_error"] * (1 + PLATEAU_P99)
        reason = (f"no K up to {high} reaches the target (at K={high}: VRR@0.02 {best['vrr@0.02']:.3f}, "
                  f"VRR@0.05 {best['vrr@0.05']:.3f}); the smallest K within {PLATEAU} of that plateau")
    lo, hi = low, high
    while lo < hi:
        mid = (lo + hi) // 2
        if _meets(at(mid), goal):
            hi = mid
        else:
            lo = mid + 1
    return hi, dict(sorted(tried.items())), reason


def _evenly(a: np.ndarray, n: int) -> np.ndarray:
    return np.asarray(a, np.float32)[np.linspace(0, len(a) - 1, min(n, len(a))).astype(np.int64)]


def choose_num_tokens(model_config, train_raw: np.ndarray | None, val_raw: np.ndarray | None, normalizer, *,
                      discrete_dims=(), margin: float = 0.0, target_vrr: float | None = None,
                      max_tokens: int | None = None, train_chunks: int = 20_000, folds=None,
                      vocab_sizes=None) -> dict:
    """Choose K for ``model_config`` (a linear-code config) from raw training and validation chunks
    (N, H, D), or from ``folds``, a list of (raw training, raw validation) pairs whose validation
    chunks are pooled (cross-validation; ``train_raw`` and ``val_raw`` are then None); see the module
    docstring. ``target_vrr`` sets both VRR@0.02 and VRR@0.05 targets; ``max_tokens`` caps the
    candidates; ``vocab_sizes`` (codebook sizes, e.g. ``VOCAB_SIZES``) chooses the vocabulary too,
    None keeps the config's. Returns the choice as a JSON-ready dict (``codebook_size`` the
    vocabulary chosen or kept)."""
    folds = [(train_raw, val_raw)] if folds is None else list(folds)
    if not folds or any(v is None or len(v) == 0 for _, v in folds):
        raise ValueError("choosing K needs validation chunks: the split holds out no episode "
                         "(val_fraction 0 or too few episodes); give --num-tokens K instead")
    if target_vrr is not None and not (isinstance(target_vrr, int | float) and 0.0 < target_vrr <= 1.0):
        raise ValueError(f"target_vrr must be in (0, 1], got {target_vrr!r}")
    t0 = time.perf_counter()
    folds = [(_evenly(t, train_chunks), _evenly(v, MAX_VAL_CHUNKS // len(folds))) for t, v in folds]

    def normalize(a: np.ndarray) -> np.ndarray:
        return normalizer.normalize(torch.from_numpy(np.asarray(a, np.float32))).numpy()

    fast = fast_reference(folds, normalize)
    if target_vrr is None:
        target, source = {f"vrr@{s}": fast[f"vrr@{s}"] for s in SIGMAS}, "FAST on the validation chunks"
    else:
        target, source = {f"vrr@{s}": float(target_vrr) for s in SIGMAS}, "--target-vrr"
    cap = MAX_TOKENS if max_tokens is None else int(max_tokens)
    if cap < MIN_TOKENS:
        raise ValueError(f"max_tokens must be >= {MIN_TOKENS}, got {max_tokens!r}")
    high = min(cap, max(MIN_TOKENS + 1, math.ceil(CAP_OVER_FAST * fast["tokens_per_chunk"])))
    low = MIN_TOKENS + (1 if discrete_dims else 0)  # the pattern token takes one of them
    high = max(high, low)
    x_folds = [(torch.from_numpy(normalize(t)), torch.from_numpy(normalize(v))) for t, v in folds]
    sizes = _vocab_candidates(vocab_sizes, model_config.quantizer.codebook_size)
    # A smaller vocabulary is kept where its linear start at the cap comes within VOCAB_PLATEAU of
    # the target (one chunk in 200); K is then chosen for it as for a given vocabulary.
    near = {key: (value - VOCAB_PLATEAU if key.startswith("vrr@") else value) for key, value in target.items()}
    vocabulary, rejected = [], []
    for i, size in enumerate(sizes):
        cfg = model_config.replace(quantizer=dataclasses.replace(model_config.quantizer, codebook_size=size))

        scores: dict[int, dict] = {}  # the cap's score is not fitted again by the search

        def evaluate(n, cfg=cfg, scores=scores):
            if n not in scores:
                scores[n] = linear_start_score(cfg, n, x_folds, discrete_dims, margin)
            return scores[n]

        if i < len(sizes) - 1:
            at_cap = evaluate(high)
            vocabulary.append({"codebook_size": size, "near_target": _meets(at_cap, near),
                               "at_cap": {"num_tokens": high, **at_cap}})
            if not _meets(at_cap, near):
                rejected.append(size)
                continue
        k, tried, reason = search_smallest(evaluate, target, low, high)
        break
    if vocab_sizes is None:
        vocab_reason = f"{size} codes, as given"
    elif size == sizes[-1] and not _meets(tried[high], near):
        vocab_reason = f"{size} codes: the largest of {list(sizes)}; with none does a K up to {high} reach the target"
    else:
        vocab_reason = (f"{size} codes: the smallest of {list(sizes)} with which K={high} comes "
                        f"within {VOCAB_PLATEAU} of the target")
        if rejected:
            vocab_reason += f" ({', '.join(map(str, rejected))} do not)"
    chosen = tried[k]
    below_fast = k < fast["tokens_per_chunk"]
    choice = {
        "num_tokens": k,
        "codebook_size": size,
        "vocabulary_reason": vocab_reason,
        "vocabulary_candidates": vocabulary,
        "reason": reason,
        "target": {**target, "source": source},
        "fast": fast,
        "linear_start": chosen,
        "fewer_tokens_than_fast": bool(below_fast),
        "candidates": [{"num_tokens": n, **s} for n, s in tried.items()],
        "search_range": [low, high],
        "val_chunks": sum(len(v) for _, v in folds),
        "train_chunks": sum(len(t) for t, _ in folds) // len(folds),
        "folds": len(folds),
        "seconds": time.perf_counter() - t0,
    }
    logger.info("sizing: K=%d, %s (%s) in %.1f s", k, vocab_reason, reason, choice["seconds"])
    return choice


def _vocab_candidates(vocab_sizes, given: int) -> tuple[int, ...]:
    """The codebook sizes to try, smallest first (``(given,)`` where ``vocab_sizes`` is None)."""
    if vocab_sizes is None:
        return (int(given),)
    sizes = tuple(sorted({int(v) for v in vocab_sizes}))
    if not sizes or any(v < 2 for v in sizes):
        raise ValueError(f"vocab_sizes must be codebook sizes >= 2, got {vocab_sizes!r}")
    return sizes


def describe(choice: dict) -> str:
    """One paragraph for the console and the model card."""
    f, s, t = choice["fast"], choice["linear_start"], choice["target"]
    folds = choice.get("folds", 1)
    vocab = f" of {choice['codebook_size']} codes ({choice['vocabulary_reason']})" if "codebook_size" in choice else ""
    return (
        f"K={choice['num_tokens']} tokens per chunk{vocab}, chosen on {choice['val_chunks']} validation chunks"
        + (f" ({folds} cross-validation folds of the episodes)" if folds > 1 else "")
        + f" in {choice['seconds']:.1f} s: {choice['reason']}. Target VRR@0.02 {t['vrr@0.02']:.3f} and "
        f"VRR@0.05 {t['vrr@0.05']:.3f} ({t['source']}); the linear start reaches {s['vrr@0.02']:.3f} / "
        f"{s['vrr@0.05']:.3f} (99th-percentile chunk error {s['p99_chunk_error']:.4f}), FAST "
        f"{f['vrr@0.02']:.3f} / {f['vrr@0.05']:.3f} ({f['p99_chunk_error']:.4f}) with "
        f"{f['tokens_per_chunk']:.1f} tokens per chunk. Candidates tried: "
        + ", ".join(f"K={c['num_tokens']} {c['vrr@0.02']:.3f}" for c in choice["candidates"]) + "."
    )


SIZING_NAME = "sizing.json"  # how K was chosen, beside the tokenizer's config.json
DEFAULT_PRESET = "small-lin"


def parse_num_tokens(value) -> int | str | None:
    """``--num-tokens``: None (not given), ``"auto"``, or a positive int; anything else is refused."""
    if value is None or value == "auto":
        return value
    k = int(value) if isinstance(value, str) and value.strip().isdigit() else value
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"num_tokens must be a positive integer or 'auto', got {value!r}")
    return k


def episode_folds(data, episodes, horizon: int, stride: int = 1, seed: int = 0, folds: int = MAX_FOLDS,
                  sample: int = 20_000) -> list[tuple[np.ndarray, np.ndarray]]:
    """Cross-validation folds of whole ``episodes`` of ``data``: a seeded permutation cut into
    min(``folds``, episodes) groups, each fold (raw chunks of the other groups, raw chunks of the
    group); at most ``sample`` training chunks per fold (evenly spaced)."""
    from .data import ChunkDataset

    ids = np.random.default_rng(seed).permutation(np.asarray(episodes, np.int64))
    out = []
    for group in np.array_split(ids, min(folds, len(ids))):
        rest = np.sort(np.setdiff1d(ids, group))
        tr = ChunkDataset(data, rest, horizon, stride)
        va = ChunkDataset(data, np.sort(group), horizon, stride)
        if len(tr) and len(va):
            out.append((tr.chunks(np.linspace(0, len(tr) - 1, min(sample, len(tr))).astype(np.int64)),
                        va.chunks()))
    return out


def _folds_for(train_chunks, val_chunks, sample: int):
    """Cross-validation folds where ``train_chunks`` and ``val_chunks`` are chunk datasets of the
    same episodes data and the validation split holds fewer than ``MIN_VAL_EPISODES`` episodes
    (else None)."""
    from .data import ChunkDataset

    if not (isinstance(train_chunks, ChunkDataset) and isinstance(val_chunks, ChunkDataset)):
        return None
    if val_chunks.data is not train_chunks.data or len(val_chunks.episodes) >= MIN_VAL_EPISODES:
        return None
    episodes = np.concatenate([train_chunks.episodes, val_chunks.episodes])
    if len(episodes) < 3:
        return None
    folds = episode_folds(train_chunks.data, episodes, train_chunks.horizon, train_chunks.stride,
                          sample=sample)
    return folds if len(folds) >= 2 else None


def size_config(model_config, train_chunks, val_chunks, normalizer, *, margin: float,
                target_vrr: float | None = None, max_tokens: int | None = None, sample: int = 20_000,
                vocab_sizes=None):
    """``model_config`` with K, and the vocabulary unless ``vocab_sizes`` is None (a codebook size
    the user gave), chosen by :func:`choose_num_tokens` on ``train_chunks`` and
    ``val_chunks`` (datasets with ``len`` and ``chunks(idx)``, or raw arrays), and the choice. Chunk
    datasets whose validation split holds fewer than ``MIN_VAL_EPISODES`` episodes are sized by
    cross-validation over all their episodes (:func:`episode_folds`)."""
    if model_config.quantizer.kind != "linear":
        raise ValueError("--num-tokens auto sizes the linear code path (the default, "
                         f"{DEFAULT_PRESET!r}); this config has "
                         f"quantizer.kind={model_config.quantizer.kind!r}: "
                         "give --num-tokens K, or leave the preset out")

    def rows(ds, n):
        if isinstance(ds, np.ndarray):
            return ds
        return ds.chunks(np.linspace(0, len(ds) - 1, min(n, len(ds))).astype(np.int64))

    if val_chunks is None or len(val_chunks) == 0:
        raise ValueError("--num-tokens auto chooses K on validation episodes, and this split holds none "
                         "out (val_fraction 0, or too few episodes); give --num-tokens K")
    kwargs = dict(discrete_dims=normalizer.discrete_dims, margin=margin, target_vrr=target_vrr,
                  max_tokens=max_tokens, vocab_sizes=vocab_sizes)
    folds = _folds_for(train_chunks, val_chunks, sample)
    if folds is not None:
        choice = choose_num_tokens(model_config, None, None, normalizer, folds=folds, **kwargs)
    else:
        choice = choose_num_tokens(model_config, rows(train_chunks, sample), rows(val_chunks, MAX_VAL_CHUNKS),
                                   normalizer, **kwargs)
    quantizer = dataclasses.replace(model_config.quantizer, codebook_size=choice["codebook_size"])
    return model_config.replace(quantizer=quantizer).with_num_tokens(choice["num_tokens"]), choice


def size_on_chunks(model_config, chunks: np.ndarray, normalizer, *, margin: float,
                   val_fraction: float = 0.1, target_vrr: float | None = None, vocab_sizes=None):
    """:func:`size_config` on in-memory raw chunks (N, H, D) with no episode split: K is chosen on
    their last ``val_fraction`` (consecutive chunks, so mostly other episodes than the rest)."""
    cut = len(chunks) - max(1, int(round(val_fraction * len(chunks))))
    if cut < 2:
        raise ValueError(f"choosing K needs more than {len(chunks)} training chunks; give num_tokens=K")
    config, choice = size_config(model_config, chunks[:cut], chunks[cut:], normalizer, margin=margin,
                                 target_vrr=target_vrr, vocab_sizes=vocab_sizes)
    logger.info("num_tokens auto: %s", describe(choice))
    return config, choice


def card_lines(choice: dict | None) -> list[str]:
    """The model card's section on how K was chosen (empty when it was given)."""
    if not choice:
        return []
    return ["## How K was chosen", "", describe(choice) + f" The whole choice is in `{SIZING_NAME}`.", ""]


def suggested_codebook_size(num_rows: int, horizon: int, num_tokens: int, floor: int = 64) -> int:
    """The capacity rule: at most one code per token vector of the non-overlapping training chunks.

    C_max = (rows / H) * K, rounded down to a power of two (at least ``floor``). A codebook far
    larger than that cannot be filled by the data; most entries stay dead or are restarted forever.
    """
    budget = max(int(num_rows // max(horizon, 1)) * num_tokens, 1)
    return max(floor, 2 ** int(math.floor(math.log2(budget))))


def check_capacity(config, num_rows: int) -> str | None:
    """A warning (or None) when the codebook is far too large for ``num_rows`` training steps.

    None for the grid quantizers (``kind`` "fsq" and "rfsq"): their entries are fixed, nothing has
    to fill them, and held-out chunks may use entries no training chunk did."""
    if config.quantizer.grid:
        return None
    suggested = suggested_codebook_size(num_rows, config.horizon, config.num_tokens)
    if config.quantizer.codebook_size > 2 * suggested:
        return (
            f"codebook_size {config.quantizer.codebook_size} is far too large for {num_rows} training steps "
            f"(about {num_rows // config.horizon} non-overlapping chunks x K={config.num_tokens} token "
            f"vectors); the capacity rule suggests at most {suggested} (catok train --codebook-size auto)"
        )
    return None


def resolve_num_tokens(model_config, num_tokens, target_vrr, out, resume, train_ds, val_ds, normalizer,
                       margin, vocab_sizes=None):
    """(config, sizing choice or None) for ``num_tokens`` (None, K or "auto"; ``catok.train.train``);
    with "auto" the vocabulary is chosen too, from ``vocab_sizes`` (None: the config's)."""
    from .config import CATokConfig
    from .loop import open_checkpoint

    num_tokens = parse_num_tokens(num_tokens)
    if num_tokens is None:
        return model_config, None
    if num_tokens != "auto":
        return model_config.with_num_tokens(num_tokens), None
    if resume:  # the checkpoint's K and choice
        folder, _ = open_checkpoint(out)
        saved = CATokConfig.from_dict(json.loads((folder / "config.json").read_text()))
        choice_file = folder / SIZING_NAME
        choice = json.loads(choice_file.read_text()) if choice_file.is_file() else None
        quantizer = dataclasses.replace(model_config.quantizer, codebook_size=saved.quantizer.codebook_size)
        return model_config.replace(quantizer=quantizer).with_num_tokens(saved.num_tokens), choice
    config, choice = size_config(model_config, train_ds, val_ds, normalizer, margin=margin,
                                 target_vrr=target_vrr, vocab_sizes=vocab_sizes)
    logger.info("num_tokens auto: %s", describe(choice))
    return config, choice
