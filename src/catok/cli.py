"""The ``catok`` command line: train, eval, data (metaworld, info), presets."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

# Bad input: the library's validation raises ValueError / FileNotFoundError naming the bad value.
USER_ERRORS = (ValueError, FileNotFoundError)


def is_user_error(e: BaseException) -> bool:
    """True for bad input and for a missing optional package (exit code 2, one line on stderr).

    Anything else (KeyError, TypeError, AttributeError, an ImportError inside ``catok`` ...) is a
    programming error: the CLI lets it propagate with its traceback.
    """
    if isinstance(e, USER_ERRORS):
        return True
    if isinstance(e, ImportError):
        missing = e if isinstance(e, ModuleNotFoundError) else e.__cause__
        name = getattr(missing, "name", None) or "catok"
        return isinstance(missing, ModuleNotFoundError) and name.split(".")[0] != "catok"
    return False


DATA_HELP = (
    "a path (LeRobot folder, .hdf5, .zarr, .npz, memmap folder), a bundled name (metaworld-mt10), "
    "or a mixture PATH:WEIGHT,PATH:WEIGHT; PATH@DIMS keeps only those action dims"
)


def _data_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--format", default=None, help="npz, memmap, hdf5, zarr or lerobot (default: detected)")
    p.add_argument("--action-key", help="action array/column (default: the format's usual name)")
    p.add_argument("--state-key", help="optional state array/column, e.g. observation.state")


def _load_data(args: argparse.Namespace, check: bool = True):
    from .data import load_data

    return load_data(
        args.data, format=args.format, action_key=args.action_key, state_key=args.state_key, check=check
    )


def _positive_int(flag: str):
    """An argparse ``type`` that refuses anything but an int >= 1, naming the value."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{flag} must be a positive integer, got {text!r}") from None
        if value < 1:
            raise argparse.ArgumentTypeError(f"{flag} must be a positive integer, got {value}")
        return value

    return parse


def _set_threads(n: int | None) -> None:
    if n:
        import torch

        torch.set_num_threads(n)


def cmd_presets(args: argparse.Namespace) -> int:
    from .presets import PRESETS

    for p in PRESETS.values():
        m, t = p.model, p.train
        print(
            f"{p.name:9s} H={m.horizon:<3d} K={m.num_tokens:<3d} |C|={m.vocab_size:<5d} width={m.width:<4d} "
            f"layers={m.encoder.depth}+{m.decoder.depth} batch={t.batch_size:<4d} lr={t.lr:g} "
            f"steps={t.steps:<7d} {p.description}"
        )
    return 0


def _overrides(args: argparse.Namespace, train_cfg):
    changes = {
        k: getattr(args, k)
        for k in ("steps", "batch_size", "lr", "seed", "ema_decay", "discrete_levels", "eval_max_chunks")
        if getattr(args, k, None) is not None
    }
    if changes.get("steps") is not None:
        changes.setdefault("eval_every", min(train_cfg.eval_every, changes["steps"]))
        changes.setdefault("save_every", min(train_cfg.save_every, changes["steps"]))
    return train_cfg.replace(**changes)


