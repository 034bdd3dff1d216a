"""Beyond-range chunks coded on companded outer cells, against clipping them (no training).

For each data set and seed, the default's sizing (``catok.sizing.size_config``) runs on the
benchmark's training episodes as ``catok bench`` runs it (``catok.bench.split.sizing_chunks``)
once for each rule, "clip" (each principal component clipped to its grid, the code before
``catok.lincode.grid.compand``) and "compand START/SCALE" (a component beyond START of its grid
falls on outer cells that grow with the distance). Each choice's linear code (what the default
decodes before its first training step; training adds the decoder network's correction) is then
fitted on all the training chunks and scored on the held-out episodes' chunks beside FAST fitted on
the same chunks: tokens per chunk, VRR@0.02 / 0.05, 99th-percentile chunk error, MSE and the
fraction of held-out chunks beyond the grid (training range and margin). Paired: the same split,
chunks, margin and vocabulary rule for every rule; only the coding of the tails differs.

    PYTHONPATH=src python benchmarks/compand.py --seeds 0,1,2 --rules clip,0.9/0.5 \\
        --data synthetic-joint,synthetic-teleop,synthetic-small,synthetic-bimanual,metaworld-mt10
    # -> benchmarks/results/compand.{json,md}
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import time
from pathlib import Path

import numpy as np
import torch

import catok.lincode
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
            "p99_chunk_error": float(np.quantile(err, 0.99)), "max_chunk_error": float(err.max()),
            "mse": float(((pred - gt) ** 2).mean())}


def _rule(name: str):
    if name == "clip":
        return None
    start, scale = name.split("/")
    return float(start), float(scale)


def run_one(item: str, seed: int, preset, rules) -> dict:
    name, sep, path = item.partition("=")
    source = name if sep else item
    data = load_data(path if sep else item)
    horizon = preset.model.horizon
    train, val, record = split_chunks(data, horizon, seed=seed)
    dim = train.shape[-1]
    rows = train.reshape(-1, dim)
    norm = QuantileNormalizer.fit(rows).with_levels(rows, preset.train.discrete_levels)
    x_train = norm.normalize(torch.from_numpy(train))
    x_val = norm.normalize(torch.from_numpy(val))
    gt = x_val.clamp(-1, 1).numpy()
    fast = FASTTokenizer(horizon, dim).fit(train)
    ids = fast.encode(val)
    fast_pred = norm.normalize(torch.from_numpy(np.asarray(
        fast.decode_with_validity(ids, mode="relaxed").actions, np.float32))).numpy()
    out = {"data": source, "seed": seed, "split": {k: record[k] for k in ("train_episodes", "val_episodes",
                                                                          "train_chunks", "val_chunks")},
           "fast": {"tokens_per_chunk": float(np.mean([len(s) for s in ids])), **_scores(fast_pred, gt)},
           "rules": {}}
    model = preset.model.replace(action_dim=dim)
    margin = preset.train.linear_code_margin
    original = catok.lincode.fit_linear_code
    for name in rules:
        comp = _rule(name)
        catok.lincode.fit_linear_code = functools.partial(original, compand=comp)  # what sizing fits
        try:
            t0 = time.perf_counter()
            cfg, _ = sizing.size_config(model, *sizing_chunks(data, horizon, seed=seed), norm, margin=margin,
                                        vocab_sizes=sizing.VOCAB_SIZES)
            seconds = time.perf_counter() - t0
        finally:
            catok.lincode.fit_linear_code = original
        q = cfg.quantizer
        state = fit_linear_code(x_train, cfg.num_tokens, q.code_dim, q.codebook_size, norm.discrete_dims,
                                margin, coarse_tokens=q.coarse_tokens, compand=comp)
        code = LinearCode(cfg, state)
        with torch.no_grad():
            idx = code(x_val).indices
            pred = code.write_patterns(code.read(code.values(idx), None), idx, None).numpy()
            beyond = float(code.beyond_grid(x_val).float().mean())
        out["rules"][name] = {"num_tokens": cfg.num_tokens, "codebook_size": q.codebook_size,
                              "sizing_seconds": seconds, "beyond_grid": beyond, **_scores(pred, gt)}
    return out


def write_md(result: dict, path: Path) -> None:
    rules = result["rules"]
    head = " | ".join(f"{r}: K, codes, VRR@0.02 / 0.05, p99" for r in rules)
    lines = ["# Companded outer cells against clipping (linear start, held-out episodes)", "",
             f"`{result['command']}`: {result['threads']} threads, load average {result['loadavg_start'][0]:.2f} "
             f"at the start, {result['loadavg_end'][0]:.2f} at the end, {result['minutes']:.1f} min. The linear "
             "code the default starts from (no training step), sized by the default's rule on the benchmark's "
             "training episodes with each way of coding the tails, fitted on all of them and scored on the "
             "held-out episodes beside FAST fitted on the same chunks.", "",
             f"| data | seed | beyond grid | FAST tokens, VRR@0.02 / 0.05, p99 | {head} |",
             "|---|---|---|---|" + "---|" * len(rules)]
    for r in result["rows"]:
        f = r["fast"]
        cells = [f"{a['num_tokens']}, {a['codebook_size']}, {a['vrr@0.02']:.3f} / {a['vrr@0.05']:.3f}, "
                 f"{a['p99_chunk_error']:.4f}" for a in (r["rules"][n] for n in rules)]
        beyond = r["rules"][rules[0]]["beyond_grid"]
        lines.append(f"| {r['data']} | {r['seed']} | {beyond:.3f} | {f['tokens_per_chunk']:.1f}, {f['vrr@0.02']:.3f} / "
                     f"{f['vrr@0.05']:.3f}, {f['p99_chunk_error']:.4f} | " + " | ".join(cells) + " |")
    lines += ["", "Mean over seeds:", "", "| data | rule | K | VRR@0.02 | VRR@0.05 | p99 | MSE |", "|---|---|---|---|---|---|---|"]
    for data, by_rule in result["summary"].items():
        for name, s in by_rule.items():
            lines.append(f"| {data} | {name} | {s['num_tokens']:.1f} | {s['vrr@0.02']:.3f} | {s['vrr@0.05']:.3f} | "
                         f"{s['p99_chunk_error']:.4f} | {s['mse']:.2e} |")
    path.write_text("\n".join(lines) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=DATA, help="comma-separated bundled names or NAME=PATH")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--rules", default="clip,0.9/0.5", help="comma-separated: clip, or START/SCALE")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "compand.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    preset = get_preset(sizing.DEFAULT_PRESET)
    rules = args.rules.split(",")
    for r in rules:
        _rule(r)
    result = {"command": "PYTHONPATH=src python benchmarks/compand.py " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if k not in ("out", "threads")),
        "threads": args.threads, "loadavg_start": list(os.getloadavg()), "rules": rules, "rows": []}
    t0 = time.perf_counter()
    for source in args.data.split(","):
        for seed in (int(s) for s in args.seeds.split(",")):
            row = run_one(source, seed, preset, rules)
            result["rows"].append(row)
            print(json.dumps({"data": source, "seed": seed, **{n: {k: round(v, 4) for k, v in a.items()}
                                                                for n, a in row["rules"].items()}}), flush=True)
    result["minutes"] = (time.perf_counter() - t0) / 60
    result["loadavg_end"] = list(os.getloadavg())
    summary: dict = {}
    for row in result["rows"]:
        for name, a in row["rules"].items():
            summary.setdefault(row["data"], {}).setdefault(name, []).append(a)
    result["summary"] = {d: {n: {k: float(np.mean([a[k] for a in v])) for k in
                                 ("num_tokens", "vrr@0.02", "vrr@0.05", "p99_chunk_error", "mse")}
                             for n, v in by.items()} for d, by in summary.items()}
    out = Path(args.out)
    out.write_text(json.dumps(result, indent=2) + "\n")
    write_md(result, out.with_suffix(".md"))


if __name__ == "__main__":
    main()
