"""Plain vs lean CATok decode at batch 1 (1 and 10 flow steps) on the same ids.

The shipped tokenizer (``metaworld-mt10`` by default) encodes chunks of the bundled MT10 data; each
chunk's ids are then decoded one at a time, as a policy decodes, by the plain path
(``lean=False``) and by the lean one (the default), alternating call by call so that load changes
on a shared machine hit both alike. Timed at two levels: ``CATokTokenizer.decode`` (raw units:
input checks, normalizer, the network) and ``CATokModel.decode`` (the network alone, under
``torch.inference_mode``). The largest difference between the two paths' outputs is recorded too.

    PYTHONPATH=src python benchmarks/decode_lean.py        # -> benchmarks/results/decode_lean.{json,md}
    PYTHONPATH=src python benchmarks/decode_lean.py --repeats 3 --out /tmp/decode_lean   # a smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from catok import CATokTokenizer, metrics
from catok.data import load_data
from catok.data.episodes import ChunkDataset

STEPS = (1, 10)


def time_calls(fns: dict, inputs: list, repeats: int, warmup: int = 3) -> dict[str, list[float]]:
    """Round-robin timing: for every repeat and input, each function in turn -> ms per call."""
    for fn in fns.values():
        for x in inputs[:warmup]:
            fn(x)
    out: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for x in inputs:
            for k, fn in fns.items():
                t = time.perf_counter()
                fn(x)
                out[k].append((time.perf_counter() - t) * 1e3)
    return out


def stats(ms: list[float]) -> dict:
    return {
        "median": float(np.median(ms)),
        "mean": float(np.mean(ms)),
        "p10": float(np.percentile(ms, 10)),
        "p90": float(np.percentile(ms, 90)),
        "calls": len(ms),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tokenizer", default="metaworld-mt10", help="shipped name or folder")
    ap.add_argument("--data", default="metaworld-mt10")
    ap.add_argument("--chunks", type=int, default=64, help="distinct id sequences (one chunk each)")
    ap.add_argument("--repeats", type=int, default=20, help="passes over the chunks per path")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default="benchmarks/results/decode_lean", help="path without suffix")
    args = ap.parse_args()
    load_start = os.getloadavg()
    torch.set_num_threads(args.threads)
    tok = CATokTokenizer.from_pretrained(args.tokenizer)
    data = load_data(args.data)
    chunks = ChunkDataset(data, np.arange(data.num_episodes), tok.horizon).chunks()
    rows = np.linspace(0, len(chunks) - 1, args.chunks).astype(np.int64)
    ids = tok.encode(chunks[rows])  # (N, K)
    id_rows = list(ids)  # N sequences (K,), decoded one at a time
    id_tensors = [torch.from_numpy(r[None]) for r in ids]  # N (1, K)
    model = tok.model.eval()
    results = {}
    for steps in STEPS:
        with torch.inference_mode():
            plain = model.decode(torch.from_numpy(ids), steps, lean=False)
            lean = model.decode(torch.from_numpy(ids), steps, lean=True)
            diff_batch = float((plain - lean).abs().max())
            diff_one = max(
                float((model.decode(x, steps, lean=False) - model.decode(x, steps)).abs().max())
                for x in id_tensors
            )
        t_tok = time_calls(
            {
                "plain": lambda r, s=steps: tok.decode(r, num_steps=s, lean=False),
                "lean": lambda r, s=steps: tok.decode(r, num_steps=s, lean=True),
            },
            id_rows,
            args.repeats,
        )

        def network(x, s=steps, lean=True):
            with torch.inference_mode():
                return model.decode(x, s, lean=lean)

        paths = {"plain": lambda x: network(x, lean=False), "lean": lambda x: network(x)}
        t_net = time_calls(paths, id_tensors, args.repeats)
        results[str(steps)] = {
            "tokenizer_decode_ms": {k: stats(v) for k, v in t_tok.items()},
            "network_decode_ms": {k: stats(v) for k, v in t_net.items()},
            "speedup_tokenizer": float(np.median(t_tok["plain"]) / np.median(t_tok["lean"])),
            "speedup_network": float(np.median(t_net["plain"]) / np.median(t_net["lean"])),
            "max_abs_diff_batch1": diff_one,
            "max_abs_diff_batch": diff_batch,
        }
        r = results[str(steps)]
        tk, nt = r["tokenizer_decode_ms"], r["network_decode_ms"]
        print(
            f"{steps} flow step(s): tokenizer.decode {tk['plain']['median']:.3f} -> "
            f"{tk['lean']['median']:.3f} ms ({r['speedup_tokenizer']:.2f}x), network "
            f"{nt['plain']['median']:.3f} -> {nt['lean']['median']:.3f} ms ({r['speedup_network']:.2f}x); "
            f"max |plain - lean| {diff_one:.1e} (batch 1), {diff_batch:.1e} (batch {len(ids)})"
        )
    report = {
        "tokenizer": args.tokenizer,
        "data": args.data,
        "chunks": len(id_rows),
        "repeats": args.repeats,
        "batch_size": 1,
        "statistic": "per-call ms over repeats x chunks, plain and lean alternating call by call",
        "torch_threads": torch.get_num_threads(),
        "load_average_start": list(load_start),
        "load_average_end": list(os.getloadavg()),
        "machine": metrics.machine_info(),
        "results": results,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
    out.with_suffix(".md").write_text(format_report(report))
    print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.md')}")


def format_report(r: dict) -> str:
    m = r["machine"]
    lines = [
        "# CATok decode at batch 1: plain vs lean",
        "",
        f"Tokenizer `{r['tokenizer']}`, {r['chunks']} chunks of `{r['data']}` encoded once, each decoded "
        f"alone {r['repeats']} times per path (plain and lean alternating call by call). "
        f"torch {m['torch']}, {r['torch_threads']} thread(s), {m['processor']} ({m['cpu_count']} CPUs), "
        f"load average {r['load_average_start'][0]:.2f} at start and {r['load_average_end'][0]:.2f} at end.",
        "",
        "| flow steps | level | plain median ms (p90) | lean median ms (p90) | plain / lean | "
        "max abs diff, batch 1 / batch |",
        "|---|---|---|---|---|---|",
    ]
    for steps, res in r["results"].items():
        for level, key, ratio in (
            ("`CATokTokenizer.decode`", "tokenizer_decode_ms", "speedup_tokenizer"),
            ("`CATokModel.decode`", "network_decode_ms", "speedup_network"),
        ):
            p, q = res[key]["plain"], res[key]["lean"]
            lines.append(
                f"| {steps} | {level} | {p['median']:.3f} ({p['p90']:.3f}) | {q['median']:.3f} "
                f"({q['p90']:.3f}) | {res[ratio]:.2f}x | {res['max_abs_diff_batch1']:.1e} / "
                f"{res['max_abs_diff_batch']:.1e} |"
            )
    lines += [
        "",
        "Raw numbers, machine and versions: `decode_lean.json` next to this file.",
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
