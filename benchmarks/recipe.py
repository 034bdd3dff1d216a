"""Recipe study: which training settings make CATok precise, paired over seeds and over data kinds.

Every variant changes the `small` preset in one way (or combines winners). Each (variant, data,
seed) run trains on the episode split of that seed (the same split for every variant), validates
on the held-out episodes and records MSE and VRR with 1 and 10 flow steps. Runs go in pairs side by
side (``--jobs 2``, one thread each) so that paired variants see the same machine load.

Budgets: ``--steps N`` gives every variant N optimizer steps (a variant that costs more per step,
such as a larger batch, is marked in the table); ``--minutes M`` gives every run M minutes of wall
clock with the schedule laid over it (the fair budget for variants of different cost; run alone).

    python benchmarks/recipe.py --steps 1500 --seeds 0,1 --data metaworld-mt10,synthetic-joint \
        --variants base,ema,lr2x,zs50 --out benchmarks/results/recipe_screen

Writes OUT.json (every run, with machine, threads, load average at start and end, steps, seeds and
versions) and OUT.md (mean +- std over seeds per variant and data, and the difference to ``base``
paired by seed). Finished runs are kept in OUT.runs/ and skipped when the command is rerun.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def _q(cfg, **kw):
    return cfg.replace(quantizer=dataclasses.replace(cfg.quantizer, **kw))


def _loss(cfg, **kw):
    return cfg.replace(loss=dataclasses.replace(cfg.loss, **kw))


def _dec(cfg, **kw):
    return cfg.replace(decoder=dataclasses.replace(cfg.decoder, **kw))


def _rfsq(cfg, groups, levels):
    q = dataclasses.replace(cfg.quantizer, kind="rfsq", l2_normalize=False, fsq_levels=tuple(levels),
                            codebook_size=int(np.prod(levels)), code_dim=len(levels), rvq_groups=groups)
    return cfg.replace(quantizer=q)


def _widen(cfg, width):
    return cfg.replace(width=width)


def _deepen(cfg, depth):
    return cfg.replace(
        encoder=dataclasses.replace(cfg.encoder, depth=depth),
        decoder=dataclasses.replace(cfg.decoder, depth=depth),
    )


# name -> (description, f(model_cfg, train_cfg) -> (model_cfg, train_cfg), relative cost per step)
VARIANTS: dict[str, tuple[str, object, float]] = {
    "base": ("the preset as it is", lambda m, t: (m, t), 1.0),
    "old_lr": ("peak lr 1e-3 (the `small` preset before this study)", lambda m, t: (m, t.replace(lr=1e-3)), 1.0),  # noqa: E501
    "ema": (
        "weight EMA 0.999 for validation and publishing",
        lambda m, t: (m, t.replace(ema_decay=0.999)),
        1.0,
    ),
    "lr2x": ("peak lr 2e-3", lambda m, t: (m, t.replace(lr=2e-3)), 1.0),
    "lr4x": ("peak lr 4e-3", lambda m, t: (m, t.replace(lr=4e-3)), 1.0),
    "lr8x": ("peak lr 8e-3", lambda m, t: (m, t.replace(lr=8e-3)), 1.0),
    "lr_half": ("peak lr 5e-4", lambda m, t: (m, t.replace(lr=5e-4)), 1.0),
    "floor": ("cosine to a floor of 0.1 x peak", lambda m, t: (m, t.replace(min_lr_ratio=0.1)), 1.0),
    "bs128": ("batch 128", lambda m, t: (m, t.replace(batch_size=128)), 2.0),
    "bs32": ("batch 32", lambda m, t: (m, t.replace(batch_size=32)), 0.5),
    "thresh_low": (
        "dead-code threshold 0.003 (10x lower)",
        lambda m, t: (_q(m, dead_code_threshold=0.003, dead_code_reset_count=0.0035), t),
        1.0,
    ),
    "cb1024": ("codebook 1024", lambda m, t: (_q(m, codebook_size=1024), t), 1.0),
    "cb16k": ("codebook 16384", lambda m, t: (_q(m, codebook_size=16384), t), 1.1),
    "cd8": ("code dim 8", lambda m, t: (_q(m, code_dim=8), t), 1.0),
    "cd32": ("code dim 32", lambda m, t: (_q(m, code_dim=32), t), 1.0),
    "no_l2": ("codes not l2-normalized", lambda m, t: (_q(m, l2_normalize=False), t), 1.0),
    "alpha0": ("no smoothness term (alpha 0)", lambda m, t: (_loss(m, alpha=0.0), t), 1.0),
    "beta1": ("commitment weight beta 1.0", lambda m, t: (_loss(m, beta=1.0), t), 1.0),
    "wide96": ("width 96", lambda m, t: (_widen(m, 96), t), 1.6),
    "deep3": ("3 + 3 layers", lambda m, t: (_deepen(m, 3), t), 1.45),
    "grid": (
        "encoder over the full H x D grid (patch_dims 1), width 64",
        lambda m, t: (m.replace(encoder=dataclasses.replace(m.encoder, patch_dims=1)), t),
        2.5,
    ),
    "xpred": ("the flow network predicts x_1 (data), the solver turns it into a velocity",
              lambda m, t: (_dec(m, prediction="data"), t), 1.0),
    "tail_drop": ("tail dropout 0.5 (keep a random prefix of the tokens in training)",
                  lambda m, t: (_dec(m, tail_dropout_prob=0.5), t), 1.0),
    "direct": (
        "ablation D: VQ-VAE with the same MMDiT decoder (no flow), a diagnostic",
        lambda m, t: (_dec(m, conditional_annealing=False, objective="direct"), t),
        1.0,
    ),
    "linq": (
        "queries start from a linear read of the chunk (encoder.linear_queries; `small` has it on)",
        lambda m, t: (m.replace(encoder=dataclasses.replace(m.encoder, linear_queries=True)), t),
        1.05,
    ),
    "constq": (
        "the paper's constant queries (encoder.linear_queries off: `small` before the linq study)",
        lambda m, t: (m.replace(encoder=dataclasses.replace(m.encoder, linear_queries=False)), t),
        1.0,
    ),
    "rfsq_g8": ("residual scalar quantization, 8 latents of 4 numbers x 2 stages of levels 8 (6 bits "
                "per number)", lambda m, t: (_rfsq(m, 8, (8, 8, 8, 8)), t), 1.0),
    "rfsq_mix5": ("residual scalar quantization, 8 latents of 5 numbers of levels (8, 8, 4, 4, 4) x 2 "
                  "stages (6, 6, 4, 4 and 4 bits)", lambda m, t: (_rfsq(m, 8, (8, 8, 4, 4, 4)), t), 1.0),
    "read": ("the decoder's linear read of the masked tokens (decoder.linear_read)",
             lambda m, t: (_dec(m, linear_read=True), t), 1.0),
    "no_read": ("without the decoder's linear read (decoder.linear_read off)",
                lambda m, t: (_dec(m, linear_read=False), t), 1.0),
    "zs25": ("a quarter of each batch at t = 0 from x_0 = 0 (loss.zero_start_fraction 0.25)",
             lambda m, t: (_loss(m, zero_start_fraction=0.25), t), 1.0),
    "zs50": ("half of each batch at t = 0 from x_0 = 0 (loss.zero_start_fraction 0.5)",
             lambda m, t: (_loss(m, zero_start_fraction=0.5), t), 1.0),
    "no_anneal": (
        "ablation B: no conditional annealing",
        lambda m, t: (_dec(m, conditional_annealing=False), t),
        1.0,
    ),
    "extra": (
        "the episodes of --extra-train added to the training side (the held-out episodes unchanged)",
        lambda m, t: (m, t),
        1.0,
    ),
}


def combo(names: str):
    """A variant that applies several others in order: ``ema+zs50``."""
    parts = names.split("+")
    for p in parts:
        if p not in VARIANTS:
            raise SystemExit(f"unknown variant {p!r}; known: {', '.join(VARIANTS)}")

    def apply(m, t):
        for p in parts:
            m, t = VARIANTS[p][1](m, t)
        return m, t

    cost = float(np.prod([VARIANTS[p][2] for p in parts]))
    return " + ".join(VARIANTS[p][0] for p in parts), apply, cost


def resolve(name: str):
    return VARIANTS[name] if name in VARIANTS else combo(name)


def run_one(args) -> None:
    """Child process: one (variant, data, seed) run; prints its result as JSON on the last line."""
    import torch

    torch.set_num_threads(args.threads)
    from catok import get_preset
    from catok.data import load_data
    from catok.metrics import machine_info
    from catok.train import train

    desc, apply, cost = resolve(args.variant)
    preset = get_preset(args.preset)
    data = load_data(args.data)
    model_cfg = preset.model.replace(action_dim=data.action_dim)
    train_cfg = preset.train.replace(seed=args.seed, log_every=100, eval_every=10**9, save_every=10**9)
    if args.num_tokens:
        model_cfg = model_cfg.with_num_tokens(args.num_tokens)
    model_cfg, train_cfg = apply(model_cfg, train_cfg)
    split, extra_info = None, None
    if "extra" in args.variant.split("+"):
        from catok.data.episodes import add_training_episodes, split_data

        if not args.extra_train:
            raise SystemExit("the variant 'extra' needs --extra-train DATA")
        split = split_data(data, train_cfg.val_fraction, train_cfg.seed)  # the held-out side of base
        data, split, extra_info = add_training_episodes(data, split, load_data(args.extra_train))
    if args.minutes:
        train_cfg = train_cfg.replace(steps=10**9, schedule_seconds=args.minutes * 60)
    else:
        steps = max(int(round(args.steps / cost)), 1) if args.equal_compute else args.steps
        train_cfg = train_cfg.replace(steps=steps, warmup_steps=min(train_cfg.warmup_steps, steps // 5))
    load0 = os.getloadavg()
    start = time.perf_counter()
    result = train(data, model_cfg, train_cfg, args.workdir, progress=False, split=split)
    seconds = time.perf_counter() - start
    last = [h for h in result.history if "val_mse_steps1" in h][-1]
    prefix = prefix_metrics(result, data, model_cfg)
    out = {
        "variant": args.variant,
        "description": desc,
        "data": args.data,
        "seed": args.seed,
        "steps": result.steps,
        "seconds": seconds,
        "cost_per_step": cost,
        "threads": args.threads,
        "loadavg_start": load0,
        "loadavg_end": os.getloadavg(),
        "val_episodes": len(result.split["val"]),
        "extra_train": extra_info,
        "split_seed": result.split["seed"],
        "mse_1": last["val_mse_steps1"],
        "mse_10": last["val_mse_steps10"],
        "vrr_1": last["val_vrr_steps1"],
        "vrr_10": last["val_vrr_steps10"],
        "train_mse_1": last.get("train_mse_steps1"),
        "codes_used": last["val_codes_used"],
        "prefix": prefix,
        "model": model_cfg.to_dict(),
        "train": dataclasses.asdict(train_cfg),
        "machine": machine_info(),
    }
    print(json.dumps(out))


def prefix_metrics(result, data, model_cfg, max_chunks: int = 1024) -> dict:
    """Anytime decoding on the held-out chunks: VRR@0.02 and MSE (1 flow step) from the first k
    tokens with the rest zeroed, for k = K/4, K/2, 3K/4 and K."""
    import torch

    from catok.data.episodes import ChunkDataset
    from catok.metrics import reconstruction_metrics

    tok = result.tokenizer
    ds = ChunkDataset(data, np.asarray(result.split["val"]), model_cfg.horizon)
    pick = np.linspace(0, len(ds) - 1, min(max_chunks, len(ds))).astype(np.int64)
    x = tok.normalizer.normalize(torch.from_numpy(ds.chunks(pick)))
    model, k_all = tok.model.eval(), model_cfg.num_tokens
    out = {}
    with torch.inference_mode():
        ids = model.encode(x)
        for k in sorted({max(1, k_all // 4), k_all // 2, 3 * k_all // 4, k_all}):
            keep = (torch.arange(k_all)[None] < k).expand(ids.shape[0], -1)
            m = reconstruction_metrics(model.decode(ids, 1, keep=keep).numpy(), x.numpy())
            out[str(k)] = {"mse": m["mse"], "vrr_0.02": m["vrr"]["0.02"]}
    return out


def prefix_lines(runs: list[dict], variants: list[str], datas: list[str]) -> list[str]:
    """A table of anytime decoding (runs that recorded it): VRR@0.02 from the first k tokens."""
    lines = []
    for d in datas:
        rs = [r for r in runs if r["data"] == d and r.get("prefix")]
        if not rs:
            continue
        ks = list(rs[0]["prefix"])
        lines += [f"### {d}: anytime decoding (first k tokens, the rest zeroed; VRR@0.02 / MSE, "
                  "mean over seeds)",
                  "", "| variant | " + " | ".join(f"k = {k}" for k in ks) + " |", "|---|" + "---|" * len(ks)]
        for v in variants:
            vr = [r for r in rs if r["variant"] == v]
            if vr:
                cells = [f"{np.mean([r['prefix'][k]['vrr_0.02'] for r in vr]):.3f} / "
                         f"{np.mean([r['prefix'][k]['mse'] for r in vr]):.4f}" for k in ks]
                lines.append(f"| {v} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def aggregate(runs: list[dict], variants: list[str], datas: list[str]) -> tuple[dict, list[str]]:
    table: dict = {}
    lines = []
    for d in datas:
        base = {r["seed"]: r for r in runs if r["data"] == d and r["variant"] == "base"}
        lines += [
            f"### {d}",
            "",
            "| variant | steps | VRR@0.02 1 step | VRR@0.02 10 steps | MSE 1 step | Δ VRR@0.02 vs base (paired) | seeds |",  # noqa: E501
            "|---|---|---|---|---|---|---|",
        ]
        for v in variants:
            rs = sorted((r for r in runs if r["data"] == d and r["variant"] == v), key=lambda r: r["seed"])
            if not rs:
                continue
            v1 = np.array([r["vrr_1"]["0.02"] for r in rs])
            v10 = np.array([r["vrr_10"]["0.02"] for r in rs])
            m1 = np.array([r["mse_1"] for r in rs])
            paired = [r["vrr_1"]["0.02"] - base[r["seed"]]["vrr_1"]["0.02"] for r in rs if r["seed"] in base]
            entry = {
                "vrr_1_mean": float(v1.mean()),
                "vrr_1_std": float(v1.std()),
                "vrr_10_mean": float(v10.mean()),
                "vrr_10_std": float(v10.std()),
                "mse_1_mean": float(m1.mean()),
                "mse_1_std": float(m1.std()),
                "paired_delta_vrr_1": float(np.mean(paired)) if paired else None,
                "paired_deltas": paired,
                "seeds": [r["seed"] for r in rs],
                "steps": [r["steps"] for r in rs],
            }
            table.setdefault(d, {})[v] = entry
            delta = (
                ""
                if v == "base" or not paired
                else f"{np.mean(paired):+.3f} ({', '.join(f'{x:+.3f}' for x in paired)})"
            )
            lines.append(
                f"| {v} | {int(np.mean(entry['steps']))} | {v1.mean():.3f} ± {v1.std():.3f} | {v10.mean():.3f} ± {v10.std():.3f} | "  # noqa: E501
                f"{m1.mean():.5f} ± {m1.std():.5f} | {delta} | {len(rs)} |"
            )
        lines.append("")
    return table, lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--variants", default="base,ema,lr2x,zs50,cb1024,no_anneal")
    ap.add_argument("--data", default="metaworld-mt10")
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--minutes", type=float, default=None)
    ap.add_argument(
        "--equal-compute",
        action="store_true",
        help="with --steps: divide the steps of a variant by its relative cost per step",
    )
    ap.add_argument("--preset", default="small")
    ap.add_argument("--extra-train", default=None,
                    help="data whose episodes the variant 'extra' adds to the training side of each run")
    ap.add_argument("--num-tokens", type=int, default=None)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=str(RESULTS / "recipe_screen"))
    ap.add_argument("--note", default="", help="a sentence for the head of the results (e.g. what base was)")
    ap.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--variant", help=argparse.SUPPRESS)
    ap.add_argument("--seed", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--workdir", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        run_one(args)
        return
    variants = args.variants.split(",")
    for v in variants:
        resolve(v)
    datas, seeds = args.data.split(","), [int(s) for s in args.seeds.split(",")]
    out = Path(args.out)
    runs_dir = out.with_suffix(".runs")
    runs_dir.mkdir(parents=True, exist_ok=True)
    # Paired order: for each (data, seed), the variants back to back, so pairs share the load.
    todo = [(d, s, v) for d in datas for s in seeds for v in variants]
    started = {"time": time.time(), "loadavg": os.getloadavg()}
    procs: list[tuple[subprocess.Popen, Path]] = []

    def key_path(d, s, v):
        return runs_dir / f"{d.replace('/', '_')}__{v}__s{s}.json"

    def reap(block: bool) -> None:
        while procs and (block or any(p.poll() is not None for p, _ in procs)):
            for p, path in list(procs):
                if p.poll() is None and not block:
                    continue
                stdout, stderr = p.communicate()
                procs.remove((p, path))
                if p.returncode == 0:
                    path.write_text(stdout.strip().splitlines()[-1] + "\n")
                    r = json.loads(path.read_text())
                    print(
                        f"{r['data']} {r['variant']} seed {r['seed']}: VRR@0.02 {r['vrr_1']['0.02']:.3f} "
                        f"(10 steps {r['vrr_10']['0.02']:.3f}), {r['steps']} steps in {r['seconds']:.0f}s",
                        flush=True,
                    )
                else:
                    print(f"FAILED {path.name}:\n{stderr[-3000:]}", flush=True)
                if not block:
                    break
            if not block:
                break

    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "PYTHONPATH": str(ROOT / "src")}
    for d, s, v in todo:
        path = key_path(d, s, v)
        if path.exists():
            continue
        while len(procs) >= args.jobs:
            time.sleep(1.0)
            reap(block=False)
        work = runs_dir / "work" / path.stem
        cmd = [
            sys.executable,
            __file__,
            "--one",
            "--variant",
            v,
            "--seed",
            str(s),
            "--data",
            d,
            "--steps",
            str(args.steps),
            "--preset",
            args.preset,
            "--threads",
            str(args.threads),
            "--workdir",
            str(work),
        ]
        if args.minutes:
            cmd += ["--minutes", str(args.minutes)]
        if args.equal_compute:
            cmd += ["--equal-compute"]
        if args.num_tokens:
            cmd += ["--num-tokens", str(args.num_tokens)]
        if args.extra_train:
            cmd += ["--extra-train", args.extra_train]
        procs.append(
            (subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env), path)
        )
    while procs:
        reap(block=True)
    runs = [json.loads(p.read_text()) for d, s, v in todo if (p := key_path(d, s, v)).exists()]
    table, lines = aggregate(runs, variants, datas)
    budget = (
        f"{args.minutes} min of wall clock per run"
        if args.minutes
        else (
            f"{args.steps} steps per run"
            + (" divided by the variant's cost per step" if args.equal_compute else "")
        )
    )
    result = {
        "budget": budget,
        "note": args.note,
        "preset": args.preset,
        "seeds": seeds,
        "data": datas,
        "extra_train": args.extra_train,
        "variants": {v: {"description": resolve(v)[0], "cost_per_step": resolve(v)[2]} for v in variants},
        "jobs": args.jobs,
        "threads": args.threads,
        "started": started,
        "finished": {"time": time.time(), "loadavg": os.getloadavg()},
        "split": "catok.data.episodes.split_episodes(val_fraction=0.1, seed=SEED, groups=episode_source): "
        "the same held-out episodes for every variant of a seed",
        "table": table,
        "runs": runs,
    }
    out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    head = [
        f"# Recipe study: {budget}, seeds {seeds}, {args.jobs} runs side by side, {args.threads} thread each",
        "",
        *([args.note, ""] if args.note else []),
        f"Load average at start {started['loadavg'][0]:.2f}, at end {os.getloadavg()[0]:.2f} "
        f"(the runs' own: {min(r['loadavg_start'][0] for r in runs):.2f} to "
        f"{max(r['loadavg_start'][0] for r in runs):.2f} at their starts, "
        f"{min(r['loadavg_end'][0] for r in runs):.2f} to {max(r['loadavg_end'][0] for r in runs):.2f} "
        "at their ends). Held-out episodes (10% per seed). VRR in normalized units, 1 flow step unless said.",
        "",
        "| variant | what it changes | relative cost per step |",
        "|---|---|---|",
    ]
    head += [f"| {v} | {resolve(v)[0]} | {resolve(v)[2]:g} |" for v in variants]
    lines += prefix_lines(runs, variants, datas)
    out.with_suffix(".md").write_text("\n".join(head + [""] + lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
