"""The default tokenizer's 1-step decode at batch 256 against the machine's compute bound.

The bound is the FLOPs of one decoder pass (counted by ``torch.utils.flop_counter`` on the real
call) divided by the machine's measured float32 matmul rate on the same threads (the best of
square GEMMs of 512, 1024 and 2048, and of a GEMM of the decoder's own shape: B x K tokens by width
by 4 x width, the MLP's largest). The figure is the decode's achieved rate as a fraction of that:
1.0 would be a decoder that runs at matmul speed from end to end.

The tokenizer is the default (``small-lin``, K chosen from the data) fitted on the bundled MT10
training chunks for a single step (``--folder`` takes a trained one, e.g. the main job's
``runs/main``): decode time depends on the architecture and K, not on the weights.

    PYTHONPATH=src python benchmarks/decode_bound.py --threads 2   # -> results/decode_bound.{json,md}
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from catok import CATokTokenizer, get_preset
from catok.bench.split import split_chunks
from catok.data import load_data
from catok.metrics import machine_info
from catok.sizing import DEFAULT_PRESET


def gemm_rate(m: int, k: int, n: int, seconds: float = 1.0) -> float:
    """Float32 FLOP/s of (m, k) @ (k, n), the best of repeated 1/10-second rounds."""
    a, b = torch.randn(m, k), torch.randn(k, n)
    for _ in range(3):
        a @ b
    best, end = 0.0, time.perf_counter() + seconds
    while time.perf_counter() < end:
        reps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < 0.1:
            a @ b
            reps += 1
        best = max(best, 2 * m * k * n * reps / (time.perf_counter() - t0))
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--folder", default=None, help="a trained tokenizer (default: the default, 1 step)")
    ap.add_argument("--data", default="metaworld-mt10")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--out", default="benchmarks/results/decode_bound")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    load_start = os.getloadavg()[0]
    if args.folder:
        tok = CATokTokenizer.from_pretrained(args.folder)
    else:
        train, _, _ = split_chunks(load_data(args.data), 20)
        preset = get_preset(DEFAULT_PRESET)
        tok = CATokTokenizer.build(20, train.shape[2], model_config=preset.model, train_config=preset.train)
        tok.fit(train, steps=1, num_tokens="auto", progress=False)
    model = tok.model.eval()
    _, val, _ = split_chunks(load_data(args.data), tok.horizon)
    pick = np.linspace(0, len(val) - 1, args.batch).astype(np.int64)
    ids = torch.as_tensor(np.asarray(tok.encode(val[pick])), dtype=torch.long)

    def decode():
        with torch.inference_mode():
            return model.decode(ids, num_steps=1)

    with FlopCounterMode(display=False) as counter:
        decode()
    flops = counter.get_total_flops()
    for _ in range(5):
        decode()
    ms = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        decode()
        ms.append(1e3 * (time.perf_counter() - t0))
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        for _ in range(10):
            decode()
    events = [e for e in prof.key_averages() if e.key.startswith("aten::")]
    total = sum(e.self_cpu_time_total for e in events)
    ops = {e.key: e.self_cpu_time_total / total
           for e in sorted(events, key=lambda e: -e.self_cpu_time_total)[:8]}
    cfg = tok.config
    shapes = {"square 512": (512, 512, 512), "square 1024": (1024, 1024, 1024),
              "square 2048": (2048, 2048, 2048),
              "decoder MLP": (args.batch * cfg.num_tokens, cfg.width, 4 * cfg.width)}
    rates = {name: gemm_rate(*s) for name, s in shapes.items()}
    peak = max(rates.values())
    median = float(np.median(ms))
    bound_ms = 1e3 * flops / peak
    result = {
        "tokenizer": args.folder or f"default fitted 1 step on {args.data}", "num_tokens": cfg.num_tokens,
        "width": cfg.width, "decoder_depth": cfg.decoder.depth, "batch": args.batch, "threads": args.threads,
        "flow_steps": 1, "flops_per_decode": flops, "gemm_flops_per_s": rates, "peak_flops_per_s": peak,
        "bound_ms": bound_ms, "median_ms": median, "p90_ms": float(np.quantile(ms, 0.9)),
        "achieved_flops_per_s": flops / (median / 1e3), "fraction_of_bound": bound_ms / median,
        "chunks_per_s": args.batch / (median / 1e3), "repeats": args.repeats, "op_time_shares": ops,
        "loadavg_start": load_start, "loadavg_end": os.getloadavg()[0], "machine": machine_info(),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    out.with_suffix(".md").write_text(format_report(result))
    print(format_report(result))


def format_report(r: dict) -> str:
    rates = ", ".join(f"{k} {v / 1e9:.1f}" for k, v in r["gemm_flops_per_s"].items())
    return (
        "# The default's decode against the compute bound\n\n"
        f"Tokenizer: {r['tokenizer']} (K={r['num_tokens']}, width {r['width']}, {r['decoder_depth']} decoder "
        f"blocks); batch {r['batch']}, {r['flow_steps']} flow step, {r['threads']} threads, median of "
        f"{r['repeats']} calls of `CATokModel.decode`. Load average {r['loadavg_start']:.2f} at the start, "
        f"{r['loadavg_end']:.2f} at the end.\n\n"
        "| FLOPs per decode | matmul rate (GFLOP/s, best) | bound ms | median ms (p90) | achieved GFLOP/s | "
        "fraction of bound | chunks/s |\n|---|---|---|---|---|---|---|\n"
        f"| {r['flops_per_decode'] / 1e9:.3f} G | {r['peak_flops_per_s'] / 1e9:.1f} | {r['bound_ms']:.2f} | "
        f"{r['median_ms']:.2f} ({r['p90_ms']:.2f}) | {r['achieved_flops_per_s'] / 1e9:.1f} | "
        f"{r['fraction_of_bound']:.2f} | {r['chunks_per_s']:.0f} |\n\n"
        f"Matmul rates measured (GFLOP/s): {rates}.\n\nWhere the time goes (share of the decode's own op "
        "time, `torch.profiler`): " + ", ".join(f"`{k}` {v:.0%}" for k, v in r["op_time_shares"].items())
        + ". The matrix products (`addmm`, `bmm`) are the FLOPs; the rest are the elementwise ops of a "
        "width-64 network (activations, softmax, norms, copies; the adaLN modulations are folded into the "
        "linear layers, `catok.decoder.FoldedStream`).\n\n"
        "Raw numbers: `decode_bound.json` next to this file.\n"
    )


if __name__ == "__main__":
    main()
