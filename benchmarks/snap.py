"""Decoding with and without snapping the discrete action dims, on the same trained tokenizers.

A tokenizer trained with ``TrainConfig.discrete_levels`` > 0 records the dims that take only a few
values in its training rows (a gripper commanded open or closed) and snaps each decoded value of
them to the nearest recorded value (``QuantileNormalizer.snap``). Snapping changes nothing but the
decoded numbers, so the comparison is exactly paired: the same weights, the same ids, the same
held-out chunks, decoded twice (1 flow step). The chunks are split into those where a discrete dim
switches value within the chunk and the rest, where the decoder's blur of a step shows.

Tokenizers come from ``catok bench --save-tokenizers DIR`` (or ``catok train``); the held-out chunks
are the bench's seeded split of ``--data``. A folder saved before discrete dims existed (the shipped
ones) gets them from that split's training rows, as its training would have recorded them.

    PYTHONPATH=src python benchmarks/snap.py --data synthetic-joint \\
        --tokenizer joint=out/bench_joint/tokenizers/catok --out benchmarks/results/snap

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

SIGMAS = (0.005, 0.01, 0.02, 0.05)


def score_one(tok, data: str, seed: int, max_chunks: int, detect: int) -> dict:
    from catok.bench.scoring import Scorer
    from catok.bench.split import split_chunks, subsample
    from catok.data import load_data
    from catok.normalize import QuantileNormalizer

    episodes = load_data(data)
    train, val, _ = split_chunks(episodes, tok.horizon, 0.1, seed)
    val = val[subsample(len(val), max_chunks)]
    scorer = Scorer(QuantileNormalizer.fit(train.reshape(-1, train.shape[-1])))
    recorded = bool(tok.normalizer.levels)
    if not recorded and detect:  # a folder saved before discrete dims: what training would record
        tok.normalizer = tok.normalizer.with_levels(train.reshape(-1, train.shape[-1]), detect)
    ids = tok.encode(val)
    snapped = tok.decode(ids)
    levels, tok.normalizer = tok.normalizer.levels, dataclasses.replace(tok.normalizer, levels=())
    try:
        plain = tok.decode(ids)
    finally:
        tok.normalizer = dataclasses.replace(tok.normalizer, levels=levels)
    dims = [dim for dim, _ in levels]
    switch = (np.ptp(val[..., dims], axis=1) > 0).any(-1) if dims else np.zeros(len(val), bool)
    out = {"data": data, "chunks": len(val), "discrete_dims": {str(d): list(v) for d, v in levels},
           "levels_recorded_in_training": recorded,
           "switch_share": float(switch.mean())}
    for name, pred in (("plain", plain), ("snapped", snapped)):
        row = scorer.score(pred, val, SIGMAS)
        for group, mask in (("switch", switch), ("other", ~switch)):
            if mask.any():
                row[f"vrr_{group}"] = scorer.score(pred[mask], val[mask], SIGMAS)["vrr"]
        out[name] = row
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", action="append", required=True, help="one per --tokenizer, in order")
    ap.add_argument("--tokenizer", action="append", required=True, help="NAME=FOLDER")
    ap.add_argument("--seed", type=int, default=0, help="the bench's split seed")
    ap.add_argument("--max-chunks", type=int, default=0, help="held-out chunks scored (0: all)")
    ap.add_argument("--detect-levels", type=int, default=8,
                    help="for a folder without recorded discrete dims: find them in the split's training "
                         "rows with this many levels at most, as training does (0: score it unsnapped)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    if len(args.data) != len(args.tokenizer):
        raise SystemExit(f"give one --data per --tokenizer, got {len(args.data)} and {len(args.tokenizer)}")
    torch.set_num_threads(args.threads)
    from catok import CATokTokenizer
    from catok.metrics import machine_info

    start, load_start = time.perf_counter(), os.getloadavg()
    rows = []
    for data, spec in zip(args.data, args.tokenizer, strict=True):
        name, _, folder = spec.partition("=")
        if not folder:
            raise SystemExit(f"--tokenizer must be NAME=FOLDER, got {spec!r}")
        tok = CATokTokenizer.from_pretrained(folder)
        scored = score_one(tok, data, args.seed, args.max_chunks, args.detect_levels)
        rows.append({"name": name, "folder": folder, **scored})
    result = {"command": "python benchmarks/snap.py " + shlex.join(sys.argv[1:] if argv is None else argv),
              "seed": args.seed, "threads": args.threads, "loadavg_start": load_start[0],
              "loadavg_end": os.getloadavg()[0], "seconds": time.perf_counter() - start,
              "machine": machine_info(), "rows": rows}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    lines = ["# Decoding with and without snapping the discrete dims (same tokenizers, same ids)", "",
             f"`{result['command']}` (split seed {args.seed}, load average {load_start[0]:.2f} -> "
             f"{result['loadavg_end']:.2f}). Held-out chunks, 1 flow step; *switch*: a discrete dim changes "
             "value within the chunk.", "",
             "| tokenizer | data | discrete dims | switch chunks | VRR@0.02 plain -> snapped "
             "| switch chunks | other chunks | MSE plain -> snapped |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        p, s = r["plain"], r["snapped"]
        sw = (f"{p['vrr_switch']['0.02']:.3f} -> {s['vrr_switch']['0.02']:.3f}" if "vrr_switch" in p else "-")
        ot = (f"{p['vrr_other']['0.02']:.3f} -> {s['vrr_other']['0.02']:.3f}" if "vrr_other" in p else "-")
        lines.append(f"| {r['name']} | {r['data']} | {', '.join(r['discrete_dims']) or '-'} | "
                     f"{r['switch_share']:.1%} | {p['vrr']['0.02']:.3f} -> {s['vrr']['0.02']:.3f} "
                     f"| {sw} | {ot} | "
                     f"{p['mse']:.2e} -> {s['mse']:.2e} |")
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
