"""``catok data info``: what is in a dataset, and what looks wrong.

Works on every format (it reads the actions in blocks of rows, so on-disk data is streamed, never
loaded whole) and on mixtures (a summary of the whole, then one per source with its weight).
Exact over all rows: count, min/max, NaN/inf rows (first one by episode and step), constant dims.
Quantiles and the outlier count use all rows up to ``max_rows`` and an evenly spread sample of
blocks beyond that.
"""

from __future__ import annotations

import numpy as np

from .episodes import EpisodeData

OUTLIER_IQR = 20.0  # |x - median| > 20 IQR counts as a huge outlier
QUANTILES = {"min": 0.0, "q01": 0.01, "q25": 0.25, "q50": 0.5, "q75": 0.75, "q99": 0.99, "max": 1.0}
BLOCK_ROWS = 1 << 18


def _scan(data: EpisodeData, max_rows: int) -> dict:
    """One pass over the actions in blocks: exact min/max/non-finite, plus a row sample for quantiles."""
    n, d = data.num_steps, data.action_dim
    lo = np.full(d, np.inf)
    hi = np.full(d, -np.inf)
    bad_rows = 0
    first_bad: int | None = None
    bad_dims = np.zeros(d, np.int64)
    blocks = list(range(0, n, BLOCK_ROWS))
    # beyond max_rows: an evenly spread sample (the same number of random rows from every block)
    per_block = max(1, max_rows // len(blocks)) if n > max_rows else None
    rng = np.random.default_rng(0)
    sample = []
    for start in blocks:
        a = np.asarray(data.actions[start:start + BLOCK_ROWS], dtype=np.float64)
        fin = np.isfinite(a)
        row_bad = ~fin.all(axis=1)
        if row_bad.any():
            bad_rows += int(row_bad.sum())
            bad_dims += (~fin).sum(axis=0)
            if first_bad is None:
                first_bad = start + int(np.flatnonzero(row_bad)[0])
        masked = np.where(fin, a, np.nan)
        with np.errstate(all="ignore"):
            if fin.any():
                lo = np.fmin(lo, np.nanmin(np.where(fin, a, np.inf), axis=0))
                hi = np.fmax(hi, np.nanmax(np.where(fin, a, -np.inf), axis=0))
        if per_block is None or per_block >= len(a):
            sample.append(masked)
        else:
            sample.append(masked[np.sort(rng.choice(len(a), per_block, replace=False))])
    return {"min": lo, "max": hi, "bad_rows": bad_rows, "first_bad": first_bad, "bad_dims": bad_dims,
            "sample": np.concatenate(sample) if sample else np.zeros((0, d)),
            "sampled": per_block is not None}


def _where(data: EpisodeData, row: int) -> str:
    ep = int(np.searchsorted(data.episode_ends, row, side="right"))
    step = row - int(data.episode_starts[ep])
    names = data.extra.get("episode_names")
    named = f" ({names[ep]})" if names is not None and ep < len(names) else ""
    return f"episode {ep}{named} step {step} (row {row})"


def summarize(data: EpisodeData, max_rows: int = 2_000_000) -> dict:
    """A JSON-able summary: counts, per-dim min/max/quantiles, episode lengths, warnings; for a
    mixture also ``sources`` (one summary per source, with its weight)."""
    n, d = data.num_steps, data.action_dim
    scan = _scan(data, max_rows)
    s = scan["sample"]
    with np.errstate(all="ignore"):
        q = np.nanquantile(s, list(QUANTILES.values()), axis=0) if len(s) else \
            np.full((len(QUANTILES), d), np.nan)
    q[0], q[-1] = np.where(np.isfinite(scan["min"]), scan["min"], np.nan), \
        np.where(np.isfinite(scan["max"]), scan["max"], np.nan)
    lengths = data.episode_lengths
    warnings = []
    if scan["bad_rows"]:
        dims = np.flatnonzero(scan["bad_dims"]).tolist()
        warnings.append(f"{scan['bad_rows']} action rows contain NaN/inf (dims {dims}; first at "
                        f"{_where(data, scan['first_bad'])})")
    for j in range(d):
        if not np.isfinite(q[0, j]):
            warnings.append(f"dim {j} has no finite values")
        elif q[0, j] == q[-1, j]:
            warnings.append(f"dim {j} is constant ({q[0, j]:g})")
        else:
            iqr = q[4, j] - q[2, j]
            if iqr > 0:
                col = s[:, j]
                k = int((np.abs(col[np.isfinite(col)] - q[3, j]) > OUTLIER_IQR * iqr).sum())
                if k:
                    where = " in the sampled rows" if scan["sampled"] else ""
                    warnings.append(f"dim {j}: {k} huge outliers{where} (> {OUTLIER_IQR:g} IQR from the "
                                    f"median; range {q[0, j]:g}..{q[-1, j]:g}, "
                                    f"q01..q99 {q[1, j]:g}..{q[5, j]:g})")
    short = int((lengths < 2).sum())
    if short:
        warnings.append(f"{short} episodes have a single step")
    info = {
        "source": data.source, "format": data.extra.get("format"), "episodes": data.num_episodes, "steps": n,
        "action_dim": d,
        "episode_length": {"min": int(lengths.min()), "p10": float(np.percentile(lengths, 10)),
                           "median": float(np.median(lengths)), "mean": float(lengths.mean()),
                           "p90": float(np.percentile(lengths, 90)), "max": int(lengths.max()),
                           "histogram": _histogram(lengths)},
        "per_dim": {name: [None if not np.isfinite(v) else float(v) for v in q[i]]
                    for i, name in enumerate(QUANTILES)},
        "quantiles_from_rows": int(len(s)),
        "warnings": warnings,
    }
    if data.task_names is not None:
        names, counts = np.unique(np.asarray(data.task_names), return_counts=True)
        info["tasks"] = {str(k): int(v) for k, v in zip(names, counts, strict=True)}
    if data.observations is not None:
        info["observation_dim"] = int(data.observations.shape[1])
    if data.is_mixture:
        subs = data.extra.get("sources") or []
        p = np.asarray(data.source_weights) / np.sum(data.source_weights)
        info["sources"] = []
        for i, name in enumerate(data.source_names):
            sub = summarize(subs[i], max_rows=max_rows) if i < len(subs) else {"source": name}
            sub.update({"name": name, "weight": float(data.source_weights[i]), "probability": float(p[i])})
            info["sources"].append(sub)
    return info


def _histogram(lengths: np.ndarray, bins: int = 10) -> dict:
    lo, hi = int(lengths.min()), int(lengths.max())
    edges = np.linspace(lo, hi + 1, min(bins, hi - lo + 1) + 1)
    counts, edges = np.histogram(lengths, bins=edges)
    return {"edges": [int(round(e)) for e in edges], "counts": counts.astype(int).tolist()}


def _fmt(v: float | None) -> str:
    return f"{'nan':>9s}" if v is None else f"{v:9.4f}"


def format_info(info: dict, indent: str = "") -> str:
    el = info["episode_length"]
    head = (f"{info['source']}" + (f" [{info['format']}]" if info.get("format") else "")
            + f": {info['episodes']} episodes, {info['steps']} steps, action dim {info['action_dim']}"
            + (f", observation dim {info['observation_dim']}" if "observation_dim" in info else ""))
    lines = [head,
             f"episode length: min {el['min']}, p10 {el['p10']:g}, median {el['median']:g}, "
             f"mean {el['mean']:.1f}, p90 {el['p90']:g}, max {el['max']}"]
    hist = el.get("histogram")
    if hist:
        top = max(hist["counts"]) or 1
        for a, b, c in zip(hist["edges"][:-1], hist["edges"][1:], hist["counts"], strict=True):
            lines.append(f"  {a:>6d}-{b - 1:<6d} {c:7d} {'#' * int(round(30 * c / top))}")
    lines.append("dim " + " ".join(f"{k:>9s}" for k in info["per_dim"]))
    for d in range(info["action_dim"]):
        lines.append(f"{d:3d} " + " ".join(_fmt(info["per_dim"][k][d]) for k in info["per_dim"]))
    if "tasks" in info:
        tasks = ", ".join(f"{k} x{v}" for k, v in info["tasks"].items())
        lines.append(f"tasks ({len(info['tasks'])}): {tasks}")
    for w in info["warnings"]:
        lines.append(f"WARNING: {w}")
    for i, sub in enumerate(info.get("sources", [])):
        lines.append("")
        lines.append(f"source {i}: {sub['name']} (weight {sub['weight']:g}, "
                     f"sampled with p={sub['probability']:.3f})")
        if "episodes" in sub:
            lines.append(format_info(sub, indent="  "))
    return "\n".join(indent + line if line else line for line in lines)
