"""``catok data info``: what is in a dataset, and what looks wrong."""

from __future__ import annotations

import numpy as np

from .episodes import EpisodeData

OUTLIER_IQR = 20.0  # |x - median| > 20 IQR counts as a huge outlier


def summarize(data: EpisodeData, max_rows: int = 2_000_000) -> dict:
    n = data.num_steps
    if n > max_rows:  # sample rows of very large data
        rows = np.sort(np.random.default_rng(0).choice(n, max_rows, replace=False))
        a = np.asarray(data.actions[rows], dtype=np.float64) if isinstance(data.actions, np.ndarray) else \
            np.stack([np.asarray(data.actions[int(r)]) for r in rows]).astype(np.float64)
    else:
        a = np.asarray(data.actions[:], dtype=np.float64)
    finite = np.isfinite(a)
    lengths = data.episode_lengths
    q = np.nanquantile(np.where(finite, a, np.nan), [0.0, 0.01, 0.25, 0.5, 0.75, 0.99, 1.0], axis=0)
    warnings = []
    bad_rows = np.flatnonzero(~finite.all(axis=1))
    if bad_rows.size:
        warnings.append(f"{bad_rows.size} action rows contain NaN/inf (first at row {int(bad_rows[0])})")
    for d in range(a.shape[1]):
        if q[1, d] == q[5, d] and q[0, d] == q[6, d]:
            warnings.append(f"dim {d} is constant ({q[0, d]:g})")
        iqr = q[4, d] - q[2, d]
        if iqr > 0:
            col = a[finite[:, d], d]
            k = int((np.abs(col - q[3, d]) > OUTLIER_IQR * iqr).sum())
            if k:
                warnings.append(f"dim {d}: {k} huge outliers (> {OUTLIER_IQR:g} IQR from the median)")
    info = {
        "source": data.source, "episodes": data.num_episodes, "steps": n, "action_dim": data.action_dim,
        "episode_length": {"min": int(lengths.min()), "median": float(np.median(lengths)),
                           "mean": float(lengths.mean()), "max": int(lengths.max())},
        "per_dim": {name: q[i].tolist() for i, name in enumerate(["min", "q01", "q25", "q50", "q75", "q99", "max"])},
        "warnings": warnings,
    }
    if data.task_names is not None:
        names, counts = np.unique(np.asarray(data.task_names), return_counts=True)
        info["tasks"] = {str(k): int(v) for k, v in zip(names, counts, strict=True)}
    if data.observations is not None:
        info["observation_dim"] = int(data.observations.shape[1])
    return info


def format_info(info: dict) -> str:
    el = info["episode_length"]
    lines = [f"{info['source']}: {info['episodes']} episodes, {info['steps']} steps, action dim {info['action_dim']}"
             + (f", observation dim {info['observation_dim']}" if "observation_dim" in info else ""),
             f"episode length: min {el['min']}, median {el['median']:g}, mean {el['mean']:.1f}, max {el['max']}",
             "dim " + " ".join(f"{k:>9s}" for k in info["per_dim"])]
    for d in range(info["action_dim"]):
        lines.append(f"{d:3d} " + " ".join(f"{info['per_dim'][k][d]:9.4f}" for k in info["per_dim"]))
    if "tasks" in info:
        lines.append(f"tasks ({len(info['tasks'])}): " + ", ".join(f"{k} x{v}" for k, v in info["tasks"].items()))
    for w in info["warnings"]:
        lines.append(f"WARNING: {w}")
    return "\n".join(lines)
