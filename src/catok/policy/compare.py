"""Same backbone, same data, same steps and seed for every tokenizer: the paper-style comparison.

For each tokenizer: fit it (or load a folder), freeze it, train a policy, evaluate it in closed loop
at a few training steps (the training-efficiency curve, Figure 4a) and at the end (per-task
success, Table 1 style), and measure the end-to-end latency per chunk (generation + decoding,
Figure 4b). Results are written after every tokenizer (``results.json``, ``results.md``, PNGs;
``catok.policy.report``), so an interrupted run keeps what it finished. The figures of CATok against
the baselines are in ``results["comparison"]``; the benchmark scripts judge them against targets.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..baselines import load_tokenizer, make_tokenizer
from ..data import load_data
from ..data.metaworld import resolve_tasks
from ..metrics import machine_info
from .latency import add_interleaved_latency
from .model import VLAPolicy
from .report import comparison, write_results
from .rollout import evaluate_policy
from .train import PolicyTrainConfig, build_training_set, train_policy, training_chunks

logger = logging.getLogger(__name__)


def get_tokenizer(
    spec: str, horizon: int, action_dim: int, train_chunks: np.ndarray, out: Path, budget_s: float, seed: int,
    steps: int | None = None,
):
    """A registry name (fitted here on ``train_chunks``, saved under ``out``) or a tokenizer folder.

    A learned registry tokenizer (``oat``, ``catok``) is fitted for ``steps`` optimizer steps when
    given, else for ``budget_s`` seconds of wall clock (which buys fewer steps on a loaded machine).

    ``FOLDER@prefixK`` loads a CATok folder's first K tokens as a tokenizer of their own
    (``CATokTokenizer.prefix``). ``FOLDER@searchM`` loads a CATok folder whose encoder uses encode-time search over M candidate
    codes per token (``catok.search``) when the policy's training set is tokenized.
    """
    folder, sep, option = spec.rpartition("@")
    if sep and Path(folder).is_dir() and option.startswith("prefix"):
        if not (option[6:].isdigit() and int(option[6:]) >= 1):
            raise ValueError(f"tokenizer {spec!r}: expected FOLDER@prefixK with K >= 1, got @{option}")
        tok = load_tokenizer(folder)
        if not hasattr(tok, "prefix"):
            raise ValueError(f"tokenizer {spec!r}: a prefix view needs a CATok tokenizer")
        return tok.prefix(int(option[6:])), {"source": str(folder), "prefix_tokens": int(option[6:])}
    if sep and Path(folder).is_dir():
        if not (option.startswith("search") and option[6:].isdigit() and int(option[6:]) >= 2):
            raise ValueError(f"tokenizer {spec!r}: expected FOLDER@searchM with M >= 2 or FOLDER@prefixK, got "
                             f"@{option}")
        tok = load_tokenizer(folder)
        if not hasattr(tok, "encode_search"):
            raise ValueError(f"tokenizer {spec!r}: encode-time search needs a CATok tokenizer")
        tok.encode_search = int(option[6:])
        return tok, {"source": str(folder), "encode_search": tok.encode_search}
    if Path(spec).is_dir():
        return load_tokenizer(spec), {"source": str(spec)}
    t = time.perf_counter()
    tok = make_tokenizer(spec, horizon, action_dim)
    learned = spec not in ("bin", "fast")
    if learned and steps is not None:
        check_fit_steps(steps, f"tokenizer {spec!r}: ")
        tok.fit(train_chunks, steps=steps, seed=seed)
        source = f"fitted here ({steps} steps)"
    else:
        tok.fit(train_chunks, budget_seconds=budget_s if learned else None, seed=seed)
        source = f"fitted here ({budget_s:.0f} s budget)" if learned else "fitted here"
    tok.save_pretrained(out)
    info = {
        "source": source,
        "fit_seconds": time.perf_counter() - t,
        **getattr(tok, "fit_info", {}),
    }
    return tok, info


def check_fit_steps(steps: int | None, where: str = "") -> None:
    """Raises unless ``steps`` (a learned tokenizer's fit budget) is None or a positive integer."""
    if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int) or steps < 1):
        raise ValueError(f"{where}steps must be a positive integer, got {steps!r}")


def evaluated_tasks(data, tasks: str | None = None) -> list[str]:
    """The Meta-World tasks a comparison evaluates: ``tasks`` if given, else the tasks the episodes
    of ``data`` name (in order of first appearance), else MT10. Evaluated tasks that the data do
    name none of are logged as a warning (the policies never saw them)."""
    named = [] if data.task_names is None else list(dict.fromkeys(str(t) for t in data.task_names))
    resolved = resolve_tasks(tasks if tasks is not None else ",".join(named) or "mt10")
    unseen = [t for t in resolved if named and t not in named]
    if unseen:
        logger.warning("evaluated tasks %s have no episodes in the training data (it has %s)", unseen, named)
    return resolved


def vision_options(vision: str | dict | None, data) -> dict:
    """``VLAPolicy.build`` keywords of a vision tower trained on ``data``'s images."""
    if vision is None:
        return {}
    if data.images is None:
        raise ValueError(
            f"a vision tower ({vision!r}) needs images in the data; {data.source} has none "
            f"(record them with `catok data metaworld --image-size S`)"
        )
    return {"vision": vision, "image_size": int(data.images.shape[1])}