def cmd_train(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from .evaluate import evaluate_tokenizer, format_report
    from .presets import get_preset
    from .sizing import DEFAULT_PRESET, VOCAB_SIZES, parse_num_tokens
    from .train import train

    _set_threads(args.threads)
    num_tokens = parse_num_tokens(args.num_tokens)  # a bad K is refused before any data is read
    if args.target_vrr is not None and num_tokens not in (None, "auto"):
        raise ValueError(f"--target-vrr sizes K, so it cannot go with --num-tokens {num_tokens}")
    if args.preset is None and num_tokens is None:  # the default: K chosen from the data
        num_tokens = "auto"
    preset = get_preset(args.preset or DEFAULT_PRESET)
    if num_tokens == "auto":
        print(f"preset {preset.name}, K chosen from the data (--num-tokens auto)"
              + (f", target VRR {args.target_vrr}" if args.target_vrr is not None else ", target: FAST's "
                 "VRR@0.02 and VRR@0.05 on the validation episodes"))
    data = _load_data(args)
    from .action_transform import ActionTransform  # --encoded-dims, --relative-dims, --normalization-mode

    transform = ActionTransform.from_options(data.action_dim, args.encoded_dims, args.relative_dims,
                                             args.state_key, args.normalization_mode)
    data = transform.apply(data) if transform is not None else data
    seed = preset.train.seed if args.seed is None else args.seed
    split, extra_info = None, None
    if args.extra_train:
        from .data import load_data
        from .data.episodes import add_training_episodes, split_data

        # The held-out episodes are those of --data alone (the seeded split), so the run is scored on
        # the same chunks as one without the extra episodes.
        base_split = split_data(data, preset.train.val_fraction, seed)
        data, split, extra_info = add_training_episodes(data, base_split, load_data(args.extra_train))
        print(f"--extra-train: {extra_info['episodes']} episodes of {args.extra_train} added to the "
              f"{len(base_split.train)} training episodes of {args.data}")
    model_cfg = preset.model.replace(action_dim=data.action_dim)
    if args.horizon is not None:
        model_cfg = model_cfg.replace(horizon=args.horizon)
    if isinstance(num_tokens, int):
        model_cfg = model_cfg.with_num_tokens(num_tokens)
    vocab_sizes = None
    chosen_vocab = args.codebook_size == "auto" or (args.codebook_size is None and args.preset is None)
    if chosen_vocab and model_cfg.quantizer.kind == "linear" and num_tokens == "auto":
        vocab_sizes = VOCAB_SIZES  # chosen with K, on the validation episodes (catok.sizing)
        print(f"the vocabulary chosen from {list(VOCAB_SIZES)} codes with K (--codebook-size N keeps N)")
    elif args.codebook_size:
        from .data.episodes import split_data
        from .sizing import suggested_codebook_size

        size = args.codebook_size
        if size == "auto" and model_cfg.quantizer.grid:  # a fixed grid has no entries for the data to fill
            size = str(model_cfg.quantizer.codebook_size)
            print(f"--codebook-size auto: the {model_cfg.quantizer.kind!r} quantizer is a fixed grid whose "
                  f"entries need no training data; keeping its {size} codes")
        elif size == "auto":  # the capacity rule on the training episodes of this split
            train_eps = (split_data(data, preset.train.val_fraction, seed) if split is None else split).train
            rows = int((data.episode_ends[train_eps] - data.episode_starts[train_eps]).sum())
            size = min(suggested_codebook_size(rows, model_cfg.horizon, model_cfg.num_tokens),
                       model_cfg.quantizer.codebook_size)
            print(f"--codebook-size auto: {size} codes for {rows} training steps")
        elif not size.isdigit() or int(size) < 2:
            raise ValueError(f"--codebook-size must be an integer >= 2 or 'auto', got {size!r}")
        model_cfg = model_cfg.replace(quantizer=replace(model_cfg.quantizer, codebook_size=int(size)))
    if args.ablation:
        from .presets import ablation_config

        model_cfg = ablation_config(model_cfg, args.ablation)
    if args.tail_dropout is not None:
        model_cfg = model_cfg.replace(decoder=replace(model_cfg.decoder, tail_dropout_prob=args.tail_dropout))
    if args.zero_start is not None:
        model_cfg = model_cfg.replace(loss=replace(model_cfg.loss, zero_start_fraction=args.zero_start))
    train_cfg = _overrides(args, preset.train)
    result = train(data, model_cfg, train_cfg, args.out, resume=args.resume, progress=not args.no_progress,
                   split=split, num_tokens="auto" if num_tokens == "auto" else None,
                   target_vrr=args.target_vrr,
                   vocab_sizes=vocab_sizes)
    if result.sizing is not None:
        from .sizing import describe

        model_cfg = result.tokenizer.config
        print(f"--num-tokens auto: {describe(result.sizing)}")
    if transform is not None:  # beside normalizer.json, read back by CATokTokenizer.from_pretrained
        transform.save(args.out)
        result.tokenizer.action_transform = transform
    if result.split["val"] and args.eval and _is_main():
        from .data.episodes import ChunkDataset

        val = ChunkDataset(data, np.asarray(result.split["val"]), model_cfg.horizon, train_cfg.stride)
        report = evaluate_tokenizer(result.tokenizer, val.chunks())
        report["data"] = str(args.data)
        if extra_info is not None:
            report["extra_train"] = extra_info
        report["split"] = {"seed": train_cfg.seed, "val_fraction": train_cfg.val_fraction,
                           "val": list(result.split["val"])}
        Path(args.out, "eval.json").write_text(json.dumps(report, indent=2))
        print(f"\nEvaluation on {len(result.split['val'])} held-out episodes of {args.data}:")
        print(format_report(report))
    print(f"tokenizer saved to {args.out}")
    return 0


def _is_main() -> bool:
    import torch.distributed as dist

    return not (dist.is_available() and dist.is_initialized()) or dist.get_rank() == 0


def cmd_eval(args: argparse.Namespace) -> int:
    from .data.episodes import ChunkDataset
    from .evaluate import evaluate_tokenizer, format_report
    from .tokenizer import CATokTokenizer

    _set_threads(args.threads)
    tok = CATokTokenizer.from_pretrained(args.tokenizer)
    data = _load_data(args)
    if data.action_dim != tok.action_dim:
        raise ValueError(
            f"{args.data} has {data.action_dim}-D actions but the tokenizer expects {tok.action_dim}"
        )
    episodes, split = None, None
    from .pretrained import resolve

    split_file = resolve(args.tokenizer) / "split.json"  # a folder, or a shipped tokenizer's
    if args.episodes == "val":
        if not split_file.is_file():
            raise FileNotFoundError(f"--episodes val needs {split_file}; use --episodes all")
        saved = json.loads(split_file.read_text())
        episodes = np.asarray(saved["val"], np.int64)
        if episodes.size and episodes.max() >= data.num_episodes:
            raise ValueError(f"{split_file} names episodes beyond the {data.num_episodes} of {args.data}")
        split = {"from": str(split_file), "seed": saved.get("seed"), "val": episodes.tolist()}
    ds = ChunkDataset(data, episodes, tok.horizon, args.stride)
    chunks = ds.chunks()
    if args.max_chunks and len(chunks) > args.max_chunks:
        chunks = chunks[np.linspace(0, len(chunks) - 1, args.max_chunks).astype(np.int64)]
    report = evaluate_tokenizer(
        tok, chunks, measure_speed=not args.no_speed, search=args.search, sweeps=args.sweeps
    )
    report["data"] = str(args.data)
    report["episodes"] = args.episodes
    report["split"] = split
    print(format_report(report))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=2))
        print(f"wrote {args.json}")
    return 0


