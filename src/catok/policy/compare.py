"""Same backbone, same data, same steps and seed for every tokenizer: the paper-style comparison.

For each tokenizer: fit it (or load a folder), freeze it, train a policy, evaluate it in closed loop
at a few training steps (the training-efficiency curve, Figure 4a) and at the end (per-task
success, Table 1 style), and measure the end-to-end latency per chunk (generation + decoding,
Figure 4b). Results are written after every tokenizer (``results.json``, ``results.md``, PNGs), so
an interrupted run keeps what it finished.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .._io import atomic_write_json
from ..baselines import load_tokenizer, make_tokenizer
from ..data import load_data
from ..data.metaworld import resolve_tasks
from ..metrics import machine_info
from .model import VLAPolicy
from .rollout import Sample, evaluate_policy, generate_one
from .train import PolicyTrainConfig, build_training_set, train_policy, training_chunks

logger = logging.getLogger(__name__)


def get_tokenizer(
    spec: str, horizon: int, action_dim: int, train_chunks: np.ndarray, out: Path, budget_s: float, seed: int,
    steps: int | None = None,
):
    """A registry name (fitted here on ``train_chunks``, saved under ``out``) or a tokenizer folder.

    A learned registry tokenizer (``oat``, ``catok``) is fitted for ``steps`` optimizer steps when
    given, else for ``budget_s`` seconds of wall clock (which buys fewer steps on a loaded machine).

    ``FOLDER@searchM`` loads a CATok folder whose encoder uses encode-time search over M candidate
    codes per token (``catok.search``) when the policy's training set is tokenized.
    """
    folder, sep, option = spec.rpartition("@")
    if sep and Path(folder).is_dir():
        if not (option.startswith("search") and option[6:].isdigit() and int(option[6:]) >= 2):
            raise ValueError(f"tokenizer {spec!r}: expected FOLDER@searchM with M >= 2, got @{option}")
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
        results["targets"] = check_targets(results["tokenizers"], cfg.steps)
        results["setup"]["loadavg_end"] = list(os.getloadavg())
        write_results(results, out)
    if latency_chunks > 0 and len(results["tokenizers"]) > 1:
        add_interleaved_latency(
            results, {k: out / "policies" / k for k in results["tokenizers"]}, ds, latency_chunks
        )
        write_results(results, out)
    return results


def latency_samples(data, n: int) -> list[Sample]:
    """``n`` (instruction, state[, image]) samples spread evenly over the dataset's steps."""
    from .train import episode_instructions

    instr = episode_instructions(data)
    rows = np.linspace(0, data.num_steps - 1, n).astype(np.int64)
    episode = np.searchsorted(data.episode_ends, rows, side="right")
    return [
        Sample(
            str(instr[e]),
            np.asarray(data.observations[r], np.float32),
            None if data.images is None else np.asarray(data.images[r]),
        )
        for r, e in zip(rows, episode, strict=True)
    ]


def interleaved_latency(
    policies: Mapping[str, VLAPolicy],
    samples: Sequence[Sample],
    num_steps: int = 1,
    prefix_tokens: Mapping[str, int] | None = None,
    lean: Mapping[str, bool] | None = None,
) -> dict[str, dict]:
    """Per-chunk latency at batch 1 of several policies on the same states, measured round-robin
    (sample by sample, every policy in turn), so load changes on a shared machine hit all alike.
    ``prefix_tokens[label]``: that entry generates only its first k tokens (anytime decoding);
    ``lean[label]``: that entry's generation path (the policy's default where not given).

    Each entry: medians (ms) of ``generate`` (= ``prefill`` + tokens x ``per_token``), ``decode``
    (detokenization) and ``total``, the mean total and the tokens per chunk."""
    prefix, paths = dict(prefix_tokens or {}), dict(lean or {})
    keys = ("generate", "prefill", "per_token", "decode", "total", "tokens")
    times = {k: {name: [] for name in keys} for k in policies}
    for k, pol in policies.items():  # warm-up
        generate_one(pol, samples[0], num_steps, prefix.get(k), paths.get(k))
    for sample in samples:
        for k, pol in policies.items():
            t = time.perf_counter()
            o = generate_one(pol, sample, num_steps, prefix.get(k), paths.get(k))
            times[k]["total"].append((time.perf_counter() - t) * 1e3)
            times[k]["generate"].append(o.generate_s * 1e3)
            times[k]["prefill"].append(o.prefill_s * 1e3)
            times[k]["per_token"].append(o.per_token_s * 1e3)
            times[k]["decode"].append(o.decode_s * 1e3)
            times[k]["tokens"].append(len(o.tokens[0]))
    return {
        k: {
            "generate": float(np.median(v["generate"])),
            "prefill": float(np.median(v["prefill"])),
            "per_token": float(np.median(v["per_token"])),
            "decode": float(np.median(v["decode"])),
            "total": float(np.median(v["total"])),
            "total_mean": float(np.mean(v["total"])),
            "tokens_per_chunk": float(np.mean(v["tokens"])),
            "chunks_timed": len(v["total"]),
            "generation": "lean" if paths.get(k, policies[k].lean_generation) else "generate()",
            "statistic": "median over chunks, batch 1, round-robin over tokenizers",
        }
        for k, v in times.items()
    }


