"""Learning curve of the CPU `small` preset on the bundled Meta-World MT10 data.

Trains for a wall-clock budget (default 120 minutes) with the cosine schedule laid over the whole
budget (the step count is set from the measured step time), and evaluates the tokenizer on every
chunk of the held-out episodes at the milestones (default 10, 30, 60, 120 minutes): VRR at each
sigma, MSE, codebook usage, for 1 and 10 flow steps. The same is measured (1 flow step) on as many chunks
of the training episodes, to tell underfitting from overfitting. Results are rewritten after every
milestone:

    benchmarks/results/core.json, benchmarks/results/core.md

Usage: python benchmarks/core_curve.py [--minutes 120] [--milestones 10,30,60,120] [--threads 1]
           [--encode-search 4]

`--encode-search M[,M2]` also scores every milestone with encode-time search over M candidate codes
per token (`catok.search`; the same weights, only the encoding differs). Its evaluation time counts
against the wall-clock budget, like the plain evaluation's.

`--rescore FOLDER` trains nothing: it scores a tokenizer saved by a curve's run (its published or its
last-step weights) on the held-out episodes recorded in `--out`, plain and with every
`--encode-search` setting, and records that under `rescored` in the same file, so that a curve run
before the search existed carries its searched figures in its own result file:

    python benchmarks/core_curve.py --rescore runs/last/k8-2h-last --encode-search 4,8 \
        --out benchmarks/results/core_k8.json --threads 2
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from pathlib import Path

import numpy as np
import torch

from catok import CATokTokenizer, get_preset
from catok.data import load_data
from catok.data.episodes import ChunkDataset, add_training_episodes, split_data
from catok.evaluate import evaluate_tokenizer, measure_throughput
from catok.metrics import machine_info
from catok.search import check_search
from catok.train import train

RESULTS = Path(__file__).resolve().parent / "results"


def write_results(path_json: Path, result: dict) -> None:
    path_json.write_text(json.dumps(result, indent=2) + "\n")
    lines = [
        f"# CATok `{result['preset']}` on {result['data']} (held-out episodes, K={result['num_tokens']})",
        "",
        f"Budget {result['budget_minutes']} min, {result['threads']} threads, lr {result['lr']}, batch "
        f"{result['batch_size']}, warm-up then cosine decay laid over the wall-clock budget. "
        + (
            f"Trained on {result['train_episodes']} episodes: the bundled training episodes plus all "
            f"{result['extra_train']['episodes']} of `{result['extra_train']['source']}` (`--extra-train`). "
            if result.get("extra_train")
            else ""
        )
        + f"{result['val_chunks']} held-out chunks from {result['val_episodes']} episodes. Seed "
        f"{result.get('seed', 0)}; load average {result['loadavg_start'][0]:.2f} at the start"
        + (f", {result['loadavg_end'][0]:.2f} at the end." if "loadavg_end" in result else "."),
        "",
        "| minutes | step | decode steps | MSE | VRR@0.005 | VRR@0.01 | VRR@0.02 | VRR@0.05 | codes used |"
        " training chunks: MSE | VRR@0.02 |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in result["curve"]:
        for s in ("1", "10"):
            b = c["by_decode_steps"][s]
            lines.append(
                f"| {c['minutes']:.1f} | {c['step']} | {s} | {b['mse']:.5f} | "
                + " | ".join(f"{b['vrr'][k]:.3f}" for k in ("0.005", "0.01", "0.02", "0.05"))
                + f" | {c['codes_used']} | "
                + (
                    f"{c['train_chunks']['mse']:.5f} | {c['train_chunks']['vrr']['0.02']:.3f} |"
                    if "train_chunks" in c and s == "1"
                    else "– | – |"
                )
            )
    if "decode_chunks_per_s" in result:
        lines += [
            "",
            "Throughput (chunks/s): "
            + ", ".join(
                [f"encode {k} {v:,.0f}" for k, v in result["encode_chunks_per_s"].items()]
                + [f"decode {k} {v:,.0f}" for k, v in result["decode_chunks_per_s"].items()]
            )
            + f" ({result['threads']} thread(s); load averages above)",
        ]
    if "rescored" in result:
        r = result["rescored"]
        f = r["final_milestone"]
        lines += [
            "",
            f"## Rescored: `{r['folder']}`, with encode-time search",
            "",
            f"`{r['command']}` ({r['threads']} threads, load average {r['loadavg_start'][0]:.2f} at the "
            f"start, "
            f"{r['loadavg_end'][0]:.2f} at the end). The same held-out chunks, 1 flow step; the curve's last "
            f"milestone (step {f['step']}) had VRR@0.02 {f['vrr']['0.02']:.3f}, MSE {f['mse']:.5f}.",
            "",
            "| encoding | MSE | VRR@0.005 | VRR@0.01 | VRR@0.02 | VRR@0.05 | encode s |",
            "|---|---|---|---|---|---|---|",
        ]
        rows = [("nearest codes", r["plain"])] + [
            (f"search, {k} candidates", b) for k, b in r["search"].items()
        ]
        for name, b in rows:
            lines.append(
                f"| {name} | {b['mse']:.5f} | "
                + " | ".join(f"{b['vrr'][k]:.3f}" for k in ("0.005", "0.01", "0.02", "0.05"))
                + f" | {b.get('encode_seconds', float('nan')):.1f} |"
            )
    if any("search" in c for c in result["curve"]):
        lines += ["", "Milestones with encode-time search (1 flow step):", ""]
        for c in result["curve"]:
            for k, b in c.get("search", {}).items():
                lines.append(
                    f"- {c['minutes']:.1f} min, {k} candidates: MSE {b['mse']:.5f}, "
                    f"VRR@0.02 {b['vrr']['0.02']:.3f}"
                )
    m = result["machine"]
    lines += [
        "",
        f"Machine: {m['platform']}, {m['cpu_count']} CPUs, torch {m['torch']}, python {m['python']}.",
    ]
    path_json.with_suffix(".md").write_text("\n".join(lines) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=120.0)
    ap.add_argument("--milestones", default="10,30,60,120")
    ap.add_argument(
        "--threads",
        type=int,
        default=1,
        help="1 by default: on a shared 2-core machine two threads thrash when the other core is busy",
    )
    ap.add_argument("--preset", default="small")
    ap.add_argument("--num-tokens", type=int, help="override the preset's K (CATokConfig.with_num_tokens)")
    ap.add_argument("--data", default="metaworld-mt10")
    ap.add_argument("--out", default=str(RESULTS / "core.json"))
    ap.add_argument("--work", default="runs/core_curve")
    ap.add_argument(
        "--extra-train",
        default=None,
        help="a data spec whose episodes are all added to the training episodes; the held-out episodes "
        "stay those of --data, so the curve is scored on the same chunks as without it",
    )
    ap.add_argument("--encode-search", default="", help="M[,M2]: also score with encode-time search")
    ap.add_argument(
        "--rescore", default=None, help="no training: score this saved tokenizer of the curve in --out"
    )
    args = ap.parse_args()
    searches = [int(m) for m in args.encode_search.split(",") if m.strip()]
    for m in searches:
        check_search(m)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    torch.set_num_threads(args.threads)
    if args.rescore:
        if not searches:
            raise SystemExit("--rescore needs --encode-search M (the plain score is in the curve already)")
        rescore(Path(args.rescore), Path(args.out), searches, args.threads)
        return
    preset = get_preset(args.preset)
    data = load_data(args.data)
    split = split_data(data, preset.train.val_fraction, preset.train.seed)
    extra_info = None
    if args.extra_train:
        data, split, extra_info = add_training_episodes(data, split, load_data(args.extra_train))
    model_cfg = preset.model.replace(action_dim=data.action_dim)
    if args.num_tokens:
        model_cfg = model_cfg.with_num_tokens(args.num_tokens)
    work = Path(args.work)
    budget_s = args.minutes * 60
    # The cosine schedule runs on wall-clock time (robust to a shared, noisy machine); `steps`
    # only bounds the run.
    steps = 10**9
    train_cfg = preset.train.replace(
        steps=steps, schedule_seconds=budget_s, eval_every=2000, save_every=2000, log_every=100
    )
    milestones = sorted(float(m) for m in args.milestones.split(",") if float(m) <= args.minutes)
    val_eps = None
    result: dict = {
        "preset": args.preset,
        "data": args.data,
        "num_tokens": model_cfg.num_tokens,
        "budget_minutes": args.minutes,
        "threads": args.threads,
        "lr": train_cfg.lr,
        "batch_size": train_cfg.batch_size,
        "seed": train_cfg.seed,
        "ema_decay": train_cfg.ema_decay,
        "extra_train": extra_info,
        "train_episodes": int(len(split.train)),
        "loadavg_start": os.getloadavg(),
        "curve": [],
        "machine": machine_info(),
    }
    out_json = Path(args.out)
    out_json.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    pending = list(milestones)
    state: dict = {}

    def callback(step: int, model, normalizer) -> bool:
        nonlocal val_eps
        minutes = (time.perf_counter() - t0) / 60
        if not pending or minutes < pending[0]:
            return False
        pending.pop(0)
        if val_eps is None:
            val_eps = split.val
            state["val"] = ChunkDataset(data, val_eps, model_cfg.horizon).chunks()
            # As many training chunks as held-out ones, fixed once: the gap between the two says
            # whether the run is underfit (both low) or overfit (training far better).
            train_ds = ChunkDataset(data, split.train, model_cfg.horizon)
            pick = np.random.default_rng(0).choice(
                len(train_ds), size=min(len(train_ds), len(state["val"])), replace=False
            )
            state["train"] = train_ds.chunks(np.sort(pick))  # reads only the chosen chunks
        tok = CATokTokenizer(model_cfg, normalizer, model)
        report = evaluate_tokenizer(tok, state["val"], measure_speed=False)
        report_train = evaluate_tokenizer(tok, state["train"], measure_speed=False)
        searched = {
            str(m): _block(evaluate_tokenizer(tok, state["val"], measure_speed=False, search=m))
            for m in searches
        }
        model.train()
        point = {
            "minutes": round(minutes, 2),
            "step": step,
            "mse": report["steps1"]["mse"],
            "vrr": report["steps1"]["vrr"],
            "codes_used": report["codebook"]["codes_used"],
            "perplexity": report["codebook"]["perplexity"],
            "by_decode_steps": {"1": report["steps1"], "10": report["steps10"]},
            "train_chunks": {"mse": report_train["steps1"]["mse"], "vrr": report_train["steps1"]["vrr"]},
        }
        if searched:
            point["search"] = searched
        result["curve"].append(point)
        result.update(
            train_minutes=point["minutes"],
            mse=point["mse"],
            vrr=point["vrr"],
            mse_steps10=report["steps10"]["mse"],
            vrr_steps10=report["steps10"]["vrr"],
            val_chunks=len(state["val"]),
            val_episodes=len(val_eps),
            split={
                "val": [int(e) for e in val_eps],
                "seed": train_cfg.seed,
                "val_fraction": train_cfg.val_fraction,
            },
            loadavg_now=os.getloadavg(),
        )
        logging.info(
            "milestone %.1f min (step %d): MSE %.5f VRR@0.02 %.3f (1 step) %.3f (10 steps), %d codes",
            minutes,
            step,
            point["mse"],
            point["vrr"]["0.02"],
            report["steps10"]["vrr"]["0.02"],
            point["codes_used"],
        )
        write_results(out_json, result)
        return not pending

    res = train(data, model_cfg, train_cfg, work / "run", progress=False, callback=callback, split=split)
    x = res.tokenizer.normalizer.normalize(torch.from_numpy(state["val"][:256])).numpy()
    tp = measure_throughput(res.tokenizer, x)
    result["encode_chunks_per_s"] = {"batch1": tp["encode_batch1"], "batch256": tp["encode_batch256"]}
    result["decode_chunks_per_s"] = {
        "batch1_steps1": tp["decode_batch1_steps1"],
        "batch256_steps1": tp["decode_batch256_steps1"],
        "batch1_steps10": tp["decode_batch1_steps10"],
        "batch256_steps10": tp["decode_batch256_steps10"],
    }
    result["final_step"] = res.steps
    result["loadavg_end"] = os.getloadavg()
    write_results(out_json, result)
    logging.info("wrote %s", out_json)


def _block(report: dict) -> dict:
    b = report["steps1"]
    out = {"mse": b["mse"], "vrr": b["vrr"]}
    if "encode_seconds" in report:
        out["encode_seconds"] = report["encode_seconds"]
    return out


def rescore(folder: Path, out_json: Path, searches: list[int], threads: int) -> None:
    """Score a saved tokenizer of the curve in ``out_json`` on its held-out chunks, plain and searched."""
    if not out_json.is_file():
        raise FileNotFoundError(
            f"--out {out_json} does not exist: --rescore adds to the result file of a finished curve"
        )
    result = json.loads(out_json.read_text())
    tok = CATokTokenizer.from_pretrained(folder)
    split_file = folder / "split.json"
    if split_file.is_file():
        val_saved = [int(e) for e in json.loads(split_file.read_text())["val"]]
        if val_saved != result["split"]["val"]:
            raise ValueError(
                f"{folder} was trained on another split than {out_json} (held-out episodes "
                f"{val_saved[:5]}... "
                f"against {result['split']['val'][:5]}...): rescore the weights of this curve's own run"
            )
    if tok.num_tokens != result["num_tokens"]:
        raise ValueError(f"{folder} has K={tok.num_tokens}, {out_json} is a K={result['num_tokens']} curve")
    load_start = os.getloadavg()
    data = load_data(result["data"])
    val = ChunkDataset(data, np.asarray(result["split"]["val"]), tok.horizon).chunks()
    plain = evaluate_tokenizer(tok, val, measure_speed=False)
    final = result["curve"][-1]
    entry = {
        "command": f"python benchmarks/core_curve.py --rescore {folder} --encode-search "
        f"{','.join(map(str, searches))} --out {out_json.as_posix()} --threads {threads}",
        "folder": str(folder),
        "threads": threads,
        "loadavg_start": load_start,
        "plain": _block(plain),
        "final_milestone": {"step": final["step"], "vrr": final["vrr"], "mse": final["mse"]},
        "search": {},
    }
    for m in searches:
        entry["search"][str(m)] = _block(evaluate_tokenizer(tok, val, measure_speed=False, search=m))
        logging.info("search %d: VRR@0.02 %.3f", m, entry["search"][str(m)]["vrr"]["0.02"])
    entry["loadavg_end"] = os.getloadavg()
    entry["machine"] = machine_info()
    result["rescored"] = entry
    write_results(out_json, result)
    logging.info("rescored %s into %s: plain VRR@0.02 %.3f", folder, out_json, entry["plain"]["vrr"]["0.02"])


if __name__ == "__main__":
    main()
