"""Encode latency: the default (the linear code, no encoder) against the learned path (MMDiT encoder).

Each tokenizer encodes the same chunks of the bundled MT10 data, one chunk per call (as a policy's
data pipeline or a server does) and in batches of 256, the tokenizers alternating call by call so
that a load change hits both alike. Timed through ``CATokTokenizer.encode`` (raw actions in, ids
out: checks, normalizer, the bottleneck). The default runs no network to encode; the figure shows
what that saves.

    PYTHONPATH=src python benchmarks/encode_time.py    # -> benchmarks/results/encode_time.{json,md}
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np
import torch
from decode_lean import stats, time_calls

from catok import CATokTokenizer, metrics
from catok.data import load_data
from catok.data.episodes import ChunkDataset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tokenizers", default="default=metaworld-mt10,learned=metaworld-mt10-2h",
                    help="LABEL=NAME_OR_FOLDER or NAME_OR_FOLDER, comma separated")
    ap.add_argument("--data", default="metaworld-mt10")
    ap.add_argument("--chunks", type=int, default=64, help="single-chunk calls per pass")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=10, help="passes per tokenizer")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="benchmarks/results/encode_time", help="path without suffix")
    args = ap.parse_args()
    load_start = os.getloadavg()
    torch.set_num_threads(args.threads)
    toks, sources = {}, {}
    for item in args.tokenizers.split(","):
        label, _, name = item.partition("=")
        sources[label] = name or label
        toks[label] = CATokTokenizer.from_pretrained(sources[label])
    horizon = {t.horizon for t in toks.values()}
    if len(horizon) != 1:
        raise ValueError(f"the tokenizers have different horizons {sorted(horizon)}; compare like with like")
    data = load_data(args.data)
    chunks = ChunkDataset(data, np.arange(data.num_episodes), horizon.pop()).chunks()
    ones = [chunks[i][None] for i in np.linspace(0, len(chunks) - 1, args.chunks).astype(np.int64)]
    batches = [chunks[i: i + args.batch] for i in range(0, 4 * args.batch, args.batch)]
    fns = {label: (lambda x, t=t: t.encode(x)) for label, t in toks.items()}
    single = time_calls(fns, ones, args.repeats)
    batched = time_calls(fns, batches, args.repeats)
    report = {
        "tokenizers": {label: {"source": sources[label], "num_tokens": t.num_tokens,
                               "encoder": t.config.quantizer.kind != "linear"} for label, t in toks.items()},
        "data": args.data, "batch": args.batch, "repeats": args.repeats,
        "statistic": "per-call ms, the tokenizers alternating call by call",
        "batch1_ms": {k: stats(v) for k, v in single.items()},
        "batch_ms": {k: stats(v) for k, v in batched.items()},
        "torch_threads": torch.get_num_threads(), "load_average_start": list(load_start),
        "load_average_end": list(os.getloadavg()), "machine": metrics.machine_info(),
        "versions": {"torch": torch.__version__},
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
    out.with_suffix(".md").write_text(format_report(report))
    print(format_report(report))


def format_report(r: dict) -> str:
    lines = [
        "# Encode latency: the default's linear code against the learned encoder\n",
        f"`CATokTokenizer.encode` on chunks of `{r['data']}`, raw actions in, ids out; {r['repeats']} passes, "
        f"the tokenizers alternating call by call. torch {r['versions']['torch']}, {r['torch_threads']} "
        f"thread(s), load average {r['load_average_start'][0]:.2f} at start and "
        f"{r['load_average_end'][0]:.2f} at end.\n",
        f"| tokenizer | K | encoder runs | batch 1: median ms (p90) | batch {r['batch']}: median ms (p90) |",
        "|---|---|---|---|---|",
    ]
    for label, t in r["tokenizers"].items():
        one, many = r["batch1_ms"][label], r["batch_ms"][label]
        lines.append(f"| {label} (`{t['source']}`) | {t['num_tokens']} | {'yes' if t['encoder'] else 'no'} | "
                     f"{one['median']:.3f} ({one['p90']:.3f}) | {many['median']:.2f} ({many['p90']:.2f}) |")
    lines.append("\nRaw numbers, machine and versions: `encode_time.json` next to this file.\n")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