def cmd_data_metaworld(args: argparse.Namespace) -> int:
    from .data.metaworld import generate_metaworld, save_npz

    arrays, summary = generate_metaworld(
        args.tasks,
        args.episodes_per_task,
        seed=args.seed,
        noise_std=args.noise_std,
        workers=args.workers,
        progress=not args.no_progress,
        image_size=args.image_size,
        camera=args.camera,
    )
    save_npz(args.out, arrays)
    print(f"{'task':28s} {'success':>8s} {'kept':>5s} {'mean len':>9s}")
    for task, s in summary.items():
        if isinstance(s, dict) and "success_rate" in s:
            print(f"{task:28s} {s['success_rate']:8.2f} {s['successes']:5d} {s['mean_length']:9.1f}")
    imgs = summary.get("images")
    extra = f", {imgs['size']}x{imgs['size']} images ({imgs['camera']})" if imgs else ""
    print(f"{summary['total_episodes']} episodes, {summary['total_steps']} steps{extra} -> {args.out}")
    return 0


def cmd_data_info(args: argparse.Namespace) -> int:
    from .data.info import format_info, summarize

    data = _load_data(args, check=False)
    info = summarize(data)
    print(format_info(info))
    if args.json:
        Path(args.json).write_text(json.dumps(info, indent=2))
    return 0