def run_compare(
    tokenizers: Mapping[str, str],
    data: str,
    out_dir: str | Path,
    *,
    backbone: str | dict = "llama-tiny",
    vision: str | dict | None = None,
    train_config: PolicyTrainConfig | None = None,
    eval_fractions: Sequence[float] = (0.25, 0.5, 1.0),
    episodes: int = 3,
    final_episodes: int = 5,
    tasks: str | None = None,
    horizon: int = 20,
    n_execute: int = 10,
    tokenizer_budget_s: float = 180.0,
    tokenizer_steps: int | None = None,
    latency_chunks: int = 30,
    seed: int = 0,
    progress: bool = False,
    notes: Sequence[str] = (),
) -> dict:
    """Train and evaluate one policy per tokenizer; -> the results dict (also written to ``out_dir``).

    Args:
        tokenizers: label -> registry name or tokenizer folder, e.g. ``{"catok": "runs/tok", "bin": "bin"}``.
        vision: a vision tower (``policy.vision``) for every policy; the data must carry images
            (their frames are drawn in ``out_dir/camera_frames.png``).
        eval_fractions: fractions of the training steps at which the policy is evaluated (closed
            loop, ``episodes`` per task); the last point uses ``final_episodes`` and is the table.
        tasks: the Meta-World tasks of the closed-loop evaluation (``resolve_tasks``); by default
            the tasks the data's episodes name (MT10 when they name none).
        tokenizer_steps: fit learned registry tokenizers for this many steps instead of
            ``tokenizer_budget_s`` seconds, so that runs on machines under different load agree.
    """
    cfg = train_config or PolicyTrainConfig()
    bad = [f for f in eval_fractions if not 0 < f <= 1]
    if bad:
        raise ValueError(f"eval_fractions must lie in (0, 1] (fractions of the training steps), got {bad}")
    check_fit_steps(tokenizer_steps, "tokenizer_steps: ")  # before any training, not at the OAT row
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ds = load_data(data)
    task_names = evaluated_tasks(ds, tasks)
    if vision is not None:
        vision_options(vision, ds)  # fail before any training when the data carry no images
        from ..plots import camera_frames

        camera_frames(ds, out / "camera_frames.png")
    chunks = training_chunks(ds, horizon).chunks()
    obs = np.asarray(ds.observations, np.float32)
    eval_steps = sorted({max(1, round(f * cfg.steps)) for f in eval_fractions} | {cfg.steps})
    results: dict[str, Any] = {
        "setup": {
            "data": data,
            "tasks": task_names,
            "backbone": backbone,
            "vision": vision,
            "horizon": horizon,
            "n_execute": n_execute,
            "train": {k: getattr(cfg, k) for k in ("steps", "batch_size", "lr", "seed")},
            "eval_steps": eval_steps,
            "episodes_per_task_curve": episodes,
            "episodes_per_task_final": final_episodes,
            "tokenizer_budget_s": tokenizer_budget_s,
            "tokenizer_steps": tokenizer_steps,
            "notes": list(notes),
            "machine": machine_info(),
            "loadavg_start": list(os.getloadavg()),
        },
        "tokenizers": {},
    }
    for label, spec in tokenizers.items():
        logger.info("=== %s (%s)", label, spec)
        tok, tok_info = get_tokenizer(
            spec, horizon, ds.action_dim, chunks, out / "tokenizers" / label, tokenizer_budget_s, seed,
            steps=tokenizer_steps,
        )
        policy = VLAPolicy.build(
            backbone,
            tok,
            state_mean=obs.mean(0),
            state_std=obs.std(0),
            n_execute=n_execute,
            seed=seed,
            **vision_options(vision, ds),
        )
        train_set = build_training_set(policy, ds)
        curve: list[dict] = []
        final: dict = {}
        eval_seconds = [0.0]

        def callback(
            step: int, pol: VLAPolicy, curve=curve, final=final, eval_seconds=eval_seconds, label=label
        ) -> None:
            if step not in eval_steps:
                return
            t = time.perf_counter()
            last = step == cfg.steps
            r = evaluate_policy(
                pol,
                task_names,
                final_episodes if last else episodes,
                seed=seed,
                latency_chunks=latency_chunks if last else 0,
            )
            eval_seconds[0] += time.perf_counter() - t
            curve.append(
                {
                    "step": step,
                    "success": r["success"]["mean"],
                    "ci95": r["success"]["ci95"],
                    "episodes_per_task": r["success"]["episodes_per_task"],
                    "undecodable_fraction": r["robustness"]["undecodable_fraction"],
                }
            )
            logger.info("%s step %d: success %.3f", label, step, r["success"]["mean"])
            if last:
                final.update(r)

        t0 = time.perf_counter()
        res = train_policy(
            policy, train_set, cfg, out / "policies" / label, progress=progress, callback=callback
        )
        wall = time.perf_counter() - t0
        lengths = train_set.lengths - (0 if policy.config.fixed_length else 1)
        results["tokenizers"][label] = {
            "spec": spec,
            "tokenizer": tok_info,
            "name": tok.name,
            "vocab_size": tok.vocab_size,
            "tokens_per_chunk_train": float(lengths.mean()),
            "fixed_length": tok.fixed_length,
            "policy_params": sum(p.numel() for p in policy.model.parameters()),
            "train_seconds": wall - eval_seconds[0],
            "eval_seconds": eval_seconds[0],
            "final_loss": res.history[-1]["loss"] if res.history else None,
            "curve": curve,
            "final": final,
        }
        results["comparison"] = comparison(results["tokenizers"], cfg.steps)
        results["setup"]["loadavg_end"] = list(os.getloadavg())
        write_results(results, out)
    if latency_chunks > 0 and len(results["tokenizers"]) > 1:
        add_interleaved_latency(
            results, {k: out / "policies" / k for k in results["tokenizers"]}, ds, latency_chunks
        )
        write_results(results, out)
    return results
