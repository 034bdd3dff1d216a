"""The comparison's figures, ``results.md`` and plots (``catok.policy.compare``)."""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .._io import atomic_write_json

logger = logging.getLogger(__name__)


def _steps_to_reach(curve: list[dict], level: float) -> int | None:
    for p in curve:
        if p["success"] >= level:
            return p["step"]
    return None


def comparison(
    tok_results: Mapping[str, dict], total_steps: int, interleaved: Mapping[str, dict] | None = None
) -> dict:
    """CATok against the baselines, measured: final mean success, the step at which CATok's curve
    first reaches the best baseline's final success, and FAST's latency over CATok's.

    With several CATok tokenizers (K=16, K=8), the figures are for the most successful one
    (``catok_judged``), against the baselines only; CATok's own Table 3 ablations (catok-b, -c, -d)
    are neither the method nor a baseline. The benchmark scripts judge these figures against their
    targets (``benchmarks/policy_compare.py``).
    """
    done = {k: v for k, v in tok_results.items() if v.get("final")}
    if not done:
        return {}
    succ = {k: v["final"]["success"]["mean"] for k, v in done.items()}
    out: dict[str, Any] = {"final_success": succ}
    catoks = [k for k in done if done[k]["name"] == "catok"]
    if not catoks:
        return out
    catok = max(catoks, key=succ.get)
    out["catok_judged"] = catok
    ablations = {k for k in done if str(done[k]["name"]).startswith("catok-")}
    baselines = {k: s for k, s in succ.items() if k not in catoks and k not in ablations}
    best = max(baselines, key=baselines.get) if baselines else None
    out["catok_vs_best_baseline"] = {
        "catok": succ[catok],
        "best_baseline": best,
        "best_baseline_success": baselines.get(best),
    }
    if best is not None:
        level = baselines[best]
        step = _steps_to_reach(done[catok]["curve"], level)
        out["catok_steps_to_best_baseline"] = {
            "best_baseline": best,
            "level": level,
            "step": step,
            "fraction_of_steps": step / total_steps if step else None,
            "note": "curve points are coarse (few evaluation steps); a level of 0 is reached trivially",
        }
    fast = next((k for k in done if done[k]["name"] == "fast"), None)
    if fast is not None and interleaved and catok in interleaved and fast in interleaved:
        lat, how = {k: interleaved[k] for k in (catok, fast)}, "interleaved, same states"
    elif fast is not None and "latency_ms" in done[catok]["final"] and "latency_ms" in done[fast]["final"]:
        lat, how = {k: done[k]["final"]["latency_ms"] for k in (catok, fast)}, "each after its own rollouts"
    else:
        return out
    inter = interleaved or {}
    out["latency_vs_fast"] = {
        "fast_over_catok": lat[fast]["total"] / lat[catok]["total"],
        "generate_ratio": lat[fast]["generate"] / lat[catok]["generate"],
        "prefix_variants_fast_over": {
            k: lat[fast]["total"] / v["total"] for k, v in inter.items() if k.startswith(f"{catok}@")
        },
        "catok_ms": lat[catok]["total"],
        "fast_ms": lat[fast]["total"],
        "measured": how,
    }
    return out


def write_results(results: dict, out: Path) -> None:
    atomic_write_json(out / "results.json", results)
    (out / "results.md").write_text(format_results(results))
    try:
        plot_results(results, out)
    except Exception:  # the numbers are written already; a plotting bug still shows its traceback
        logger.warning("plotting failed; results.json and results.md are written", exc_info=True)