def cmd_analyze(args: argparse.Namespace) -> int:
    from .analysis import analyze

    _set_threads(args.threads)
    compare = [c for c in args.compare.split(",") if c] if args.compare else []
    seeds = tuple(range(args.seeds))
    result = analyze(
        args.tokenizer,
        _load_data(args),
        args.out,
        compare=compare,
        seeds=seeds,
        entropy_steps=args.entropy_steps,
        max_chunks=args.max_chunks,
        num_steps=args.num_steps,
        budget_minutes=args.budget_minutes,
        progress=not args.no_progress,
    )
    for c in result["claims"]:
        print(f"[{'supported' if c['supported'] else 'NOT supported'}] {c['claim']}: {c['measured']}")
    print(f"wrote {args.out}/analysis.json, report.md and figures")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="catok", description="CATok: causal action tokenizer")
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="train a tokenizer")
    t.add_argument("--data", required=True, help=DATA_HELP)
    _data_options(t)
    t.add_argument("--preset", help="a named preset (catok presets); default: small-lin with K chosen "
                   "from the data (--num-tokens auto)")
    t.add_argument("--out", required=True)
    t.add_argument("--steps", type=int)
    t.add_argument("--batch-size", type=int)
    t.add_argument("--lr", type=float)
    t.add_argument("--seed", type=int)
    t.add_argument("--horizon", type=_positive_int("--horizon"), help="override the preset's H")
    t.add_argument("--eval-max-chunks", type=_positive_int("--eval-max-chunks"),
                   help="validate during training on at most this many held-out chunks, evenly spaced "
                   "(default 2048; the final evaluation, eval.json, uses all of them)")
    t.add_argument("--num-tokens", type=lambda v: v if v == "auto" else _positive_int("--num-tokens")(v),
                   help="K tokens per chunk (a positive integer), or 'auto': the smallest K whose linear "
                   "start reaches --target-vrr on the validation episodes (the default without --preset; "
                   "with a preset its own K)")
    t.add_argument("--target-vrr", type=float, metavar="V", help="with --num-tokens auto: the VRR@0.02 and "
                   "VRR@0.05 K must reach (default: FAST's on the same validation chunks)")
    t.add_argument("--codebook-size", help="override the preset's |C|: an integer, or 'auto' (with the "
                   "default's K auto, and the default with no preset and no K: the smallest of 256, 1024, "
                   "4096 codes that comes near the target; "
                   "for a learned codebook the capacity rule: at most (training steps / H) x K codes, a power "
                   "of two)")
    t.add_argument("--ema-decay", type=float, help="weight EMA for validation and publishing (0 = off)")
    t.add_argument("--ablation", choices=("a", "b", "c", "d"), type=str.lower,
                   help="the paper's Table 3 variant of the preset: a (CATok, the default), b (no "
                   "conditional annealing), c (one-pass decoder with random token masking), "
                   "d (one-pass decoder)")
    t.add_argument("--tail-dropout", type=float, metavar="P",
                   help="for a share P of the training rows keep a random prefix of the tokens and zero the "
                   "rest (anytime decoding from the first k tokens; off in every preset)")
    t.add_argument("--zero-start", type=float, metavar="F",
                   help="train a share F of each batch at flow time 0 from x_0 = 0, the point one-step "
                   "decoding evaluates (docs/recipe.md, \"Zero-start rows\")")
    t.add_argument("--discrete-levels", type=int, metavar="N",
                   help="record the action dims with at most N distinct training values (a gripper's "
                   "open/closed commands) and snap their decoded values to the nearest one; 0: off "
                   "(default: the preset's, 8 in small-rvq and small-lin, 0 elsewhere)")
    t.add_argument("--encoded-dims", metavar="RANGES", help="the action dims to encode, as LeRobot writes "
                   "them: half-open ranges '0:6,7:23' (default: every dim)")
    t.add_argument("--relative-dims", metavar="DIMS", help="dims encoded relative to the state at each "
                   "chunk's first step ('0:6' or '0,1,2'; needs --state-key); decoding with state= adds it")
    t.add_argument("--normalization-mode", type=str.upper, help="QUANTILES (q01/q99, default), QUANTILE10, "
                   "MIN_MAX or IDENTITY (actions already in [-1, 1])")
    t.add_argument("--extra-train", metavar="DATA", help="more episodes, all trained on: the held-out "
                   "episodes stay those of --data, so the run is scored on the same chunks as without them")
    t.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint")
    t.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    t.add_argument("--no-eval", dest="eval", action="store_false", help="skip the final evaluation report")
    t.add_argument("--no-progress", action="store_true")
    t.set_defaults(fn=cmd_train)

    e = sub.add_parser("eval", help="evaluate a tokenizer on held-out chunks")
    e.add_argument("--tokenizer", required=True)
    e.add_argument("--data", required=True, help=DATA_HELP)
    _data_options(e)
    e.add_argument(
        "--episodes",
        choices=("val", "all"),
        default="val",
        help="val: the held-out episodes recorded in TOKENIZER/split.json; all: every episode",
    )
    e.add_argument("--stride", type=int, default=1)
    e.add_argument("--max-chunks", type=int, default=0)
    e.add_argument("--json")
    e.add_argument("--threads", type=int)
    e.add_argument("--no-speed", action="store_true", help="skip throughput measurement")
    e.add_argument(
        "--search",
        type=int,
        default=0,
        help="encode-time search (catok.search): M >= 2 candidate codes per token, chosen by decoded "
        "error; 0 (default): the VQ's nearest codes",
    )
    e.add_argument("--sweeps", type=int, default=1, help="with --search: passes over the K positions")
    e.set_defaults(fn=cmd_eval)

    d = sub.add_parser("data", help="datasets").add_subparsers(dest="data_command", required=True)
    m = d.add_parser("metaworld", help="generate Meta-World expert demonstrations (.npz)")
    m.add_argument("--tasks", default="mt10", help="mt10, mt50 or comma-separated task names")
    m.add_argument("--episodes-per-task", type=int, default=20)
    m.add_argument("--seed", type=int, default=0)
    m.add_argument("--noise-std", type=float, default=0.0, help="Gaussian action noise for diversity")
    m.add_argument("--workers", type=int, default=1)
    m.add_argument(
        "--image-size",
        type=int,
        default=0,
        help="also record an SxS RGB camera image per step (0: none; ~80 ms per frame, headless EGL)",
    )
    m.add_argument(
        "--camera", default="corner", help="Meta-World camera of the images (catok.data.metaworld.CAMERAS)"
    )
    m.add_argument("--out", required=True)
    m.add_argument("--no-progress", action="store_true")
    m.set_defaults(fn=cmd_data_metaworld)
    i = d.add_parser("info", help="summarize a dataset")
    i.add_argument("data", help=DATA_HELP)
    _data_options(i)
    i.add_argument("--json")
    i.set_defaults(fn=cmd_data_info)

    a = sub.add_parser("analyze", help="causality probes: entropy, t-SNE, prefixes, donor swap, removal")
    a.add_argument("--tokenizer", required=True, help="a CATok tokenizer folder")
    a.add_argument("--data", required=True, help=DATA_HELP)
    _data_options(a)
    a.add_argument("--out", required=True)
    a.add_argument("--compare", default="", help="e.g. fast,bin,oat,catok-b or catok-b=FOLDER")
    a.add_argument("--seeds", type=int, default=3, help="seeds of the entropy probe (for the CI)")
    a.add_argument("--entropy-steps", type=int, default=400)
    a.add_argument("--max-chunks", type=int, default=512, help="held-out chunks probed")
    a.add_argument("--num-steps", type=int, default=10, help="flow steps for prefix/removal decoding")
    a.add_argument("--budget-minutes", type=float, default=2.0, help="training budget of learned comparisons")
    a.add_argument("--threads", type=int)
    a.add_argument("--no-progress", action="store_true")
    a.set_defaults(fn=cmd_analyze)

    from .bench import add_bench_parser
    from .policy.cli import add_policy_parser

    add_bench_parser(sub)
    add_policy_parser(sub)

    pr = sub.add_parser("presets", help="list the named presets")
    pr.set_defaults(fn=cmd_presets)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )
    try:
        return args.fn(args)
    except Exception as e:
        if args.verbose or not is_user_error(e):
            raise
        print(f"catok: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
