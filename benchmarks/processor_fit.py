"""`CATokProcessor.fit` (FAST's training call) against `catok train`'s default, paired by seed.

Both train the default (``small-lin``, K chosen from the data) for the same number of steps on the
training episodes of one seeded split of the data, and are scored on its held-out episodes in one
shared normalized space (``catok.bench.scoring.Scorer``). ``catok train`` chooses K on whole held-out
training episodes; ``fit`` gets chunks alone and holds out a random tenth of them.

    PYTHONPATH=src python benchmarks/processor_fit.py --data metaworld-mt10 --steps 3000 --seeds 0,1

Writes benchmarks/results/processor_fit.{json,md}. Run it alone: it times nothing, but it is long.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from catok import CATokProcessor, get_preset
from catok.bench.scoring import Scorer
from catok.bench.split import split_chunks
from catok.data import load_data, split_data
from catok.metrics import machine_info
from catok.normalize import QuantileNormalizer
from catok.train import train

ROOT = Path(__file__).resolve().parents[1]
SIGMAS = (0.02, 0.05)


def _score(tok, val: np.ndarray, scorer: Scorer) -> dict:
    pred = tok.decode(tok.encode(val))
    out = scorer.score(pred, val, SIGMAS)
    return {"num_tokens": tok.num_tokens, "vrr@0.02": out["vrr"]["0.02"], "vrr@0.05": out["vrr"]["0.05"],
            "mse": out["mse"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default="metaworld-mt10")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "processor_fit"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    data = load_data(args.data)
    preset = get_preset("small-lin")
    h = preset.model.horizon
    train_chunks, val, _ = split_chunks(data, h, 0.1, 0)  # the held-out episodes of `catok train --seed 0`
    split = split_data(data, 0.1, 0)
    scorer = Scorer(QuantileNormalizer.fit(train_chunks.reshape(-1, data.action_dim)))
    rows, load0, t0 = [], os.getloadavg(), time.perf_counter()
    for seed in (int(s) for s in args.seeds.split(",")):
        cfg = preset.train.replace(steps=args.steps, seed=seed, eval_every=args.steps, save_every=args.steps)
        with tempfile.TemporaryDirectory() as tmp:
            res = train(data, preset.model.replace(action_dim=data.action_dim), cfg, Path(tmp) / "t",
                        progress=False, split=split, num_tokens="auto")
            trained = _score(res.tokenizer, val, scorer)
            proc = CATokProcessor.fit(train_chunks, time_horizon=h, action_dim=data.action_dim,
                                      steps=args.steps, seed=seed, out_dir=Path(tmp) / "f", progress=False)
            fitted = _score(proc.tokenizer, val, scorer)
        rows.append({"seed": seed, "catok_train": trained, "processor_fit": fitted})
        print(rows[-1], flush=True)
    summary = {"data": args.data, "steps": args.steps, "threads": args.threads, "val_chunks": len(val),
               "loadavg_start": load0, "loadavg_end": os.getloadavg(),
               "minutes": (time.perf_counter() - t0) / 60, "machine": machine_info(), "rows": rows}
    out = Path(args.out)
    out.with_suffix(".json").write_text(json.dumps(summary, indent=2) + "\n")
    lines = [f"# `CATokProcessor.fit` against `catok train` (default, {args.steps} steps, {args.data})", "",
             f"Held-out: {len(val)} chunks of the seed-0 split's held-out episodes; {args.threads} threads; "
             f"load {load0[0]:.2f} at the start, {os.getloadavg()[0]:.2f} at the end.", "",
             "| seed | K train / fit | VRR@0.02 train / fit | VRR@0.05 train / fit | MSE train / fit |",
             "|---|---|---|---|---|"]
    for r in rows:
        a, b = r["catok_train"], r["processor_fit"]
        lines.append(f"| {r['seed']} | {a['num_tokens']} / {b['num_tokens']} | {a['vrr@0.02']:.3f} / "
                     f"{b['vrr@0.02']:.3f} | {a['vrr@0.05']:.3f} / {b['vrr@0.05']:.3f} | {a['mse']:.2e} / "
                     f"{b['mse']:.2e} |")
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