def add_interleaved_latency(
    results: dict,
    folders: Mapping[str, Path],
    data,
    n: int,
    prefix_variants: Mapping[str, tuple[str, int]] | None = None,
) -> None:
    """Load each final policy folder; add ``latency_interleaved`` (and the latency target) to ``results``.

    ``prefix_variants``: extra entries ``label -> (policy label, k)`` timed with the first k tokens only.
    """
    policies = {
        k: VLAPolicy.from_pretrained(f) for k, f in folders.items() if Path(f, "config.json").is_file()
    }
    prefix = {}
    for label, (base, k) in (prefix_variants or {}).items():
        policies[label], prefix[label] = policies[base], k
    load_start = list(os.getloadavg())
    results["latency_interleaved"] = interleaved_latency(
        policies, latency_samples(data, n), prefix_tokens=prefix
    )
    # Latency is only comparable between runs measured on a quiet machine: record the conditions.
    results["latency_conditions"] = {
        "loadavg_start": load_start, "loadavg_end": list(os.getloadavg()), "chunks": n,
        "torch_threads": torch.get_num_threads(), "time": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    results["targets"] = check_targets(
        results["tokenizers"], results["setup"]["train"]["steps"], results["latency_interleaved"]
    )


def _steps_to_reach(curve: list[dict], level: float) -> int | None:
    for p in curve:
        if p["success"] >= level:
            return p["step"]
    return None


def check_targets(
    tok_results: Mapping[str, dict], total_steps: int, interleaved: Mapping[str, dict] | None = None
) -> dict:
    """The three targets, measured: best mean success, steps to the best baseline, latency vs FAST."""
    done = {k: v for k, v in tok_results.items() if v.get("final")}
    if not done:
        return {}
    succ = {k: v["final"]["success"]["mean"] for k, v in done.items()}
    out: dict[str, Any] = {"final_success": succ}
    catoks = [k for k in done if done[k]["name"] == "catok"]
    if not catoks:
        return out
    # With several CATok tokenizers (K=16, K=8), the targets are judged for the most successful one,
    # against the baselines only.
    catok = max(catoks, key=succ.get)
    out["catok_judged"] = catok
    # CATok's own Table 3 ablations (catok-b, -c, -d) are neither the method nor a baseline.
    ablations = {k for k in done if str(done[k]["name"]).startswith("catok-")}
    baselines = {k: s for k, s in succ.items() if k not in catoks and k not in ablations}
    out["catok_highest_mean_success"] = {
        "met": succ[catok] > max(baselines.values()) if baselines else None,
        "catok": succ[catok],
        "best_baseline": max(baselines.values(), default=None),
    }
    if baselines:
        best = max(baselines, key=baselines.get)
        level = baselines[best]
        step = _steps_to_reach(done[catok]["curve"], level)
        out["catok_steps_to_best_baseline"] = {
            "best_baseline": best,
            "level": level,
            "step": step,
            "fraction_of_steps": step / total_steps if step else None,
            "met": step is not None and level > 0 and step <= 0.5 * total_steps,
            "note": "curve points are coarse (few evaluation steps); a level of 0 is reached trivially",
        }
    fast = next((k for k in done if done[k]["name"] == "fast"), None)
    if fast is not None and interleaved and catok in interleaved and fast in interleaved:
        lat, how = {k: interleaved[k] for k in (catok, fast)}, "interleaved, same states"
    elif fast is not None and "latency_ms" in done[catok]["final"] and "latency_ms" in done[fast]["final"]:
        lat, how = {k: done[k]["final"]["latency_ms"] for k in (catok, fast)}, "each after its own rollouts"
    else:
        return out
    ratio = lat[fast]["total"] / lat[catok]["total"]
    inter = interleaved or {}
    prefix = {k: lat[fast]["total"] / v["total"] for k, v in inter.items() if k.startswith(f"{catok}@")}
    out["latency_vs_fast"] = {
        "prefix_variants_fast_over": prefix,
        "fast_over_catok": ratio,
        "met": ratio >= 1.7,
        "target": 1.7,
        "generate_ratio": lat[fast]["generate"] / lat[catok]["generate"],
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
    tg = results.get("targets", {})
    if tg:
        lines += ["", "## Targets", ""]
        if "catok_highest_mean_success" in tg:
            t = tg["catok_highest_mean_success"]
            judged = f"{tg.get('catok_judged', 'catok')} {t['catok']:.3f}"
            if t["best_baseline"] is None:
                lines.append(f"- CATok highest mean success: no baseline (BIN, FAST, OAT) in this run "
                             f"({judged})")
            else:
                lines.append(
                    f"- CATok highest mean success: **{'met' if t['met'] else 'not met'}** "
                    f"({judged}, best baseline {t['best_baseline']:.3f})"
                )
        if "catok_steps_to_best_baseline" in tg:
            t = tg["catok_steps_to_best_baseline"]
            lines.append(
                f"- CATok reaches the best baseline ({t['best_baseline']}, {t['level']:.3f}) within half "
                f"the steps: **{'met' if t['met'] else 'not met'}** (first reached at step {t['step']}; "
                f"{t['note']})"
            )
        if "latency_vs_fast" in tg:
            t = tg["latency_vs_fast"]
            lines.append(
                f"- End-to-end latency >= 1.7x lower than FAST: **{'met' if t['met'] else 'not met'}** "
                f"(FAST / CATok = {t['fast_over_catok']:.2f}x total, {t['generate_ratio']:.2f}x generation; "
                f"{t['measured']})"
            )
            for k, r in t.get("prefix_variants_fast_over", {}).items():
                lines.append(f"  - anytime decoding, {k} (same CATok policy): FAST / {k} = {r:.2f}x total")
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
