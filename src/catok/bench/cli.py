"""``catok bench``: the sub-command of the ``catok`` parser."""

from __future__ import annotations

import argparse

import torch

from ..baselines import TOKENIZERS
from .corruption import CORRUPTIONS
from .suite import run_bench


def _ints(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError as e:
        raise ValueError(f"expected comma-separated ints, got {text!r}") from e


def cmd_bench(args: argparse.Namespace) -> int:
    if args.threads:
        torch.set_num_threads(args.threads)
    result = run_bench(
        args.data, args.tokenizers, args.out, budget_minutes=args.budget_minutes, steps=args.steps,
        sweep_k=_ints(args.sweep_k), preset=args.preset, horizon=args.horizon, val_fraction=args.val_fraction,
        seed=args.seed, decode_steps=_ints(args.decode_steps), max_eval_chunks=args.max_eval_chunks,
        max_corrupt_chunks=args.max_corrupt_chunks, max_prefix_chunks=args.max_prefix_chunks,
        save_tokenizers=args.save_tokenizers, plots=not args.no_plots, progress=not args.no_progress,
        encode_search=_ints(args.encode_search), codebook_size=args.codebook_size)
    print(f"{'tokenizer':16s} {'tokens':>7s} {'CR':>6s} {'MSE':>9s} {'VRR@.02':>8s} {'VRRxCR':>7s} "
          f"{'dec256/s':>9s}  decodability (strict: drop_last, replace_one, random)")
    for name, r in result["tokenizers"].items():
        dec = r["decodability"]
        print(f"{name:16s} {r['tokens_per_chunk_mean']:7.1f} {r['cr']:6.2f} {r['mse']:9.2e} "
              f"{r['vrr']['0.02']:8.3f} {r['vrr_x_cr']:7.2f} "
              f"{r['decode_chunks_per_s'].get('batch256', float('nan')):9,.0f}  "
              + ", ".join(f"{dec[k]:.2f}" for k in CORRUPTIONS))
    from .report import fidelity_verdicts

    for verdict in fidelity_verdicts(result):
        print(f"\n{verdict}")
    print(f"wrote {args.out}/results.json, results.md and figures")
    return 0


def add_bench_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``bench`` sub-command to the ``catok`` parser's sub-parsers."""
    b = sub.add_parser("bench", help="benchmark tokenizers on the same split: fidelity, speed, decodability",
                       description="Fit or train each tokenizer on the same training episodes with the same "
                                   "budget, score all on the same held-out episodes; writes "
                                   "OUT/results.json, results.md and PNG figures.")
    b.add_argument("--data", required=True, help="a path or a bundled name (metaworld-mt10)")
    b.add_argument("--tokenizers", default="bin,fast,oat,catok",
                   help=f"comma-separated: registry names ({', '.join(TOKENIZERS)}), catok-kN (CATok with "
                        f"K=N tokens) or NAME=FOLDER to load one trained elsewhere")
    b.add_argument("--out", required=True, help="output folder")
    b.add_argument("--budget-minutes", type=float, default=4.0, help="training budget per learned tokenizer")
    b.add_argument("--steps", type=int, help="optional step cap of the learned tokenizers")
    b.add_argument("--sweep-k", default="",
                   help="token-budget sweep: extra CATok runs with these K, e.g. 8,32")
    b.add_argument("--preset", help="CATok preset of the CATok variants (default: small-lin with K chosen "
                   "from the training chunks for every CATok entry that names no K)")
    b.add_argument("--horizon", type=int, help="H (default: the preset's)")
    b.add_argument("--codebook-size", help="|C| of the CATok entries: an integer, or 'auto' (with the "
                   "default's K auto, and the default of every CATok entry that names no K: the vocabulary chosen "
                   "with K, as catok train)")
    b.add_argument("--val-fraction", type=float, default=0.1)
    b.add_argument("--seed", type=int, default=0, help="split, training and corruption seed")
    b.add_argument("--decode-steps", default="1,10", help="flow steps; the first is the headline decode")
    b.add_argument("--max-eval-chunks", type=int, default=0, help="held-out chunks scored (0: all)")
    b.add_argument("--max-corrupt-chunks", type=int, default=1024, help="chunks of the decodability test")
    b.add_argument("--max-prefix-chunks", type=int, default=1024, help="chunks of the prefix-decoding curve")
    b.add_argument("--save-tokenizers", help="save every fitted tokenizer to DIR/NAME")
    b.add_argument("--encode-search", default="",
                   help="also score every CATok with encode-time search over M candidates per token "
                        "(catok.search), e.g. 4 or 2,8; reported as NAME+searchM")
    b.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    b.add_argument("--no-plots", action="store_true")
    b.add_argument("--no-progress", action="store_true")
    b.set_defaults(fn=cmd_bench)
    return b
