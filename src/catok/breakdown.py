"""Where a tokenizer's reconstruction errors sit: held-out chunks grouped by what they contain.

A single VRR hides which chunks fail. Every chunk is put in exactly one group, judged on its
ground truth in normalized units (q01/q99 -> [-1, 1]):

- ``step``: some dim jumps by at least ``step_threshold`` between two consecutive actions (a
  gripper that opens or closes, a controller that switches from one saturated side to the other);
- ``saturated``: no step, but some entry sits at the clip bound (``|x| >= saturation``);
- ``slow`` / ``middle`` / ``fast``: the remaining smooth chunks, split into thirds by their mean
  absolute change per step.

Axes: N chunks, H horizon, D action dims.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from . import metrics

GROUPS = ("step", "saturated", "slow", "middle", "fast")


def chunk_groups(gt: np.ndarray, step_threshold: float = 0.5, saturation: float = 0.999) -> np.ndarray:
    """The group name of every chunk of ``gt`` (N, H, D), normalized units -> (N,) array of str."""
    gt = np.asarray(gt, np.float64)
    if gt.ndim != 3 or gt.shape[1] < 2:
        raise ValueError(f"gt must be (N, H, D) chunks with H >= 2, got shape {gt.shape}")
    if not np.isfinite(gt).all():
        bad = np.argwhere(~np.isfinite(gt))[0].tolist()
        raise ValueError(f"gt holds a non-finite value ({gt[tuple(bad)]}) at chunk, step, dim {bad}")
    if not step_threshold > 0:
        raise ValueError(f"step_threshold must be positive, got {step_threshold!r}")
    delta = np.abs(np.diff(gt, axis=1))  # (N, H-1, D)
    step = delta.max(axis=(1, 2)) >= step_threshold
    saturated = ~step & (np.abs(gt).max(axis=(1, 2)) >= saturation)
    out = np.where(step, "step", np.where(saturated, "saturated", "")).astype(object)
    smooth = ~step & ~saturated
    if smooth.any():
        motion = delta.mean(axis=(1, 2))[smooth]
        lo, hi = np.quantile(motion, [1 / 3, 2 / 3])
        out[smooth] = np.where(motion <= lo, "slow", np.where(motion <= hi, "middle", "fast"))
    return out.astype(str)


def error_breakdown(
    pred: np.ndarray,
    gt: np.ndarray,
    sigma: float = 0.02,
    groups: np.ndarray | None = None,
    **group_kwargs,
) -> dict:
    """Per group: chunk count and share, VRR@sigma, median / 90th-percentile chunk error, and the
    group's share of all chunks that miss sigma; per dim: its share of the squared error.

    ``pred`` and ``gt`` are (N, H, D) chunks in the same normalized units; the chunk error is
    ``metrics.chunk_errors`` (the one VRR counts).
    """
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"pred has shape {pred.shape} but gt has {gt.shape}")
    err = metrics.chunk_errors(pred, gt)
    groups = chunk_groups(gt, **group_kwargs) if groups is None else np.asarray(groups)
    miss = ~(err < sigma)  # as VRR counts: a non-finite prediction is a miss
    rows = {}
    for g in GROUPS:
        m = groups == g
        if not m.any():
            continue
        e = err[m]
        rows[g] = {
            "chunks": int(m.sum()),
            "share": float(m.mean()),
            "vrr": float((e < sigma).mean()),
            "median_error": float(np.median(e)),
            "p90_error": float(np.quantile(e, 0.9)),
            "share_of_misses": float(miss[m].sum() / miss.sum()) if miss.any() else 0.0,
        }
    sq = ((pred - gt) ** 2).sum(axis=(0, 1))
    return {
        "sigma": float(sigma),
        "chunks": int(len(err)),
        "vrr": float((~miss).mean()),
        "error_quantiles": {q: float(np.quantile(err, float(q))) for q in ("0.5", "0.9", "0.99")},
        "groups": rows,
        "dim_share_of_squared_error": (sq / sq.sum()).tolist() if sq.sum() > 0 else [0.0] * gt.shape[2],
    }


def breakdown_markdown(results: dict[str, dict], group_order: Sequence[str] = GROUPS) -> list[str]:
    """Markdown lines: one table of VRR per group and one of each group's share of the misses."""
    names = list(results)
    if not names:
        return []
    first = results[names[0]]
    present = [g for g in group_order if any(g in r["groups"] for r in results.values())]
    sig = metrics.sigma_key(first["sigma"])
    head = "| tokenizer | all | " + " | ".join(present) + " |"
    sep = "|---" * (len(present) + 2) + "|"
    counts = " | ".join(f"{first['groups'].get(g, {}).get('chunks', 0)}" for g in present)
    lines = [f"VRR@{sig} per group (held-out chunks per group: {counts}):", "", head, sep]
    for n, r in results.items():
        cells = " | ".join(f"{r['groups'][g]['vrr']:.3f}" if g in r["groups"] else "–" for g in present)
        lines.append(f"| {n} | {r['vrr']:.3f} | {cells} |")
    lines += ["", f"Share of the chunks that miss {sig}, per group (what to fix first):", "", head, sep]
    for n, r in results.items():
        misses = round((1 - r["vrr"]) * r["chunks"])
        cells = " | ".join(
            f"{r['groups'][g]['share_of_misses']:.2f}" if g in r["groups"] else "–" for g in present
        )
        lines.append(f"| {n} | {misses} chunks | {cells} |")
    return lines
