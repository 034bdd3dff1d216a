"""The grid margin chosen with K on validation, against the preset's fixed margin (no training).

For each data set and seed, the default's sizing (``catok.sizing.size_config``) runs on the
benchmark's training episodes as ``catok bench`` runs it (``catok.bench.split.sizing_chunks``),
once with the preset's margin alone (0.1: "fixed") and once choosing it from
``catok.sizing.MARGINS`` ("chosen", the default: K is chosen for each margin and the margin that
reaches the target with the fewest tokens kept). Each choice's linear code (what the default decodes before its first
training step; training adds the decoder network's correction) is then fitted on all the training
chunks and scored on the held-out episodes' chunks, beside FAST fitted on the same chunks:
tokens per chunk, VRR@0.02 / 0.05, 99th-percentile chunk error, MSE and the fraction of
held-out chunks beyond the grid (a principal component outside it, which the code clips).
Paired: the same split, chunks and vocabulary rule for both; only the margin rule differs.

    PYTHONPATH=src python benchmarks/sizing_margin.py --seeds 0,1,2 \
        --data synthetic-joint,synthetic-teleop,synthetic-small,synthetic-bimanual,metaworld-mt10
    # -> benchmarks/results/sizing_margin.{json,md}
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from catok import get_preset, metrics, sizing
from catok.baselines.fast import FASTTokenizer
from catok.bench.split import sizing_chunks, split_chunks
from catok.data import load_data
from catok.lincode import LinearCode, fit_linear_code
from catok.normalize import QuantileNormalizer

ROOT = Path(__file__).resolve().parents[1]
DATA = "synthetic-joint,synthetic-teleop,synthetic-small,synthetic-bimanual,metaworld-mt10"


def _scores(pred: np.ndarray, gt: np.ndarray) -> dict:
    err = metrics.chunk_errors(pred, gt)
    return {"vrr@0.02": float((err < 0.02).mean()), "vrr@0.05": float((err < 0.05).mean()),
            "p99_chunk_error": float(np.quantile(err, 0.99)), "mse": float(((pred - gt) ** 2).mean())}


def run_one(source: str, seed: int, preset) -> dict:
    data = load_data(source)
    horizon = preset.model.horizon
    train, val, record = split_chunks(data, horizon, seed=seed)
    dim = train.shape[-1]
    rows = train.reshape(-1, dim)
    norm = QuantileNormalizer.fit(rows).with_levels(rows, preset.train.discrete_levels)
    x_train = norm.normalize(torch.from_numpy(train))
    x_val = norm.normalize(torch.from_numpy(val))
    gt = x_val.numpy()
    fast = FASTTokenizer(horizon, dim).fit(train)
    ids = fast.encode(val)
    fast_pred = norm.normalize(torch.from_numpy(np.asarray(
        fast.decode_with_validity(ids, mode="relaxed").actions, np.float32))).numpy()
    out = {"data": source, "seed": seed, "split": {k: record[k] for k in ("train_episodes", "val_episodes",
                                                                          "train_chunks", "val_chunks")},
           "fast": {"tokens_per_chunk": float(np.mean([len(s) for s in ids])), **_scores(fast_pred, gt)}}
    model = preset.model.replace(action_dim=dim)
    margin = preset.train.linear_code_margin
    for rule, margins in (("fixed", ()), ("chosen", sizing.MARGINS)):
        t0 = time.perf_counter()
        cfg, choice = sizing.size_config(model, *sizing_chunks(data, horizon, seed=seed), norm, margin=margin,
                                         vocab_sizes=sizing.VOCAB_SIZES, margins=margins)
        seconds, m = time.perf_counter() - t0, choice["margin"]
        q = cfg.quantizer
        state = fit_linear_code(x_train, cfg.num_tokens, q.code_dim, q.codebook_size, norm.discrete_dims,
                                m, coarse_tokens=q.coarse_tokens)
        code = LinearCode(cfg, state)
        with torch.no_grad():
            idx = code(x_val).indices
            pred = code.write_patterns(code.read(code.values(idx), None), idx, None).numpy()
            beyond = float(code.beyond_grid(x_val).float().mean())
        out[rule] = {"num_tokens": cfg.num_tokens, "codebook_size": q.codebook_size, "margin": m,
                     "sizing_seconds": seconds, "beyond_grid": beyond, **_scores(pred, gt)}
        if rule == "chosen":
            out["candidates"] = choice["margin_candidates"]
    return out


def write_md(result: dict, path: Path) -> None:
    lines = ["# The grid margin chosen with K (linear start, held-out episodes)", "",
             f"`{result['command']}`: {result['threads']} threads, load average {result['loadavg_start'][0]:.2f} "
             f"at the start, {result['loadavg_end'][0]:.2f} at the end, {result['minutes']:.1f} min. The linear "
             "code the default starts from (no training step), fitted on the benchmark's training episodes with "
             "the sizing's K, vocabulary and margin; scored on the held-out episodes beside FAST. "
             f"Margins chosen from {list(sizing.MARGINS)}; fixed: the preset's 0.1.", "",
             "| data | seed | FAST tokens | FAST VRR@0.02 / 0.05 | fixed: K, margin | VRR@0.02 / 0.05 | beyond grid "
             "| chosen: K, margin | VRR@0.02 / 0.05 | beyond grid | p99 fixed / chosen / FAST |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        f, a, b = r["fast"], r["fixed"], r["chosen"]
        lines.append(
            f"| {r['data']} | {r['seed']} | {f['tokens_per_chunk']:.1f} | {f['vrr@0.02']:.3f} / {f['vrr@0.05']:.3f} "
            f"| {a['num_tokens']}, {a['margin']:g} | {a['vrr@0.02']:.3f} / {a['vrr@0.05']:.3f} | {a['beyond_grid']:.3f} "
            f"| {b['num_tokens']}, {b['margin']:g} | {b['vrr@0.02']:.3f} / {b['vrr@0.05']:.3f} | {b['beyond_grid']:.3f} "
            f"| {a['p99_chunk_error']:.4f} / {b['p99_chunk_error']:.4f} / {f['p99_chunk_error']:.4f} |")
    lines += ["", "Summary over seeds (mean): " + "; ".join(
        f"{name}: K {s['fixed_k']:.1f} -> {s['chosen_k']:.1f}, VRR@0.02 {s['fixed_vrr02']:.3f} -> "
        f"{s['chosen_vrr02']:.3f}, VRR@0.05 {s['fixed_vrr05']:.3f} -> {s['chosen_vrr05']:.3f}"
        for name, s in result["summary"].items()), ""]
    path.write_text("\n".join(lines))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=DATA, help="comma-separated bundled names or NAME=PATH")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "sizing_margin.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    preset = get_preset(sizing.DEFAULT_PRESET)
    result = {"command": "PYTHONPATH=src python benchmarks/sizing_margin.py " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if k != "out"),
        "threads": args.threads, "loadavg_start": os.getloadavg(), "margins": list(sizing.MARGINS),
        "machine": metrics.machine_info(), "rows": []}
    t0 = time.perf_counter()
    for item in args.data.split(","):
        name, _, src = item.partition("=")
        for seed in (int(s) for s in args.seeds.split(",")):
            row = run_one(src or name, seed, preset)
            row["name"] = name
            result["rows"].append(row)
            print(json.dumps({k: row[k] for k in ("name", "seed", "fast", "fixed", "chosen")}), flush=True)
    summary = {}
    for name in dict.fromkeys(r["name"] for r in result["rows"]):
        rs = [r for r in result["rows"] if r["name"] == name]
        summary[name] = {f"{rule}_{key}": float(np.mean([r[rule][m] for r in rs]))
                         for rule in ("fixed", "chosen")
                         for key, m in (("k", "num_tokens"), ("vrr02", "vrr@0.02"), ("vrr05", "vrr@0.05"))}
    result.update(summary=summary, loadavg_end=os.getloadavg(), minutes=(time.perf_counter() - t0) / 60)
    out = Path(args.out)
    out.write_text(json.dumps(result, indent=2) + "\n")
    write_md(result, out.with_suffix(".md"))


if __name__ == "__main__":
    main()
