"""``catok policy train|eval|compare``: add with ``add_policy_parser(sub)`` in ``catok.cli``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _options(args: argparse.Namespace, *names: str) -> dict:
    """The flags ``names`` as keyword arguments (each flag is named for the keyword it sets)."""
    return {name: getattr(args, name) for name in names}


def _threads(n: int | None) -> None:
    import torch

    torch.set_num_threads(n or 1)


def _train_config(args: argparse.Namespace, save_every: int):
    from .train import PolicyTrainConfig

    if getattr(args, "preset", None):  # a named setting; explicit flags still override it
        from .presets import get_policy_preset

        base = get_policy_preset(args.preset).train
        steps = args.steps if args.steps is not None else base.steps
        return base.replace(
            steps=steps,
            batch_size=args.batch_size if args.batch_size is not None else base.batch_size,
            lr=args.lr if args.lr is not None else base.lr,
            seed=args.seed,
            warmup_steps=min(base.warmup_steps, max(steps // 10, 1)),
            save_every=min(save_every, steps),
            log_every=min(base.log_every, steps),
        )
    steps = args.steps if args.steps is not None else 2000
    return PolicyTrainConfig(
        steps=steps,
        batch_size=args.batch_size if args.batch_size is not None else 64,
        lr=args.lr if args.lr is not None else 1e-3,
        seed=args.seed,
        warmup_steps=min(100, max(steps // 10, 1)),
        save_every=min(save_every, steps),
        log_every=min(50, steps),
    )


def _load_or_fit_tokenizer(spec: str, horizon: int, data, budget_s: float, seed: int):
    from ..baselines import load_tokenizer, make_tokenizer
    from .train import training_chunks

    if Path(spec).is_dir():
        return load_tokenizer(spec)
    tok = make_tokenizer(spec, horizon, data.action_dim)
    learned = spec not in ("bin", "fast")
    return tok.fit(
        training_chunks(data, horizon).chunks(), budget_seconds=budget_s if learned else None, seed=seed
    )


def cmd_policy_train(args: argparse.Namespace) -> int:
    import numpy as np

    from ..data import load_data
    from .compare import vision_options
    from .model import VLAPolicy
    from .train import CHECKPOINT_DIR, build_training_set, train_policy

    _threads(args.threads)
    data = load_data(args.data)
    cfg = _train_config(args, args.save_every)
    if args.resume:
        policy = VLAPolicy.from_pretrained(Path(args.out) / CHECKPOINT_DIR)
    else:
        tok = _load_or_fit_tokenizer(args.tokenizer, args.horizon, data, args.tokenizer_budget_s, args.seed)
        obs = np.asarray(data.observations, np.float32)
        policy = VLAPolicy.build(
            args.backbone,
            tok,
            state_mean=obs.mean(0),
            state_std=obs.std(0),
            state_dim=obs.shape[1],
            n_execute=args.n_execute,
            seed=args.seed,
            **vision_options(args.vision, data),
        )
    print(policy)
    train_set = build_training_set(policy, data)
    res = train_policy(policy, train_set, cfg, args.out, resume=args.resume, progress=not args.no_progress)
    print(f"trained {res.steps} steps; policy saved to {args.out}")
    return 0


def cmd_policy_eval(args: argparse.Namespace) -> int:
    from .._io import atomic_write_json
    from .model import VLAPolicy
    from .report import plot_results
    from .rollout import evaluate_policy, format_eval

    _threads(args.threads)
    import torch

    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    policy = VLAPolicy.from_pretrained(args.policy, tokenizer=args.tokenizer, device=device)
    options = _options(args, "seed", "max_steps", "n_execute", "num_steps", "decode_mode", "latency_chunks",
                       "prefix_tokens")
    result = evaluate_policy(policy, args.tasks, args.episodes, **options)
    result["policy"] = str(args.policy)
    report = format_eval(result)
    print(report)
    out = Path(args.out or Path(args.policy) / "eval")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "eval.json", result)
    (out / "eval.md").write_text(report)
    label = policy.config.tokenizer_name
    plot_results(
        {
            "setup": {"tasks": result["settings"]["tasks"]},
            "tokenizers": {label: {"final": result, "curve": []}},
        },
        out,
    )
    print(f"wrote {out}/eval.json, eval.md and plots")
    return 0


def cmd_policy_compare(args: argparse.Namespace) -> int:
    from .compare import run_compare

    _threads(args.threads)
    specs = {}
    for item in args.tokenizers.split(","):
        label, _, spec = item.partition("=")
        specs[label] = spec or label
    cfg = _train_config(args, 10**9)  # one checkpoint, at the end
    fractions = [float(f) for f in args.eval_at.split(",")]
    options = _options(args, "backbone", "vision", "episodes", "final_episodes", "tasks", "horizon",
                       "n_execute", "tokenizer_budget_s", "tokenizer_steps", "seed")
    res = run_compare(specs, args.data, args.out, train_config=cfg, eval_fractions=fractions,
                      progress=not args.no_progress, **options)
    print(json.dumps(res.get("comparison", {}), indent=2))
    print(f"wrote {args.out}/results.json, results.md and plots")
    return 0


def add_policy_parser(sub) -> argparse.ArgumentParser:
    """Add ``policy train|eval|compare`` to the ``catok`` sub-command parsers ``sub``."""
    p = sub.add_parser("policy", help="VLA policies on Hugging Face causal LMs over action tokens")
    ps = p.add_subparsers(dest="policy_command", required=True)

    def common_train(q):
        q.add_argument("--data", default="metaworld-mt10", help="a path or a bundled name")
        q.add_argument(
            "--backbone",
            default="llama-tiny",
            help="llama-tiny, qwen2-tiny, llama-test, a config JSON or a local model folder "
            "(a causal LM, or a PaliGemma folder: its vision tower is used)",
        )
        q.add_argument(
            "--vision",
            help="image input through a vision tower: siglip-tiny, siglip-test or a vision config "
            "JSON (the data must carry images: catok data metaworld --image-size S)",
        )
        q.add_argument("--steps", type=int, help="default 2000 (or the preset's)")
        q.add_argument("--batch-size", type=int, help="default 64 (or the preset's)")
        q.add_argument("--lr", type=float, help="default 1e-3 (or the preset's)")
        q.add_argument("--preset", help="named training settings: libero, bridge, robotwin (the paper's, "
                       "GPU-scale) or cpu; flags override it")
        q.add_argument("--seed", type=int, default=0)
        q.add_argument("--horizon", type=int, default=20, help="H of tokenizers fitted here")
        q.add_argument("--n-execute", type=int, default=10, help="actions executed per chunk")
        q.add_argument(
            "--tokenizer-budget-s", type=float, default=180.0, help="fit budget of learned tokenizers"
        )
        q.add_argument("--threads", type=int, default=1)
        q.add_argument("--no-progress", action="store_true")

    t = ps.add_parser("train", help="train a policy on one tokenizer")
    t.add_argument(
        "--tokenizer", required=True, help="a tokenizer folder, or bin|fast|oat|catok|catok-b|... to fit"
    )
    t.add_argument("--out", required=True)
    t.add_argument("--save-every", type=int, default=500)
    t.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint")
    common_train(t)
    t.set_defaults(fn=cmd_policy_train)

    e = ps.add_parser("eval", help="closed-loop Meta-World evaluation of a policy folder")
    e.add_argument("--policy", required=True)
    e.add_argument("--tokenizer", help="override the policy's tokenizer/ copy (checked to match)")
    e.add_argument("--tasks", default="mt10")
    e.add_argument("--episodes", type=int, default=5, help="held-out episodes per task")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--max-steps", type=int, help="episode limit (default: max_path_length, 500)")
    e.add_argument("--n-execute", type=int, help="default: the policy's")
    e.add_argument("--num-steps", type=int, default=1, help="flow steps of CATok decoding")
    e.add_argument("--decode-mode", choices=("strict", "relaxed"), default="strict")
    e.add_argument(
        "--prefix-tokens",
        type=int,
        help="anytime decoding (catok, oat): generate only the first k tokens, decode with the tail masked",
    )
    e.add_argument("--latency-chunks", type=int, default=30, help="chunks timed at batch 1 (0: skip)")
    e.add_argument("--out", help="folder for eval.json / eval.md / plots (default POLICY/eval)")
    e.add_argument("--threads", type=int, default=1)
    e.add_argument("--device", help="cpu, cuda, cuda:1 ... (default: cuda when available)")
    e.set_defaults(fn=cmd_policy_eval)

    c = ps.add_parser("compare", help="same backbone/data/steps/seed for each tokenizer: table and figures")
    c.add_argument("--tokenizers", default="catok,fast,bin,oat", help="NAME or LABEL=FOLDER, comma separated")
    c.add_argument("--out", required=True)
    c.add_argument("--tasks", help="evaluated tasks (mt10, mt50 or names; default: the data's tasks)")
    c.add_argument(
        "--tokenizer-steps", type=int, help="fit learned tokenizers for N steps instead of the seconds budget"
    )
    c.add_argument("--eval-at", default="0.25,0.5,1.0", help="fractions of the steps evaluated")
    c.add_argument("--episodes", type=int, default=3, help="episodes per task at the curve points")
    c.add_argument("--final-episodes", type=int, default=5)
    common_train(c)
    c.set_defaults(fn=cmd_policy_compare)
    return p
