"""Decoding into the ids' cells (``LinearCode.project``) against the plain decode, per chunk.

For each linear-code tokenizer folder and its data, the held-out chunks (the seeded episode split
``catok train`` and ``catok bench`` make) are encoded once and decoded with 1 and 10 flow steps
twice: as ``CATokModel.decode`` does (the network's output moved into the cells the ids name,
alternated with the clamp to [-1, 1]) and plainly (the network's output, the discrete dims'
pattern written, clamped). Recorded: VRR at each sigma, MSE, the 99th-percentile chunk error, and
how many chunks each way brings nearer to or farther from their ground truth.

    PYTHONPATH=src python benchmarks/decode_projection.py \
        --tokenizers mt10=runs/main@metaworld-mt10,mt50-hard=runs/hard-default-c8@runs/data/mt50-hard.npz
    # -> benchmarks/results/decode_projection.{json,md}
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np
import torch

from catok import CATokTokenizer, metrics
from catok.bench.split import split_chunks
from catok.data import load_data

ROOT = Path(__file__).resolve().parents[1]


def plain_decode(tok: CATokTokenizer, ids: torch.Tensor, steps: int) -> np.ndarray:
    """The decode without the move into the cells (normalized units)."""
    model = tok.model
    out = []
    with torch.no_grad():
        for part in ids.split(tok.batch_size):
            x = model._decode(part, steps, None, None, None)
            x = model.quantizer.write_patterns(x, part, None)
            out.append(x.clamp(-1.0, 1.0) if model.config.decode_clamp else x)
    return tok.normalizer.snap(torch.cat(out)).numpy()


def _block(pred: np.ndarray, gt: np.ndarray) -> dict:
    err = metrics.chunk_errors(pred, gt)
    return {**metrics.reconstruction_metrics(pred, gt), "p99_chunk_error": float(np.quantile(err, 0.99))}


def run_one(name: str, folder: str, source: str, seed: int) -> dict:
    tok = CATokTokenizer.from_pretrained(folder)
    _, val, record = split_chunks(load_data(source), tok.horizon, seed=seed)
    x = tok.normalizer.normalize(torch.as_tensor(val))
    gt = x.numpy()
    ids = tok.encode_normalized(x)
    row = {"name": name, "folder": folder, "data": source, "num_tokens": tok.num_tokens,
           "val_chunks": int(len(val)), "val_episodes": record["val_episodes"]}
    for steps in (1, 10):
        plain = plain_decode(tok, ids, steps)
        moved = tok.decode_normalized(ids, num_steps=steps).numpy()
        e0, e1 = metrics.chunk_errors(plain, gt), metrics.chunk_errors(moved, gt)
        row[f"steps{steps}"] = {"plain": _block(plain, gt), "into_cells": _block(moved, gt),
                                "chunks_nearer": int((e1 < e0 - 1e-7).sum()),
                                "chunks_farther": int((e1 > e0 + 1e-7).sum()),
                                "largest_increase": float(max((e1 - e0).max(), 0.0))}
    return row


def write_md(result: dict, path: Path) -> None:
    lines = ["# Decoding into the ids' cells", "",
             f"`{result['command']}`: {result['threads']} threads, load average "
             f"{result['loadavg_start'][0]:.2f} at the start. Held-out chunks of each tokenizer's data "
             "(seeded episode split), encoded once; plain: the network's output with the pattern written "
             "and the clamp; into cells: as `decode` returns it.", "",
             "| tokenizer | K | steps | VRR@0.01 plain / cells | VRR@0.02 plain / cells | MSE plain / cells "
             "| p99 plain / cells | chunks nearer / farther |", "|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        for steps in (1, 10):
            b = r[f"steps{steps}"]
            p, c = b["plain"], b["into_cells"]
            lines.append(
                f"| {r['name']} | {r['num_tokens']} | {steps} | {p['vrr']['0.01']:.4f} / {c['vrr']['0.01']:.4f} "
                f"| {p['vrr']['0.02']:.4f} / {c['vrr']['0.02']:.4f} | {p['mse']:.3e} / {c['mse']:.3e} "
                f"| {p['p99_chunk_error']:.4f} / {c['p99_chunk_error']:.4f} "
                f"| {b['chunks_nearer']} / {b['chunks_farther']} of {r['val_chunks']} |")
    path.write_text("\n".join(lines) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tokenizers", required=True, help="comma-separated NAME=FOLDER@DATA")
    ap.add_argument("--seed", type=int, default=0, help="the episode split's seed")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "decode_projection.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    result = {"command": f"PYTHONPATH=src python benchmarks/decode_projection.py --tokenizers {args.tokenizers}"
                         + (f" --seed {args.seed}" if args.seed else ""),
              "threads": args.threads, "loadavg_start": os.getloadavg(), "machine": metrics.machine_info(),
              "rows": []}
    for item in args.tokenizers.split(","):
        name, _, spec = item.partition("=")
        folder, _, source = spec.rpartition("@")
        row = run_one(name, folder, source, args.seed)
        result["rows"].append(row)
        print(json.dumps({k: row[k] for k in ("name", "steps1", "steps10")})[:400], flush=True)
    out = Path(args.out)
    out.write_text(json.dumps(result, indent=2) + "\n")
    write_md(result, out.with_suffix(".md"))


if __name__ == "__main__":
    main()