def format_results(results: dict) -> str:
    toks = {k: v for k, v in results["tokenizers"].items() if v.get("final")}
    if not toks:
        return "# VLA tokenizer comparison\n\n(no finished tokenizer yet)\n"
    tasks = results["setup"]["tasks"]
    s = results["setup"]
    lines = [
        "# VLA tokenizer comparison (closed loop)",
        "",
        f"Backbone {s['backbone']}, data {s['data']}, {s['train']['steps']} steps at batch "
        f"{s['train']['batch_size']}, seed {s['train']['seed']}, H={s['horizon']}, "
        f"n_execute={s['n_execute']}, "
        f"{s['episodes_per_task_final']} held-out episodes per task (final), {s['episodes_per_task_curve']} "
        f"for the curve points.",
        "",
        "## Success per task",
        "",
        "| tokenizer | " + " | ".join(t.removesuffix("-v3") for t in tasks) + " | mean | 95% CI |",
        "|---|" + "---|" * (len(tasks) + 2),
    ]
    for k, v in toks.items():
        su = v["final"]["success"]
        lines.append(
            f"| {k} | "
            + " | ".join(f"{su['per_task'][t]:.2f}" for t in tasks)
            + f" | **{su['mean']:.3f}** | {su['ci95'][0]:.2f}-{su['ci95'][1]:.2f} |"
        )
    lines += [
        "",
        "## Latency per chunk (batch 1, median ms) and tokens",
        "",
        "| tokenizer | tokens/chunk (train) | tokens/chunk (generated) | generate | prefill | per token | "
        "decode | total | undecodable | train s | final loss |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    nan = float("nan")
    for k, v in toks.items():
        lat = v["final"].get("latency_ms", {})
        rob = v["final"]["robustness"]
        lines.append(
            f"| {k} | {v['tokens_per_chunk_train']:.1f} | {lat.get('tokens_per_chunk', nan):.1f} | "
            f"{lat.get('generate', nan):.1f} | {lat.get('prefill', nan):.1f} | "
            f"{lat.get('per_token', nan):.2f} | {lat.get('decode', nan):.2f} | "
            f"{lat.get('total', nan):.1f} | {rob['undecodable']}/{rob['chunks']} | "
            f"{v['train_seconds']:.0f} | {v['final_loss']:.3f} |"
        )
    for name, r in results.get("variants", {}).items():
        su, rob = r["success"], r["robustness"]
        lines += [
            "",
            f"**{name}**: mean success {su['mean']:.3f} (95% CI {su['ci95'][0]:.2f}-{su['ci95'][1]:.2f}); "
            f"per task "
            + ", ".join(f"{t.removesuffix('-v3')} {v:.2f}" for t, v in su["per_task"].items())
            + f"; undecodable {rob['undecodable']}/{rob['chunks']}",
        ]
    inter = results.get("latency_interleaved")
    if inter:
        lines += [
            "",
            "## End-to-end latency per chunk, round-robin on the same states (batch 1, median ms)",
            "",
            "| tokenizer | tokens/chunk | generate | prefill | per token | decode | total |",
            "|---|---|---|---|---|---|---|",
        ]
        for k, v in inter.items():
            lines.append(
                f"| {k} | {v['tokens_per_chunk']:.1f} | {v['generate']:.1f} | "
                f"{v.get('prefill', nan):.1f} | {v.get('per_token', nan):.2f} | {v['decode']:.2f} | "
                f"{v['total']:.1f} |"
            )
        lines += [
            "",
            "generate = prefill (text encoding, prefix embedding, the prefill forward) + generated ids "
            "(the tokens, plus EOS for FAST) x per token; decode = detokenization.",
        ]
    lines += [
        "",
        "## Training efficiency (success vs step)",
        "",
        "| tokenizer | " + " | ".join(str(p) for p in s["eval_steps"]) + " |",
        "|---|" + "---|" * len(s["eval_steps"]),
    ]
    for k, v in toks.items():
        by = {p["step"]: p["success"] for p in v["curve"]}
        lines.append(
            f"| {k} | " + " | ".join(f"{by[p]:.3f}" if p in by else "-" for p in s["eval_steps"]) + " |"
        )
    c = results.get("comparison", {})
    if c.get("catok_vs_best_baseline"):
        lines += ["", "## CATok against the baselines", ""]
        v = c["catok_vs_best_baseline"]
        judged = f"{c.get('catok_judged', 'catok')} {v['catok']:.3f}"
        if v["best_baseline"] is None:
            lines.append(f"- Mean success: no baseline (BIN, FAST, OAT) in this run ({judged})")
        else:
            lines.append(f"- Mean success: {judged}, best baseline {v['best_baseline']} "
                         f"{v['best_baseline_success']:.3f}")
        if "catok_steps_to_best_baseline" in c:
            t = c["catok_steps_to_best_baseline"]
            reached = "never" if t["step"] is None else f"at step {t['step']} of {s['train']['steps']}"
            lines.append(f"- CATok first reaches the best baseline's final success ({t['best_baseline']}, "
                         f"{t['level']:.3f}) {reached} ({t['note']})")
        if "latency_vs_fast" in c:
            t = c["latency_vs_fast"]
            lines.append(f"- End-to-end latency: FAST / CATok = {t['fast_over_catok']:.2f}x total, "
                         f"{t['generate_ratio']:.2f}x generation ({t['measured']})")
            for k, r in t.get("prefix_variants_fast_over", {}).items():
                lines.append(f"  - anytime decoding, {k} (same CATok policy): FAST / {k} = {r:.2f}x total")
    if results.get("targets"):  # judged by the benchmark script that ran the comparison
        lines += ["", "## Targets", ""]
        lines += [f"- {t['target']}: **{_verdict(t['met'])}** ({t['measured']})" for t in results["targets"]]
    if s.get("notes"):
        lines += ["", "## Notes", ""] + [f"- {n}" for n in s["notes"]]
    if s.get("machine"):
        m = s["machine"]
        load = f"load average {s['loadavg_start'][0]:.2f} at the start"
        if s.get("loadavg_end"):
            load += f", {s['loadavg_end'][0]:.2f} at the end"
        lines += ["", f"Machine: {m['platform']}, {m['cpu_count']} CPUs, {m['torch_threads']} torch threads, "
                  f"torch {m['torch']}, python {m['python']}, catok {m.get('catok')}; {load}."]
    lc = results.get("latency_conditions")
    if lc:
        load = f"load average {lc['loadavg_start'][0]:.2f} -> {lc['loadavg_end'][0]:.2f}"
        lines.append(f"Round-robin latency measured {lc['time']} on {lc['torch_threads']} thread(s), "
                     f"{lc['chunks']} chunks, {load}.")
    return "\n".join(lines) + "\n"


def _verdict(met: bool | None) -> str:
    return "no verdict" if met is None else ("met" if met else "not met")


def plot_results(results: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    toks = {k: v for k, v in results["tokenizers"].items() if v.get("final")}
    if not toks:
        return
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for k, v in toks.items():
        ax.plot([p["step"] for p in v["curve"]], [p["success"] for p in v["curve"]], marker="o", label=k)
    ax.set_xlabel("training step")
    ax.set_ylabel("MT10 mean success")
    ax.set_title("(a) training efficiency")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "training_efficiency.png", dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5, 3.5))
    inter = results.get("latency_interleaved") or {}
    for k, v in toks.items():
        lat = inter.get(k) or v["final"].get("latency_ms")
        if lat:
            ax.scatter(lat["total"], v["final"]["success"]["mean"], s=60)
            ax.annotate(
                k, (lat["total"], v["final"]["success"]["mean"]), textcoords="offset points", xytext=(5, 5)
            )
    anytime = []
    for r in (results.get("variants") or {}).values():
        # a same-policy variant names its latency entry, a short label, and whether it is anytime decoding
        key = r.get("latency_key")
        if key in inter:
            x, y = inter[key]["total"], r["success"]["mean"]
            ax.scatter(x, y, s=60, facecolors="none", edgecolors="gray")
            offset = (5, -10) if r.get("anytime") else (-20, 7)
            label = r.get("label", key)
            ax.annotate(label, (x, y), textcoords="offset points", xytext=offset, fontsize=8, color="gray")
            if r.get("anytime"):
                anytime.append((x, y))
    base = next((k for k in toks if toks[k].get("name") == "catok"), None)
    if anytime and base in inter:
        pts = sorted(anytime + [(inter[base]["total"], toks[base]["final"]["success"]["mean"])])
        ax.plot(*zip(*pts, strict=True), ls="--", color="gray", lw=0.8)
    ax.set_xlabel("end-to-end latency per chunk (ms, batch 1)")
    ax.set_ylabel("MT10 mean success")
    ax.set_title("(b) latency vs success (hollow: same policy, other decoding)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "latency_vs_success.png", dpi=120)
    plt.close(fig)

    tasks = results["setup"]["tasks"]
    fig, ax = plt.subplots(figsize=(9, 3.5))
    w = 0.8 / len(toks)
    for j, (k, v) in enumerate(toks.items()):
        ax.bar(
            np.arange(len(tasks)) + j * w, [v["final"]["success"]["per_task"][t] for t in tasks], w, label=k
        )
    ax.set_xticks(
        np.arange(len(tasks)) + 0.4 - w / 2,
        [t.removesuffix("-v3") for t in tasks],
        rotation=40,
        ha="right",
        fontsize=7,
    )
    ax.set_ylabel("success")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "success_per_task.png", dpi=120)
    plt.close(fig)
