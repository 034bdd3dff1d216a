"""`catok bench` on every kind of generated action data, with FAST beside CATok.

For each kind (``catok.data.synthetic``: joint-space targets, bimanual, human-like teleoperation,
few episodes) it runs ``catok bench --data synthetic-KIND --tokenizers fast,catok`` with the given
wall-clock budget for CATok, then writes a summary of held-out VRR@0.02, MSE and tokens per chunk,
and judges the targets (``check_targets``): CATok reaches at least 0.95 of FAST's VRR@0.02 with
fewer tokens per chunk, the highest VRR x CR, decodes every corrupted sequence, and decodes at
batch 256 at least as fast as FAST.

    PYTHONPATH=src python benchmarks/suite.py --budget-minutes 3 --threads 2 --out benchmarks/results/suite

Writes OUT/<kind>/results.{json,md} (the full bench of each kind) and OUT/summary.{json,md}.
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
KINDS = ("joint", "bimanual", "teleop", "small")


def check_targets(result: dict) -> list[dict]:
    """The targets of this benchmark, for every CATok (variant ``catok``) entry of one ``catok bench``
    result against FAST: VRR(0.02) >= 0.95 x FAST's with fewer tokens, the highest VRR x CR, 100%
    decodability of corrupted sequences, 1-step decode at batch 256 at least as fast as FAST's."""
    toks = result["tokenizers"]
    fast = toks.get("fast")
    out = []
    for name, r in toks.items():
        if r.get("variant") != "catok":
            continue
        if fast is not None:
            ratio = r["vrr"]["0.02"] / fast["vrr"]["0.02"] if fast["vrr"]["0.02"] > 0 else float("inf")
            out.append({"tokenizer": name,
                        "target": "VRR(0.02) >= 0.95 x FAST's with fewer tokens than FAST's mean",
                        "measured": f"VRR {r['vrr']['0.02']:.3f} vs FAST {fast['vrr']['0.02']:.3f} "
                                    f"(ratio {ratio:.2f}); tokens {r['tokens_per_chunk_mean']:.1f} vs FAST "
                                    f"{fast['tokens_per_chunk_mean']:.1f}",
                        "met": bool(ratio >= 0.95
                                    and r["tokens_per_chunk_mean"] < fast["tokens_per_chunk_mean"])})
        best = max(toks, key=lambda n: toks[n]["vrr_x_cr"])
        out.append({"tokenizer": name, "target": "VRR x CR (0.02) the highest of all tokenizers",
                    "measured": f"{r['vrr_x_cr']:.2f}; highest: {best} {toks[best]['vrr_x_cr']:.2f}",
                    "met": bool(r["vrr_x_cr"] >= toks[best]["vrr_x_cr"])})
        worst = min(min(r["decodability"].values()), min(r["decodability_relaxed"].values()))
        fast_txt = "" if fast is None else ("; FAST strict " + ", ".join(
            f"{k} {v:.2f}" for k, v in fast["decodability"].items()))
        out.append({"tokenizer": name, "target": "decodes 100% of corrupted sequences",
                    "measured": f"lowest fraction {worst:.3f}{fast_txt}", "met": bool(worst == 1.0)})
        if fast is not None and "batch256" in fast["decode_chunks_per_s"]:
            mine, theirs = r["decode_chunks_per_s"]["batch256"], fast["decode_chunks_per_s"]["batch256"]
            out.append({"tokenizer": name,
                        "target": "1-step decode at batch 256 >= FAST's decode at batch 256",
                        "measured": f"{mine:,.0f} vs {theirs:,.0f} chunks/s", "met": bool(mine >= theirs)})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--kinds", default=",".join(KINDS))
    ap.add_argument("--budget-minutes", type=float, default=3.0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--preset", default="small")
    ap.add_argument("--encode-search", default="", help="also score CATok with encode-time search, e.g. 4")
    ap.add_argument("--num-tokens", default="",
                    help="K per kind where it differs from the preset's, e.g. teleop=24,bimanual=40 "
                         "(CATok runs as catok-kN: see CATokConfig.with_num_tokens)")
    ap.add_argument("--save-tokenizers", action="store_true",
                    help="keep each fitted tokenizer in OUT/<kind>/tok")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "suite"))
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    ks = {}
    for item in filter(None, args.num_tokens.split(",")):
        kind, _, k = item.partition("=")
        if kind not in args.kinds.split(",") or not k.isdigit():
            raise SystemExit(f"--num-tokens wants KIND=K with KIND among {args.kinds}, got {item!r}")
        ks[kind] = int(k)
    rows, load0 = [], os.getloadavg()
    for kind in args.kinds.split(","):
        dest = out / kind
        name = f"catok-k{ks[kind]}" if kind in ks else "catok"
        cmd = [sys.executable, "-m", "catok.cli", "bench", "--data", f"synthetic-{kind}", "--tokenizers",
               f"fast,{name}", "--budget-minutes", str(args.budget_minutes), "--threads", str(args.threads),
               "--preset", args.preset, "--out", str(dest), "--no-plots", "--no-progress"]
        if args.encode_search:
            cmd += ["--encode-search", args.encode_search]
        if args.save_tokenizers:
            cmd += ["--save-tokenizers", str(dest / "tok")]
        print("+", " ".join(cmd), flush=True)
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, env=env)
        res = json.loads((dest / "results.json").read_text())
        fast, cat = res["tokenizers"]["fast"], res["tokenizers"][name]
        ratio = cat["vrr"]["0.02"] / fast["vrr"]["0.02"] if fast["vrr"]["0.02"] > 0 else float("inf")
        targets = check_targets(res)
        rows.append({
            "kind": kind, "action_dim": res["data"]["action_dim"], "episodes": res["data"]["episodes"],
            "steps": res["data"]["steps"], "fast_vrr": fast["vrr"]["0.02"], "catok_vrr": cat["vrr"]["0.02"],
            "fast_mse": fast["mse"], "catok_mse": cat["mse"], "fast_tokens": fast["tokens_per_chunk_mean"],
            "catok_tokens": cat["tokens_per_chunk_mean"], "ratio": ratio,
            "met": next(t["met"] for t in targets if t["tokenizer"] == name and "0.95" in t["target"]),
            "targets": targets,
            "catok_fit": cat["fit"], "seconds": time.perf_counter() - t0,
        })
        for searched_name, r in res["tokenizers"].items():  # encode-time search rows: the same weights
            if "encode_search" in r:
                rows[-1].setdefault("search", {})[searched_name] = {
                    "vrr": r["vrr"]["0.02"], "mse": r["mse"],
                    "ratio": (r["vrr"]["0.02"] / fast["vrr"]["0.02"]
                              if fast["vrr"]["0.02"] > 0 else float("inf")),
                }
    summary = {"budget_minutes": args.budget_minutes, "threads": args.threads, "preset": args.preset,
               "num_tokens": ks,
               "loadavg_start": load0, "loadavg_end": os.getloadavg(), "rows": rows}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    lines = [f"# CATok and FAST on generated data of other kinds ({args.budget_minutes:g}-minute CATok budget, "  # noqa: E501
             f"{args.threads} threads)", "",
             f"Load average {load0[0]:.2f} at the start, {os.getloadavg()[0]:.2f} at the end. Held-out "
             "episodes of each kind (the split `catok train` makes); full tables in each kind's results.md.",
             "", "| data | D | episodes | FAST VRR@0.02 | CATok VRR@0.02 | CATok / FAST | FAST MSE | CATok MSE | "  # noqa: E501
             "tokens FAST | tokens CATok | target (>= 0.95 x FAST, fewer tokens) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| [synthetic-{r['kind']}]({r['kind']}/results.md) | {r['action_dim']} | {r['episodes']} | "  # noqa: E501
                     f"{r['fast_vrr']:.3f} | {r['catok_vrr']:.3f} | {r['ratio']:.2f} | {r['fast_mse']:.2e} | "
                     f"{r['catok_mse']:.2e} | {r['fast_tokens']:.1f} | {r['catok_tokens']:.0f} | "
                     f"{'met' if r['met'] else 'missed'} |")
    lines += ["", "## Targets", "", "| data | tokenizer | target | measured | met |", "|---|---|---|---|---|"]
    lines += [f"| synthetic-{r['kind']} | {t['tokenizer']} | {t['target']} | {t['measured']} | "
              f"{'yes' if t['met'] else 'no'} |" for r in rows for t in r["targets"]]
    searched = [(r["kind"], name, v) for r in rows for name, v in r.get("search", {}).items()]
    if searched:
        lines += ["", "The same trained CATok with encode-time search (`catok.search`; decoding "
                  "unchanged):", "",
                  "| data | tokenizer | VRR@0.02 | CATok / FAST | MSE |", "|---|---|---|---|---|"]
        for kind, name, v in searched:
            lines.append(f"| synthetic-{kind} | {name} | {v['vrr']:.3f} | {v['ratio']:.2f} | "
                         f"{v['mse']:.2e} |")
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
