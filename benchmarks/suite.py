"""`catok bench` of the default tokenizer (no preset, no K) beside FAST on every kind of data.

For each data set (by default the four generated kinds of ``catok.data.synthetic``: joint-space
targets, bimanual, human-like teleoperation, few episodes; add Meta-World with ``--data``) it runs
``catok bench --tokenizers fast,catok`` with the given wall-clock budget and no ``--preset``, so
CATok is what ``catok train --data X`` trains: ``small-lin`` with K chosen from the training chunks
(``catok.sizing``). It writes a summary and judges the default's targets (``check_targets``)
against FAST on the same held-out chunks.

    PYTHONPATH=src python benchmarks/suite.py --budget-minutes 10 --threads 2 --out benchmarks/results/default
    PYTHONPATH=src python benchmarks/suite.py --data metaworld-mt10,mt50=/path/mt50.npz --out ...

Writes OUT/<name>/results.{json,md} (the full bench of each data set) and OUT/summary.{json,md}.
Run it alone: the budgets are wall clock.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ("synthetic-joint", "synthetic-teleop", "synthetic-small", "synthetic-bimanual")
CR_GAIN = 1.5  # VRR x CR at least this many times FAST's, on at least CR_KINDS generated kinds
CR_KINDS = 3
SIZING_SHARE = 0.1  # choosing K costs at most this share of the training budget


def _target(name: str, target: str, measured: str, met: bool) -> dict:
    return {"tokenizer": name, "target": target, "measured": measured, "met": bool(met)}


def check_targets(result: dict, name: str = "catok") -> list[dict]:
    """The default's targets against FAST in one ``catok bench`` result: VRR@0.02 and VRR@0.05 at
    least FAST's with fewer tokens per chunk; 99th-percentile chunk error at most FAST's; 10-step
    VRR@0.02 at least the 1-step one; prefix error falling with every token kept; every corrupted
    sequence decodes; choosing K costs at most a tenth of the budget. VRR x CR against FAST's is
    reported (the across-kinds target is judged in the summary)."""
    toks = result["tokenizers"]
    r, fast = toks[name], toks["fast"]
    v, fv = r["vrr"], fast["vrr"]
    out = [_target(name, "VRR@0.02 and VRR@0.05 >= FAST's with fewer tokens than FAST's mean",
                   f"{v['0.02']:.3f} / {v['0.05']:.3f} vs FAST {fv['0.02']:.3f} / {fv['0.05']:.3f}; tokens "
                   f"{r['tokens_per_chunk_mean']:.1f} vs {fast['tokens_per_chunk_mean']:.1f}",
                   v["0.02"] >= fv["0.02"] and v["0.05"] >= fv["0.05"]
                   and r["tokens_per_chunk_mean"] < fast["tokens_per_chunk_mean"])]
    p99, fp99 = (t["error_breakdown"]["error_quantiles"]["0.99"] for t in (r, fast))
    out.append(_target(name, "99th-percentile chunk error <= FAST's", f"{p99:.4f} vs {fp99:.4f}",
                       p99 <= fp99))
    steps = r.get("by_decode_steps", {})
    if "10" in steps:
        ten = steps["10"]["vrr"]["0.02"]
        out.append(_target(name, "10-step VRR@0.02 >= 1-step", f"{ten:.3f} vs {v['0.02']:.3f}",
                           ten >= v["0.02"]))
    prefix = r.get("prefix", {}).get("mse")
    if prefix:
        rises = [k + 1 for k in range(len(prefix) - 1) if prefix[k + 1] > prefix[k]]
        out.append(_target(name, "prefix MSE falls with every token kept",
                           f"{prefix[0]:.3g} with none -> {prefix[-1]:.3g} with all; "
                           f"rises at k = {rises or 'none'}",
                           not rises))
    worst = min(min(r["decodability"].values()), min(r["decodability_relaxed"].values()))
    out.append(_target(name, "decodes 100% of corrupted sequences", f"lowest fraction {worst:.3f}",
                       worst == 1.0))
    sizing, budget = r["fit"].get("sizing"), r["fit"].get("budget_seconds")
    if sizing and budget:
        out.append(_target(name, f"choosing K costs <= {SIZING_SHARE:g} of the budget",
                           f"{sizing['seconds']:.0f} s of {budget:.0f} s",
                           sizing["seconds"] <= SIZING_SHARE * budget))
    gain = r["vrr_x_cr"] / fast["vrr_x_cr"] if fast["vrr_x_cr"] > 0 else float("inf")
    out.append(_target(name, f"VRR x CR (0.02) >= {CR_GAIN:g} x FAST's (on {CR_KINDS} generated kinds)",
                       f"{r['vrr_x_cr']:.2f} vs {fast['vrr_x_cr']:.2f} ({gain:.2f}x)", gain >= CR_GAIN))
    return out


def _source(item: str) -> tuple[str, str]:
    name, sep, src = item.partition("=")
    return (name, src) if sep else (item.removeprefix("synthetic-"), item)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=",".join(DATA),
                    help="comma-separated bundled names or NAME=PATH (default: the four generated kinds)")
    ap.add_argument("--budget-minutes", type=float, default=10.0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--codebook-size", help="passed to catok bench: an integer, or 'auto' (the vocabulary "
                    "chosen with K)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "default"))
    ap.add_argument("--save-tokenizers", help="save each data set's fitted tokenizers to DIR/NAME")
    ap.add_argument("--summarize", action="store_true",
                    help="rewrite the summary from the benches in OUT (their run's load and minutes kept)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    rows, load0, t_all = [], os.getloadavg(), time.perf_counter()
    for name, src in map(_source, args.data.split(",")):
        dest = out / name
        cmd = [sys.executable, "-m", "catok.cli", "bench", "--data", src, "--tokenizers", "fast,catok",
               "--budget-minutes", str(args.budget_minutes), "--threads", str(args.threads),
               "--seed", str(args.seed), "--out", str(dest), "--no-plots", "--no-progress"]
        if args.codebook_size:
            cmd += ["--codebook-size", args.codebook_size]
        if args.save_tokenizers:
            cmd += ["--save-tokenizers", str(Path(args.save_tokenizers) / name)]
        t0 = time.perf_counter()
        if not args.summarize:
            print("+", " ".join(cmd), flush=True)
            subprocess.run(cmd, check=True, env=env)
        res = json.loads((dest / "results.json").read_text())
        fast, cat = res["tokenizers"]["fast"], res["tokenizers"]["catok"]
        rows.append({
            "name": name, "data": src, "generated": src.startswith("synthetic-"),
            "action_dim": res["action_dim"], "fast": _row(fast), "catok": _row(cat),
            "sizing": cat["fit"].get("sizing"), "fit": cat["fit"], "targets": check_targets(res),
            "seconds": time.perf_counter() - t0,
        })
    gains = [r["catok"]["vrr_x_cr"] / r["fast"]["vrr_x_cr"] for r in rows if r["generated"]]
    across = {"target": f"VRR x CR >= {CR_GAIN:g} x FAST's on at least {CR_KINDS} generated kinds",
              "measured": ", ".join(f"{g:.2f}x" for g in gains),
              "met": sum(g >= CR_GAIN for g in gains) >= CR_KINDS}
    summary = {"budget_minutes": args.budget_minutes, "threads": args.threads, "seed": args.seed,
               "command": " ".join(sys.argv), "loadavg_start": load0, "loadavg_end": os.getloadavg(),
               "minutes": (time.perf_counter() - t_all) / 60, "rows": rows, "across_kinds": across}
    if args.summarize:  # the figures of the run that made the benches
        run = json.loads((out / "summary.json").read_text())
        summary.update({k: run[k] for k in ("command", "loadavg_start", "loadavg_end", "minutes")})
        load0 = run["loadavg_start"]
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    lines = [f"# The default tokenizer and FAST ({args.budget_minutes:g}-minute budget, "
             f"{args.threads} threads, seed {args.seed})", "",
             f"Load average {load0[0]:.2f} at the start, {summary['loadavg_end'][0]:.2f} at the end. "
             "Held-out episodes of each data set (the split `catok train` makes); full tables in each "
             "results.md. CATok is the default (`small-lin`, K chosen from the training chunks"
             + (", the vocabulary with it: `--codebook-size auto`" if args.codebook_size == "auto" else "")
             + ").", "",
             "| data | D | K (auto) | codes | FAST tokens | VRR@0.02 CATok / FAST | VRR@0.05 CATok / FAST | "
             "10-step VRR@0.02 | p99 error CATok / FAST | MSE CATok / FAST | VRR x CR CATok / FAST |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        c, f = r["catok"], r["fast"]
        codes = r["catok"]["codes"]
        lines.append(f"| [{r['name']}]({r['name']}/results.md) | {r['action_dim']} | {c['tokens']:.0f} | {codes} | "
                     f"{f['tokens']:.1f} | {c['vrr@0.02']:.3f} / {f['vrr@0.02']:.3f} | {c['vrr@0.05']:.3f} / "
                     f"{f['vrr@0.05']:.3f} | {c['vrr@0.02_10steps']:.3f} | {c['p99']:.4f} / {f['p99']:.4f} | "
                     f"{c['mse']:.2e} / {f['mse']:.2e} | {c['vrr_x_cr']:.2f} / {f['vrr_x_cr']:.2f} |")
    lines += ["", "## Targets", "", "| data | target | measured | met |", "|---|---|---|---|"]
    lines += [f"| {r['name']} | {t['target']} | {t['measured']} | {'yes' if t['met'] else 'no'} |"
              for r in rows for t in r["targets"]]
    lines.append(f"| generated kinds | {across['target']} | {across['measured']} | "
                 f"{'yes' if across['met'] else 'no'} |")
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def _row(t: dict) -> dict:
    ten = t.get("by_decode_steps", {}).get("10")
    return {"tokens": t["tokens_per_chunk_mean"], "vrr@0.02": t["vrr"]["0.02"], "vrr@0.05": t["vrr"]["0.05"],
            "vrr@0.02_10steps": ten["vrr"]["0.02"] if ten else float("nan"), "mse": t["mse"],
            "p99": t["error_breakdown"]["error_quantiles"]["0.99"], "vrr_x_cr": t["vrr_x_cr"],
            "codes": t.get("vocab_size")}


if __name__ == "__main__":
    main()
