"""Closed-loop success over seeds: several `policy_compare.py` result folders in one table.

Each folder is one seed of one setting (the seed is read from its ``results.json``). A tokenizer's
row pools the seeds: per-seed success, the mean over seeds and its standard deviation, the pooled
successes with a Wilson 95% interval, the mean training-efficiency curve, and the two success
targets judged on the means (highest mean success; steps to the best baseline's final mean).

    PYTHONPATH=src python benchmarks/policy_seeds.py \\
        --run benchmarks/results/policy_mt50hard_seed0 --run benchmarks/results/policy_mt50hard_seed1 \\
        --run benchmarks/results/policy_mt50hard_seed2 --out benchmarks/results/policy_mt50hard_seeds.json

``--run FOLDER:LABEL+LABEL`` keeps only those labels of a folder (a seed-0 folder that shares
labels with another one), ``LABEL=NEW`` renames a row. Folders whose data, tasks, policy steps,
batch, backbone or final episodes differ are refused, as are two folders giving one row the same seed
and one row standing for different tokenizers (folders) in different runs.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from catok._io import atomic_write_json  # noqa: E402
from catok.policy.rollout import wilson_interval  # noqa: E402

SAME = ("data", "tasks", "backbone", "vision", "horizon", "n_execute", "episodes_per_task_final")
BASELINES = ("bin", "fast", "oat")


def parse_run(spec: str) -> tuple[Path, dict[str, str] | None]:
    folder, _, labels = spec.partition(":")
    if not labels:
        return Path(folder), None
    keep = {}
    for item in labels.split("+"):
        old, _, new = item.partition("=")
        keep[old] = new or old
    return Path(folder), keep


def rows_of(folder: Path, keep: dict[str, str] | None) -> tuple[dict, dict[str, dict]]:
    path = folder / "results.json"
    if not path.is_file():
        raise SystemExit(f"--run {folder}: no results.json there (a policy_compare.py --out folder)")
    try:
        res = json.loads(path.read_text())
        setup, toks = res["setup"], res["tokenizers"]
    except (json.JSONDecodeError, KeyError) as e:
        raise SystemExit(f"--run {folder}: {path} is not a policy_compare.py result ({e!r})") from None
    rows: dict[str, dict] = {}
    for label, tok in toks.items():
        if tok.get("final"):
            rows[label] = {
                "kind": tok["name"],
                "spec": tok.get("spec"),
                "final": tok["final"],
                "curve": tok["curve"],
                "loss": tok.get("final_loss"),
            }
    for v in res.get("variants", {}).values():
        kind = "fast" if v["label"] == "fast relaxed" else "catok-anytime" if v.get("anytime") else "variant"
        base = v["label"].split("@")[0].removesuffix(" relaxed")  # the policy the variant decodes from
        spec = toks.get(base, {}).get("spec")
        rows[v["label"]] = {"kind": kind, "spec": spec, "final": v, "curve": None, "loss": None}
    if keep is not None:
        missing = sorted(set(keep) - set(rows))
        if missing:
            raise SystemExit(f"--run {folder}: no row {missing} (it has {sorted(rows)})")
        rows = {keep[k]: rows[k] for k in keep}
    return setup, rows


def aggregate(runs: list[tuple[Path, dict[str, str] | None]]) -> dict:
    setups, table = [], {}
    for folder, keep in runs:
        setup, rows = rows_of(folder, keep)
        if setups:
            ref = setups[0]
            for key in SAME:
                if setup.get(key) != ref.get(key):
                    raise SystemExit(
                        f"--run {folder}: {key} {setup.get(key)!r} differs from the first run's "
                        f"{ref.get(key)!r}; only runs of one setting are pooled"
                    )
            for key in ("steps", "batch_size"):
                if setup["train"][key] != ref["train"][key]:
                    raise SystemExit(
                        f"--run {folder}: policy {key} {setup['train'][key]} differs from the "
                        f"first run's {ref['train'][key]}"
                    )
        setups.append(setup)
        seed = setup["train"]["seed"]
        for label, row in rows.items():
            entry = table.setdefault(label, {"kind": row["kind"], "spec": row["spec"], "seeds": {}})
            if row["spec"] != entry["spec"]:
                raise SystemExit(
                    f"--run {folder}: row {label!r} is tokenizer {row['spec']!r} there but {entry['spec']!r} "
                    f"in an earlier run; give one of them another label with FOLDER:LABEL=NEW"
                )
            if seed in entry["seeds"]:
                raise SystemExit(
                    f"--run {folder}: {label!r} already has seed {seed} (from "
                    f"{entry['seeds'][seed]['folder']}); keep one with FOLDER:LABEL"
                )
            entry["seeds"][seed] = {
                "folder": str(folder),
                "success": row["final"]["success"]["mean"],
                "curve": row["curve"],
                "loss": row["loss"],
            }
    n = len(setups[0]["tasks"]) * setups[0]["episodes_per_task_final"]
    for entry in table.values():
        succ = [s["success"] for s in entry["seeds"].values()]
        wins = sum(round(x * n) for x in succ)
        entry.update(
            mean=float(np.mean(succ)),
            std=float(np.std(succ, ddof=1)) if len(succ) > 1 else None,
            successes=wins,
            episodes=n * len(succ),
            ci95_pooled=list(wilson_interval(wins, n * len(succ))),
        )
        curves = [s["curve"] for s in entry["seeds"].values() if s["curve"]]
        if curves and len(curves) == len(succ):
            steps = sorted(set.intersection(*({p["step"] for p in c} for c in curves)))
            entry["mean_curve"] = {
                int(st): float(np.mean([next(p["success"] for p in c if p["step"] == st) for c in curves]))
                for st in steps
            }
    return {
        "setup": {k: setups[0].get(k) for k in SAME} | {"train": setups[0]["train"]},
        "runs": [str(f) for f, _ in runs],
        "episodes_per_seed": n,
        "rows": table,
        "targets": targets(table, setups[0]["train"]["steps"]),
    }


def targets(table: dict, total_steps: int) -> dict:
    catoks = {k: v for k, v in table.items() if v["kind"] == "catok"}
    bases = {k: v for k, v in table.items() if v["kind"] in BASELINES}
    if not catoks or not bases:
        return {"note": "no target judged: these runs need a CATok row and a baseline (BIN, FAST, OAT) row"}
    best_c = max(catoks, key=lambda k: catoks[k]["mean"])
    best_b = max(bases, key=lambda k: bases[k]["mean"])
    c, b = catoks[best_c], bases[best_b]
    p = (c["successes"] + b["successes"]) / (c["episodes"] + b["episodes"])
    se = math.sqrt(p * (1 - p) * (1 / c["episodes"] + 1 / b["episodes"])) if 0 < p < 1 else float("nan")
    out = {
        "catok_judged": best_c,
        "best_baseline": best_b,
        "highest_mean_success": {
            "met": c["mean"] > b["mean"],
            "catok": c["mean"],
            "baseline": b["mean"],
            "z_pooled": (c["successes"] / c["episodes"] - b["successes"] / b["episodes"]) / se,
        },
    }
    curve = c.get("mean_curve")
    if curve:
        step = next((s for s, v in sorted(curve.items()) if v >= b["mean"]), None)
        out["steps_to_best_baseline"] = {
            "level": b["mean"],
            "step": step,
            "fraction_of_steps": step / total_steps if step else None,
            "met": step is not None and step <= 0.5 * total_steps,
        }
    return out


def markdown(res: dict, title: str) -> str:
    s = res["setup"]
    names = ", ".join(t.removesuffix("-v3") for t in s["tasks"])
    seeds = sorted({sd for r in res["rows"].values() for sd in r["seeds"]})
    lines = [
        f"# {title}",
        "",
        f"Data {s['data']}, {len(s['tasks'])} tasks ({names}), "
        f"{s['train']['steps']} policy steps at batch {s['train']['batch_size']}, backbone {s['backbone']}, "
        f"{s['episodes_per_task_final']} held-out episodes per task and seed "
        f"({res['episodes_per_seed']} per seed).",
        "",
        "| tokenizer | "
        + " | ".join(f"seed {sd}" for sd in seeds)
        + " | mean ± std | pooled (95% CI) | final policy loss |",
        "|---|" + "---|" * len(seeds) + "---|---|---|",
    ]
    for label, r in sorted(res["rows"].items(), key=lambda kv: -kv[1]["mean"]):
        cells = [f"{r['seeds'][sd]['success']:.2f}" if sd in r["seeds"] else "–" for sd in seeds]
        std = f" ± {r['std']:.3f}" if r["std"] is not None else ""
        loss = [
            f"{r['seeds'][sd]['loss']:.2f}" for sd in seeds if sd in r["seeds"] and r["seeds"][sd]["loss"]
        ]
        lines.append(
            f"| {label} | " + " | ".join(cells) + f" | **{r['mean']:.3f}**{std} | {r['successes']}/"
            f"{r['episodes']} ({r['ci95_pooled'][0]:.2f}-{r['ci95_pooled'][1]:.2f}) | {' / '.join(loss)} |"
        )
    curves = {k: r["mean_curve"] for k, r in res["rows"].items() if r.get("mean_curve")}
    if curves:
        steps = sorted({st for c in curves.values() for st in c})
        lines += [
            "",
            "Mean training-efficiency curve over the seeds (success vs policy step):",
            "",
            "| tokenizer | " + " | ".join(str(st) for st in steps) + " |",
            "|---|" + "---|" * len(steps),
        ]
        for k, c in curves.items():
            lines.append(f"| {k} | " + " | ".join(f"{c[st]:.3f}" if st in c else "–" for st in steps) + " |")
    t = res["targets"]
    lines += ["", "## Targets", ""]
    if "highest_mean_success" in t:
        h = t["highest_mean_success"]
        lines.append(
            f"- CATok highest mean success: **{'met' if h['met'] else 'missed'}** ({t['catok_judged']} "
            f"{h['catok']:.3f} against {t['best_baseline']} {h['baseline']:.3f}; "
            f"pooled z {h['z_pooled']:.2f})"
        )
        st = t.get("steps_to_best_baseline")
        if st:
            reach = (
                f"step {st['step']} ({st['fraction_of_steps']:.2f} of the steps)"
                if st["step"]
                else "not reached"
            )
            lines.append(
                f"- Steps to the best baseline's final mean ({st['level']:.3f}) on CATok's mean curve: "
                f"{reach}: **{'met' if st['met'] else 'missed'}** (target: at most half)"
            )
    else:
        lines.append(f"- {t['note']}")
    lines += ["", "Runs: " + ", ".join(f"`{r}`" for r in res["runs"]), ""]
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", action="append", required=True, help="FOLDER[:LABEL[=NEW]+...], one per seed")
    p.add_argument("--out", required=True, help="a .json path; the markdown goes beside it")
    p.add_argument("--title", default="Closed-loop success over seeds")
    args = p.parse_args()
    res = aggregate([parse_run(r) for r in args.run])
    out = Path(args.out)
    atomic_write_json(out, res)
    out.with_suffix(".md").write_text(markdown(res, args.title))
    print(out.with_suffix(".md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
