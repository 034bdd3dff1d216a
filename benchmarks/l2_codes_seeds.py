"""l2-normalized factorized codes, on or off: the `small` preset on the bundled MT10 data, several seeds.

Usage: PYTHONPATH=src python benchmarks/l2_codes_seeds.py [--seeds 0,1,2] [--steps 1000]
(~2-3 minutes per run on one core). Each seed trains both arms with the same split, initial
weights and batches (paired); the held-out MSE / VRR@0.02 (1-step decoding) and codes used are
written to benchmarks/results/l2_codes_seeds.json and .md with the machine and versions.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from catok import __version__, get_preset  # noqa: E402
from catok._io import atomic_write_json  # noqa: E402
from catok.data import load_data  # noqa: E402
from catok.train import train  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "l2_codes_seeds"))
    args = p.parse_args()
    torch.set_num_threads(1)
    data = load_data("metaworld-mt10")
    preset = get_preset("small")
    runs = []
    for seed in [int(s) for s in args.seeds.split(",")]:
        for l2 in (True, False):
            model = preset.model.replace(
                quantizer=dataclasses.replace(preset.model.quantizer, l2_normalize=l2)
            )
            cfg = preset.train.replace(
                steps=args.steps, eval_every=args.steps, save_every=args.steps, seed=seed
            )
            t = time.perf_counter()
            with tempfile.TemporaryDirectory() as tmp:
                res = train(data, model, cfg, tmp, progress=False)
            last = [h for h in res.history if "val_mse_steps1" in h][-1]
            runs.append(
                {
                    "seed": seed,
                    "l2_normalize": l2,
                    "val_mse": last["val_mse_steps1"],
                    "val_vrr_0.02": last["val_vrr_steps1"]["0.02"],
                    "val_codes_used": last.get("val_codes_used"),
                    "seconds": time.perf_counter() - t,
                    "split": {"seed": res.split["seed"], "val_fraction": cfg.val_fraction,
                              "val": list(res.split["val"])},
                }
            )
            print(json.dumps(runs[-1]), flush=True)
    arms = {}
    for l2 in (True, False):
        rows = [r for r in runs if r["l2_normalize"] == l2]
        arms["l2" if l2 else "plain"] = {
            k: {"mean": float(np.mean([r[k] for r in rows])), "std": float(np.std([r[k] for r in rows]))}
            for k in ("val_mse", "val_vrr_0.02")
        }
    pairs = [
        (a["val_mse"], b["val_mse"])
        for a in runs
        if a["l2_normalize"]
        for b in runs
        if not b["l2_normalize"] and b["seed"] == a["seed"]
    ]
    wins = sum(a < b for a, b in pairs)
    result = {
        "setup": {
            "preset": "small",
            "data": "metaworld-mt10",
            "steps": args.steps,
            "seeds": args.seeds,
            "threads": 1,
            "machine": f"{platform.machine()} {os.cpu_count()} cores",
            "python": platform.python_version(),
            "torch": torch.__version__,
            "catok": __version__,
        },
        "runs": runs,
        "arms": arms,
        "l2_lower_mse_in": f"{wins}/{len(pairs)} seeds",
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out.with_suffix(".json"), result)
    lines = [
        f"# l2-normalized codes: small preset, MT10, {args.steps} steps, seeds {args.seeds}",
        "",
        "| seed | l2 | val MSE | VRR@0.02 | codes used | s |",
        "|---|---|---|---|---|---|",
    ]
    for r in runs:
        lines.append(
            f"| {r['seed']} | {r['l2_normalize']} | {r['val_mse']:.4f} | {r['val_vrr_0.02']:.3f} | "
            f"{r['val_codes_used']} | {r['seconds']:.0f} |"
        )
    lines += [""] + [
        f"- {k}: MSE {v['val_mse']['mean']:.4f} +- {v['val_mse']['std']:.4f}, VRR@0.02 "
        f"{v['val_vrr_0.02']['mean']:.3f} +- {v['val_vrr_0.02']['std']:.3f}"
        for k, v in arms.items()
    ]
    lines += [f"- l2 gives the lower MSE in {result['l2_lower_mse_in']}", f"- {result['setup']}"]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
