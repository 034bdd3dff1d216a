"""Encode-time search (``catok.search``) on held-out data: what it buys and what it costs.

Each tokenizer is scored on the held-out episodes of its own ``split.json``: once with the VQ's
nearest codes (the plain encoder) and once per search setting (M candidates per token, S sweeps),
on the same chunks and the same decoder. Reported per setting: MSE and VRR with 1 flow step, VRR
of the step and saturated chunks (``catok.breakdown``), the share of ids that differ from the plain
ones, prefix decoding (the first k tokens, the rest zeroed) and the encode time of all the chunks.

    python benchmarks/encode_search.py \
        --tokenizers metaworld-mt10,metaworld-mt10-2h,metaworld-mt10-k8,metaworld-mt10-k8-2h \
        --settings 2x1,4x1,8x1,4x2 --threads 2 --out benchmarks/results/encode_search

Run it alone for the encode times. Writes OUT.json and OUT.md.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from catok import metrics  # noqa: E402
from catok.breakdown import error_breakdown  # noqa: E402
from catok.data import load_data  # noqa: E402
from catok.data.episodes import ChunkDataset  # noqa: E402
from catok.pretrained import resolve  # noqa: E402
from catok.tokenizer import CATokTokenizer  # noqa: E402


def settings(text: str) -> list[tuple[int, int]]:
    out = []
    for item in text.split(","):
        m, sep, s = item.strip().partition("x")
        if not sep or not m.isdigit() or not s.isdigit() or int(m) < 2 or int(s) < 1:
            raise SystemExit(f"--settings: expected MxS with M >= 2 candidates and S >= 1 sweeps, "
                             f"got {item!r}")
        out.append((int(m), int(s)))
    return out


def scores(tok: CATokTokenizer, ids: torch.Tensor, x: torch.Tensor) -> dict:
    pred = tok.decode_normalized(ids).numpy()
    rec = metrics.reconstruction_metrics(pred, x.numpy())
    groups = error_breakdown(pred, x.numpy())["groups"]
    rec["vrr_step"] = groups.get("step", {}).get("vrr")
    rec["vrr_saturated"] = groups.get("saturated", {}).get("vrr")
    k_all = tok.num_tokens
    prefix = {}
    with torch.inference_mode():
        for k in (k_all // 4, k_all // 2, 3 * k_all // 4):
            keep = torch.arange(k_all)[None].expand(ids.shape[0], -1) < k
            parts = zip(ids.split(4096), keep.split(4096), strict=True)
            part = torch.cat([tok.model.decode(i, 1, keep=m) for i, m in parts])
            r = metrics.reconstruction_metrics(part.numpy(), x.numpy())
            prefix[str(k)] = {"mse": r["mse"], "vrr_0.02": r["vrr"]["0.02"]}
    rec["prefix"] = prefix
    return rec


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument(
        "--tokenizers", default="metaworld-mt10,metaworld-mt10-2h,metaworld-mt10-k8,metaworld-mt10-k8-2h"
    )
    p.add_argument("--data", default="metaworld-mt10")
    p.add_argument("--settings", default="2x1,4x1,8x1,4x2", help="MxS: M candidates per token, S sweeps")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "encode_search"))
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    grid = settings(args.settings)
    data = load_data(args.data)
    load_start = os.getloadavg()
    results = {}
    for name in args.tokenizers.split(","):
        tok = CATokTokenizer.from_pretrained(name)
        val = np.asarray(json.loads((resolve(name) / "split.json").read_text())["val"], np.int64)
        if val.max() >= data.num_episodes:
            raise SystemExit(f"{name}: held-out ids run past the {data.num_episodes} episodes of {args.data}")
        chunks = ChunkDataset(data, val, tok.horizon, 1).chunks()
        x = tok.normalizer.normalize(torch.as_tensor(chunks, dtype=torch.float32))
        t0 = time.perf_counter()
        plain = tok.encode_normalized(x)
        row = {"num_chunks": int(len(x)), "num_tokens": tok.num_tokens, "cr": tok.horizon * tok.action_dim
               / tok.num_tokens, "decode_clamp": tok.config.decode_clamp,
               "plain": {**scores(tok, plain, x), "encode_s": time.perf_counter() - t0}}
        for m, s in grid:
            t0 = time.perf_counter()
            ids = tok.search_normalized(x, m, s)
            seconds = time.perf_counter() - t0
            row[f"{m}x{s}"] = {**scores(tok, ids, x), "encode_s": seconds,
                               "ids_changed": float((ids != plain).float().mean())}
            print(f"{name} {m}x{s}: VRR@0.02 {row['plain']['vrr']['0.02']:.3f} -> "
                  f"{row[f'{m}x{s}']['vrr']['0.02']:.3f} in {seconds:.1f} s", flush=True)
        results[name] = row
    report = {
        "command": "python benchmarks/encode_search.py " + " ".join(sys.argv[1:]),
        "data": args.data, "threads": args.threads, "settings": [f"{m}x{s}" for m, s in grid],
        "loadavg_start": load_start, "loadavg_end": os.getloadavg(), "machine": metrics.machine_info(),
        "tokenizers": results,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
    lines = [
        "# Encode-time search on held-out MT10 (`catok.search`)",
        "",
        f"Each tokenizer on the held-out episodes of its own split.json, 1 flow step, {args.threads} "
        "threads; "
        f"load average {load_start[0]:.2f} at the start, {report['loadavg_end'][0]:.2f} at the end. "
        "MxS = M candidates per token, S sweeps; `plain` = the VQ's nearest codes. Prefix: the first k "
        "tokens kept, the rest zeroed.",
        "",
        "| tokenizer | encoder | MSE | VRR@0.005 | VRR@0.02 | VRR x CR | step VRR | saturated VRR | "
        "ids changed | prefix K/2 MSE | encode s (all chunks) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, row in results.items():
        half = str(row["num_tokens"] // 2)
        for key in ["plain"] + [f"{m}x{s}" for m, s in grid]:
            r = row[key]
            lines.append(
                f"| {name} | {key} | {r['mse']:.5f} | {r['vrr']['0.005']:.3f} | {r['vrr']['0.02']:.3f} | "
                f"{r['vrr']['0.02'] * row['cr']:.2f} | {r['vrr_step']:.3f} | {r['vrr_saturated']:.3f} | "
                f"{r.get('ids_changed', 0.0):.2f} | {r['prefix'][half]['mse']:.4f} | {r['encode_s']:.1f} |"
            )
    m = report["machine"]
    lines += ["", f"Machine: {m['platform']}, torch {m['torch']}, python {m['python']}, "
              f"catok {m.get('catok')}."]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
