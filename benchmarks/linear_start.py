"""The linear code a ``small-lin`` tokenizer starts from, with fixed and with allocated levels.

For each data set and K, on the split ``catok train`` makes (``val_fraction`` 0.1, seed 0) and the
normalizer it fits, the model is built and started exactly as ``catok train`` starts it (the
allocation and ``init_linear_code`` on the same evenly spaced training chunks), and the held-out
chunks are encoded and decoded with 1 flow step before any training step:

- **fixed**: the levels (8, 8, 4, 4, 4) on every latent, 2 stages per latent (K/2 latents; the
  ``small-lin`` preset before allocated levels; K must be even);
- **allocated**: ``small-lin`` as it is: one latent per token, the K x 12 bits allocated to the
  principal components (``catok.allocation``).

Nothing is trained by gradient, so the figures do not depend on a time budget or on the machine.
What training adds on top is in the ``catok bench`` results (docs/benchmarks.md).

    PYTHONPATH=src python benchmarks/linear_start.py --out benchmarks/results/linear_start

Writes OUT.json and OUT.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from catok import get_preset, metrics  # noqa: E402
from catok.allocation import allocated_quantizer  # noqa: E402
from catok.data import load_data  # noqa: E402
from catok.data.episodes import ChunkDataset, split_data  # noqa: E402
from catok.model import CATokModel  # noqa: E402
from catok.train import LINEAR_CODE_CHUNKS, fit_normalizer  # noqa: E402

RUNS = ("synthetic-joint:14,15,16;synthetic-teleop:30;synthetic-small:30;synthetic-bimanual:44,45;"
        "metaworld-mt10:8,16")


VARIANTS = ("fixed", "allocated", "patterns", "small-lin")


def variant_config(base, variant: str):
    """``small-lin`` as it is ("small-lin"), without the margin ("patterns"), also without the
    pattern token ("allocated"), or before allocated levels ("fixed": (8, 8, 4, 4, 4) x 2 stages
    on every latent)."""
    q = base.quantizer
    if variant != "small-lin":
        q = dataclasses.replace(q, linear_code_margin=0.0)
    if variant in ("allocated", "fixed"):
        q = dataclasses.replace(q, discrete_patterns=False, discrete_dims=())
    if variant == "fixed":
        q = dataclasses.replace(q, allocate_levels=False, token_levels=(), rvq_groups=base.num_tokens // 2)
    return base.replace(quantizer=q)


def one(name: str, k: int, variant: str, seed: int) -> dict | None:
    if variant == "fixed" and k % 2:
        return None
    preset = get_preset("small-lin")
    data = load_data(name)
    split = split_data(data, 0.1, seed)
    norm = fit_normalizer(data, split.train, seed, max_levels=preset.train.discrete_levels)
    cfg = variant_config(preset.model.replace(action_dim=data.action_dim), variant).with_num_tokens(k)
    train_ds = ChunkDataset(data, split.train, cfg.horizon)
    val_ds = ChunkDataset(data, split.val, cfg.horizon)
    pick = np.linspace(0, len(train_ds) - 1, min(LINEAR_CODE_CHUNKS, len(train_ds))).astype(np.int64)
    x = norm.normalize(torch.from_numpy(train_ds.chunks(pick)))
    cfg = cfg.replace(quantizer=allocated_quantizer(cfg.quantizer, k, x, norm.discrete_dims))
    torch.manual_seed(seed)
    model = CATokModel(cfg)
    info = model.init_linear_code(x)
    model.eval()
    xv = norm.normalize(torch.from_numpy(val_ds.chunks(np.arange(len(val_ds)))))
    with torch.no_grad():
        pred = model.decode(model.encode(xv), 1)
    out = metrics.reconstruction_metrics(pred.numpy(), xv.numpy())
    q = model.quantizer
    # Chunks with a component beyond its grid (clipped): psi is 0 at the start, so the latent
    # before the clip is the chunk map's output; the pattern token's number is not a component.
    with torch.no_grad():
        pre = q.skip(xv.flatten(1)).view(len(xv), q.groups, -1)
    used = q.levels > 1
    if cfg.quantizer.discrete_dims:
        used[0] = False
    clipped = ((pre.abs() > 1) & used).flatten(1).any(1).numpy()
    missed = metrics.chunk_errors(pred.numpy(), xv.numpy()) >= 0.02
    rows = q.levels.tolist()
    return {"data": name, "num_tokens": k, "levels": variant,
            "vrr": {s: float(v) for s, v in out["vrr"].items()}, "mse": float(out["mse"]),
            "components": info["components"], "explained_variance": info["explained_variance"],
            "discrete_dims": list(cfg.quantizer.discrete_dims),
            **{key: info[key] for key in ("patterns", "patterns_kept", "pattern_coverage",
                                             "patterns_added", "pattern_switches") if key in info},
            "numbers_per_latent": [sum(int(n) > 1 for n in row) for row in rows],
            "levels_per_latent": [[int(n) for n in row] for row in rows],
            "stages": q.num_stages, "val_chunks": len(xv),
            "clipped_share_of_missed": float(clipped[missed].mean()) if missed.any() else None,
            "clipped_share_of_coded": float(clipped[~missed].mean()) if (~missed).any() else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", default=RUNS, help="DATA:K,K;DATA:K ...")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "linear_start"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    plan = []
    for item in filter(None, args.runs.split(";")):
        name, ks = item.split(":")
        plan += [(name, int(k)) for k in ks.split(",")]
    load0, t0 = os.getloadavg()[0], time.perf_counter()
    rows = []
    for name, k in plan:
        for variant in VARIANTS:
            row = one(name, k, variant, args.seed)
            if row is not None:
                rows.append(row)
                print(f"{name} K={k} {row['levels']}: VRR@0.02 {row['vrr']['0.02']:.3f}, "
                      f"MSE {row['mse']:.2e}", flush=True)
    import catok

    result = {
        "what": "held-out VRR@0.02 and MSE of the small-lin linear start (before any training step), "
                "1 flow step: fixed levels (8, 8, 4, 4, 4) x 2 stages, allocated levels, allocated "
                "levels with the pattern token for the discrete dims, and with a 10% margin (small-lin)",
        "command": shlex.join(["python", "benchmarks/linear_start.py", *sys.argv[1:]]),
        "seed": args.seed, "threads": args.threads, "load_average_start": load0,
        "load_average_end": os.getloadavg()[0], "seconds": time.perf_counter() - t0,
        "versions": {"catok": catok.__version__, "torch": torch.__version__, "numpy": np.__version__},
        "machine": metrics.machine_info(), "rows": rows,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    lines = ["# The `small-lin` linear start, step by step", "",
             f"`{result['command']}` (seed {args.seed}, {args.threads} threads, load average {load0:.2f} -> "
             f"{result['load_average_end']:.2f}, {result['seconds']:.0f} s). Held-out VRR@0.02 / MSE, 1 flow "
             "step, before any training step. fixed: (8, 8, 4, 4, 4) x 2 stages per latent (K/2 latents); "
             "allocated: one latent per token, the K x 12 bits allocated to the principal components; "
             "patterns: token 0 the nearest pattern of the discrete dims, the other K - 1 allocated over "
             "the other dims; small-lin: the same with a 10% margin on each component's grid (the preset).",
             "",
             "| data | K | fixed | allocated | patterns | small-lin (+ margin) | components (each variant) "
             "| discrete dims: distinct training patterns (kept) | chunks with a clipped component, "
             "missed / coded within 0.02 (patterns ; small-lin) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, k in plan:
        got = {r["levels"]: r for r in rows if r["data"] == name and r["num_tokens"] == k}
        cell = {key: f"{r['vrr']['0.02']:.3f} / {r['mse']:.1e}" for key, r in got.items()}
        comps = " / ".join(str(got[key]["components"]) if key in got else "-" for key in VARIANTS)
        pat = got.get("small-lin", {})
        seen = (f"{pat['discrete_dims']}: {pat['patterns']} ({pat['patterns_kept']})" if "patterns" in pat
                else "none")
        def share(r: dict) -> str:
            a, b = r["clipped_share_of_missed"], r["clipped_share_of_coded"]
            return f"{'-' if a is None else f'{a:.2f}'} / {'-' if b is None else f'{b:.2f}'}"

        clip = " ; ".join(share(got[key]) for key in ("patterns", "small-lin") if key in got)
        lines.append(f"| {name} | {k} | {cell.get('fixed', '- (odd K)')} | {cell.get('allocated', '-')} | "
                     f"{cell.get('patterns', '-')} | {cell.get('small-lin', '-')} | {comps} | {seen} "
                     f"| {clip} |")
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
