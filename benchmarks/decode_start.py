"""Does the ODE's start matter? Decode trained tokenizers from x_0 = 0 and from one fixed noise draw.

The deterministic decode starts at x_0 = 0 (the mean of the training noise), an input the flow
network never saw at t > 0; with several Euler steps that could explain why conditional annealing
decodes worse with 10 steps than with 1. This scores each tokenizer folder on its own held-out
episodes (its ``split.json``) with 1, 4 and 10 steps from zeros and from one N(0, I) draw shared by
every chunk (seed 0), so the answer is measured, not argued.

    PYTHONPATH=src python benchmarks/decode_start.py A=FOLDER B=FOLDER --out OUT.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from catok import CATokTokenizer, metrics
from catok.data import load_data
from catok.data.episodes import ChunkDataset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("tokenizers", nargs="+", help="LABEL=FOLDER")
    ap.add_argument("--data", default="metaworld-mt10")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    torch.set_num_threads(1)
    data = load_data(args.data)
    rows = []
    for item in args.tokenizers:
        label, _, folder = item.partition("=")
        tok = CATokTokenizer.from_pretrained(folder)
        split = json.loads((Path(folder) / "split.json").read_text())
        val = ChunkDataset(data, np.asarray(split["val"]), tok.horizon).chunks()
        x = tok.normalizer.normalize(torch.from_numpy(val))
        ids = tok.encode_normalized(x)
        for steps in (1, 4, 10):
            for start in ("zeros", "noise"):
                x0 = None
                if start == "noise":
                    gen = torch.Generator().manual_seed(0)
                    x0 = torch.randn(1, tok.horizon, tok.action_dim, generator=gen).expand(len(ids), -1, -1)
                with torch.no_grad():
                    pred = tok.model.decode(ids, steps, None if x0 is None else x0.contiguous())
                r = metrics.reconstruction_metrics(pred.numpy(), x.numpy())
                rows.append({"tokenizer": label, "folder": folder, "steps": steps, "start": start,
                             "mse": r["mse"], "vrr": r["vrr"], "chunks": len(ids)})
                print(f"{label} {steps} steps from {start}: MSE {r['mse']:.5f} VRR@0.02 {r['vrr']['0.02']:.3f}")  # noqa: E501
    out = Path(args.out)
    out.write_text(json.dumps({"data": args.data, "rows": rows, "machine": metrics.machine_info()}, indent=2) + "\n")  # noqa: E501
    lines = ["# Decoding from x_0 = 0 or from one fixed noise draw", "",
             "| tokenizer | flow steps | start | MSE | VRR@0.02 |", "|---|---|---|---|---|"]
    lines += [f"| {r['tokenizer']} | {r['steps']} | {r['start']} | {r['mse']:.5f} | {r['vrr']['0.02']:.3f} |" for r in rows]  # noqa: E501
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
