"""Closed-loop VLA comparison of the tokenizers on Meta-World MT10 at CPU scale.

    PYTHONPATH=src python benchmarks/policy_compare.py [--steps 1000] [--out benchmarks/results/policy_mt10]

With images (a SigLIP vision tower in every policy; the data must carry camera images):

    catok data metaworld --tasks mt10 --episodes-per-task 20 --seed 0 --image-size 32 \
        --out runs/vision/mt10-img32.npz
    PYTHONPATH=src python benchmarks/policy_compare.py --data runs/vision/mt10-img32.npz \
        --vision siglip-tiny \
        --out benchmarks/results/policy_vision_mt10 --work runs/policy_vision_mt10

Same backbone (a random tiny Llama: hidden 128, 4 layers, 4 heads, intermediate 256), same bundled
MT10 data, same steps, batch and seed for every tokenizer (``catok.policy.compare.run_compare``).
CATok: the folder of the 2-hour core-curve run if it is finished (``runs/core_curve/run``), else a
snapshot of that run's latest checkpoint, else a small-preset CATok fitted here for 5 minutes.

The targets (``check_targets``, judged on the run's ``comparison`` figures and written into
``results.json`` and ``results.md``): CATok has the highest mean success, reaches the best
baseline's final success within half the training steps, and its end-to-end latency per chunk is
at least 1.7x lower than FAST's.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from catok.data import load_data  # noqa: E402
from catok.policy.compare import run_compare  # noqa: E402
from catok.policy.latency import add_interleaved_latency  # noqa: E402
from catok.policy.model import VLAPolicy  # noqa: E402
from catok.policy.report import write_results  # noqa: E402
from catok.policy.rollout import evaluate_policy  # noqa: E402
from catok.policy.train import PolicyTrainConfig  # noqa: E402

LATENCY_TARGET = 1.7  # FAST's end-to-end latency per chunk over CATok's
STEPS_TARGET = 0.5  # fraction of the training steps within which CATok reaches the best baseline


def check_targets(comparison: dict) -> list[dict]:
    """The targets, judged on ``catok.policy.report.comparison`` figures: a list of
    ``{"target", "measured", "met"}`` (``met`` None where the run has nothing to judge)."""
    out = []
    judged = comparison.get("catok_judged", "catok")
    v = comparison.get("catok_vs_best_baseline")
    if v is not None:
        best = v["best_baseline"]
        against = (f"best baseline {best} {v['best_baseline_success']:.3f}" if best
                   else "no baseline (BIN, FAST, OAT) in this run")
        out.append({
            "target": "CATok highest mean success",
            "measured": f"{judged} {v['catok']:.3f}; {against}",
            "met": None if best is None else bool(v["catok"] > v["best_baseline_success"]),
        })
    t = comparison.get("catok_steps_to_best_baseline")
    if t is not None:
        frac = t["fraction_of_steps"]
        out.append({
            "target": f"CATok reaches the best baseline ({t['best_baseline']}, {t['level']:.3f}) within "
                      f"{STEPS_TARGET:g} of the steps",
            "measured": f"first reached at step {t['step']}" + ("" if frac is None else f" ({frac:.2f})")
                        + f"; {t['note']}",
            "met": bool(t["step"] is not None and t["level"] > 0 and frac <= STEPS_TARGET),
        })
    lat = comparison.get("latency_vs_fast")
    if lat is not None:
        out.append({
            "target": f"End-to-end latency >= {LATENCY_TARGET:g}x lower than FAST",
            "measured": f"FAST / CATok = {lat['fast_over_catok']:.2f}x total, {lat['generate_ratio']:.2f}x "
                        f"generation; {lat['measured']}",
            "met": bool(lat["fast_over_catok"] >= LATENCY_TARGET),
        })
    return out


def judge(results: dict, out: Path) -> None:
    """Add the targets to ``results`` and rewrite ``out/results.{json,md}`` and the plots."""
    results["targets"] = check_targets(results.get("comparison", {}))
    write_results(results, out)
    for t in results["targets"]:
        verdict = "no verdict" if t["met"] is None else ("met" if t["met"] else "NOT met")
        print(f"[{verdict}] {t['target']}: {t['measured']}")


def catok_tokenizer(out: Path) -> tuple[str, str]:
    """(spec, note) of the CATok tokenizer to use."""
    run = ROOT / "runs" / "core_curve" / "run"
    core = ROOT / "benchmarks" / "results" / "core.json"
    if (run / "model.safetensors").is_file() and core.is_file() and "decode_chunks_per_s" in core.read_text():
        return str(run), "CATok: the finished 2-hour small-preset core run (runs/core_curve/run)"
    ckpt = run / "checkpoint"
    if (ckpt / "model.safetensors").is_file():
        snap = out / "catok_snapshot"
        if snap.exists():
            shutil.rmtree(snap)
        snap.mkdir(parents=True)
        for name in ("config.json", "model.safetensors", "normalizer.json"):
            shutil.copy2(ckpt / name, snap / name)
        state = json.loads((ckpt / "state.json").read_text())
        return str(snap), (
            f"CATok: a snapshot of the still-running small-preset core run at step {state['step']} "
            f"(batch 64, same MT10 data), not the finished 2-hour tokenizer"
        )
    return "catok", "CATok: a small-preset CATok fitted here for the tokenizer budget"


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--data", default="metaworld-mt10", help="a path or a bundled name")
    p.add_argument("--vision", help="a vision tower (siglip-tiny ...): image + state policies")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--episodes", type=int, default=3, help="episodes per task at the curve points")
    p.add_argument("--final-episodes", type=int, default=5)
    p.add_argument(
        "--eval-fractions",
        default="0.125,0.25,0.375,0.5,0.75,1.0",
        help="fractions of the training steps at which the training-efficiency curve is evaluated",
    )
    p.add_argument("--tokenizers", default="catok,fast,bin,oat", help="NAME or LABEL=FOLDER, comma separated")
    p.add_argument("--tokenizer-budget-s", type=float, default=150.0)
    p.add_argument(
        "--tokenizer-steps",
        type=int,
        help="fit OAT for this many steps instead of --tokenizer-budget-s seconds (load-independent)",
    )
    p.add_argument(
        "--tasks",
        help="Meta-World tasks of the closed-loop evaluation (mt10, mt50 or names); "
        "default: the tasks the data's episodes name",
    )
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "policy_mt10"))
    p.add_argument("--work", default=str(ROOT / "runs" / "policy_mt10"))
    p.add_argument(
        "--latency-only",
        action="store_true",
        help="re-measure the round-robin latency of the finished policies in WORK/policies and "
        "update OUT/results.json",
    )
    p.add_argument("--latency-chunks", type=int, default=30)
    p.add_argument(
        "--fast-relaxed",
        action="store_true",
        help="also evaluate the finished FAST policy with relaxed (pad/truncate) decoding",
    )
    p.add_argument(
        "--catok-prefix",
        default="",
        help="with --latency-only: also evaluate and time every finished CATok policy (labels "
        "starting with 'catok', and 'default') generating only its first k tokens (anytime decoding), e.g. 8,12",
    )
    args = p.parse_args()
    torch.set_num_threads(1)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    work = Path(args.work)
    if args.latency_only:
        results = json.loads((Path(args.out) / "results.json").read_text())
        folders = {k: work / "policies" / k for k in results["tokenizers"]}
        # Every CATok policy of the run (labels starting with "catok", and "default") with more than k tokens.
        prefix = {
            f"{base}@{k}": (base, int(k))
            for k in args.catok_prefix.split(",")
            if k
            for base, r in results["tokenizers"].items()
            if (base.startswith("catok") or base == "default") and int(k) < r["tokens_per_chunk_train"]
        }
        add_interleaved_latency(
            results, folders, load_data(results["setup"]["data"]), args.latency_chunks, prefix
        )
        for label, (base, k) in prefix.items():
            r = evaluate_policy(
                VLAPolicy.from_pretrained(folders[base]),
                results["setup"]["tasks"],
                results["setup"]["episodes_per_task_final"],
                seed=results["setup"]["train"]["seed"],
                latency_chunks=0,
                prefix_tokens=k,
            )
            k_full = results["tokenizers"][base]["tokens_per_chunk_train"]
            name = f"{label}: {base} generating only its first {k} of {k_full:.0f} tokens (same policy)"
            r.update(latency_key=label, label=label, anytime=True)  # for the latency-vs-success plot
            results.setdefault("variants", {})[name] = r
        if args.fast_relaxed and "fast" in folders:
            r = evaluate_policy(
                VLAPolicy.from_pretrained(folders["fast"]),
                results["setup"]["tasks"],
                results["setup"]["episodes_per_task_final"],
                seed=results["setup"]["train"]["seed"],  # the run's own held-out episodes
                decode_mode="relaxed",
                latency_chunks=0,
            )
            r.update(latency_key="fast", label="fast relaxed", anytime=False)  # relaxed decode costs FAST's
            results.setdefault("variants", {})["fast, relaxed decoding (same policy)"] = r
        print(json.dumps(results["latency_interleaved"], indent=2))
        judge(results, Path(args.out))
        return 0
    notes = [
        "CPU scale: a randomly initialised 0.9-1.5 M-parameter Llama trained from scratch for a few "
        "minutes per tokenizer, vs the paper's pretrained multi-billion-parameter VLMs trained for 10^4-10^5 "
        "GPU steps; absolute success is not comparable to the paper's."
    ]
    if args.vision:
        notes.append(
            f"Images: every policy has a random {args.vision} vision tower (SigLIP) + linear projector; "
            f"its patch embeddings lead the prefix; images rendered headless (EGL) from the "
            f"corner camera, as in the data ({args.data})"
        )
    specs = {}
    for item in args.tokenizers.split(","):
        name, _, folder = item.partition("=")
        if folder:
            specs[name] = folder
            notes.append(f"{name}: the tokenizer in {folder}")
        elif name == "catok":
            spec, note = catok_tokenizer(work)
            specs[name] = spec
            notes.append(note)
        else:
            specs[name] = name
    if specs.get("oat") == "oat":
        steps, seconds = args.tokenizer_steps, args.tokenizer_budget_s
        budget = f"{steps} steps" if steps else f"{seconds:.0f} s"
        notes.append(f"OAT: CPU-sized config fitted here for {budget}")
    cfg = PolicyTrainConfig(
        steps=args.steps,
        seed=args.seed,
        batch_size=args.batch_size,
        warmup_steps=min(100, args.steps // 10),
        log_every=50,
        save_every=args.steps,
    )
    Path(args.out).mkdir(parents=True, exist_ok=True)
    res = run_compare(
        specs,
        args.data,
        args.out,
        vision=args.vision,
        seed=args.seed,
        train_config=cfg,
        episodes=args.episodes,
        final_episodes=args.final_episodes,
        eval_fractions=[float(f) for f in args.eval_fractions.split(",")],
        tokenizer_budget_s=args.tokenizer_budget_s,
        tokenizer_steps=args.tokenizer_steps,
        tasks=args.tasks,
        notes=notes,
    )
    # Move the bulky per-tokenizer folders out of the results folder into the scratch one.
    for sub in ("policies", "tokenizers"):
        src = Path(args.out) / sub
        if src.exists():
            dst = work / sub
            if dst.exists():
                shutil.rmtree(dst)
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(str(src), str(dst))
    judge(res, Path(args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
