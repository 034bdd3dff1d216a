"""Closed-loop evaluation of a VLA policy in Meta-World (state observations, ``info["success"]``).

Environments are built as ``catok.data.metaworld`` builds them (``metaworld.MT1(task, seed=s)``,
``env = mt1.train_classes[task]()``, ``env.set_task(mt1.train_tasks[i])``), but with held-out
benchmark seeds: the data were generated from ``SeedSequence([seed, k])`` with seed 0; evaluation
draws its MT1 seed from ``SeedSequence([EVAL_SEED_BASE + seed, k])``, so the task variants (object
and goal positions) are not the training ones. An episode ends at the first success or after
``max_path_length`` (500) steps, the limit the scripted experts' episodes have.

All episodes run in lockstep and are batched through the policy (one ``generate`` call for every
environment that needs a new chunk); receding horizon: the first ``n_execute`` of the H actions of
each chunk are executed, then the policy is queried again. The per-chunk latency is measured
separately at batch 1 (``measure_latency``) on states met during the rollouts.

Vision policies (``policy.config.vision``) get the camera image of each environment that needs a new
chunk, rendered headless as the training data were (``catok.data.metaworld.render_frame``, same
camera and size); rendering time is counted in the rollout's ``render_s``, not in the latency.

Robustness (counted in the result, never a crash):
* a generated sequence the tokenizer cannot decode (FAST: no EOS, or not H x D coefficients in
  strict mode) or whose actions are not finite is replaced by the **fallback chunk**: the unexecuted
  actions of the previous chunk (indices n_execute..H-1, the last one repeated to fill H), or, when
  there is no previous chunk, zeros in normalized units (the q01/q99 midpoint);
* every action is clipped to the environment's action space, and a non-finite action that would
  still reach ``env.step`` is replaced by the midpoint (counted as ``nonfinite_actions``).
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from ..data.metaworld import DEFAULT_CAMERA
from .model import VLAPolicy

logger = logging.getLogger(__name__)

EVAL_SEED_BASE = 1000


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate (well behaved at 0 and 1)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (float(max(0.0, centre - half)), float(min(1.0, centre + half)))


def eval_seed(task: str, seed: int) -> int:
    """The held-out MT1 benchmark seed of ``task``."""
    from ..data.metaworld import MT50_TASKS

    ss = np.random.SeedSequence([EVAL_SEED_BASE + seed, MT50_TASKS.index(task)])
    return int(ss.generate_state(1)[0])


def make_envs(
    task: str, episodes: int, seed: int = 0, image_size: int = 0, camera: str = DEFAULT_CAMERA
) -> list:
    """``episodes`` Meta-World envs of ``task``, each set to its own held-out task variant
    (rendering ``image_size``² images of ``camera`` when ``image_size > 0``)."""
    from ..data.metaworld import _import_metaworld, make_env

    metaworld = _import_metaworld()
    mt1 = metaworld.MT1(task, seed=eval_seed(task, seed))
    envs = []
    for i in range(episodes):
        env = make_env(mt1, task, image_size, camera)
        env.set_task(mt1.train_tasks[i % len(mt1.train_tasks)])
        envs.append(env)
    return envs


@dataclass
class ChunkGuard:
    """Replaces undecodable / non-finite chunks by the fallback and counts them."""

    fallback: np.ndarray  # (H, D) raw zeros-in-normalized-units chunk
    n_execute: int
    undecodable: int = 0
    nonfinite: int = 0
    chunks: int = 0
    fallback_used: int = 0
    events: list = field(default_factory=list)

    def fallback_chunk(self, previous: np.ndarray | None) -> np.ndarray:
        """The previous chunk's unexecuted actions (last one repeated to H), else the midpoint chunk."""
        if previous is None or previous.shape[0] <= self.n_execute:
            return self.fallback.copy()
        rest = previous[self.n_execute :]
        pad = np.repeat(rest[-1:], self.fallback.shape[0] - len(rest), axis=0)
        return np.concatenate([rest, pad]).astype(np.float32)

    def check(
        self, chunk: np.ndarray, valid: bool, previous: np.ndarray | None, where: str = ""
    ) -> np.ndarray:
        """One decoded chunk (H, D) and its validity -> the chunk to execute (always finite)."""
        self.chunks += 1
        finite = bool(np.isfinite(chunk).all())
        if valid and finite:
            return chunk
        if not finite:
            self.nonfinite += 1
        else:
            self.undecodable += 1
        self.fallback_used += 1
        if len(self.events) < 20:
            self.events.append(where)
        logger.debug(
            "%s: %s chunk replaced by the fallback", where, "non-finite" if not finite else "undecodable"
        )
        out = self.fallback_chunk(previous)
        return out if np.isfinite(out).all() else self.fallback.copy()


def safe_action(
    action: np.ndarray, low: np.ndarray, high: np.ndarray, midpoint: np.ndarray
) -> tuple[np.ndarray, bool]:
    """Clip to the action space; a non-finite entry is replaced by the midpoint. -> (action, was_bad)."""
    bad = ~np.isfinite(action)
    if bad.any():
        action = np.where(bad, midpoint, action)
    return np.clip(action, low, high).astype(np.float32), bool(bad.any())


def run_episodes(
    policy: VLAPolicy,
    tasks: Sequence[str],
    episodes: int,
    *,
    seed: int = 0,
    max_steps: int | None = None,
    n_execute: int | None = None,
    num_steps: int = 1,
    decode_mode: str = "strict",
    max_batch: int = 64,
    collect_states: int = 32,
    prefix_tokens: int | None = None,
) -> dict:
    """Run ``episodes`` per task in lockstep; -> per-episode results, guard counts and rollout timings."""
    n_exec = int(n_execute or policy.config.n_execute)
    if not 1 <= n_exec <= policy.config.horizon:
        raise ValueError(f"n_execute must be in [1, {policy.config.horizon}], got {n_exec}")
    from ..data.metaworld import TASK_DESCRIPTIONS, close_env, render_frame

    vision = policy.config.vision
    render = {"image_size": vision["render_size"], "camera": vision["camera"]} if vision else {}
    envs, env_task = [], []
    for task in tasks:
        for env in make_envs(task, episodes, seed, **render):
            envs.append(env)
            env_task.append(task)
    n = len(envs)
    instr = [TASK_DESCRIPTIONS[t] for t in env_task]
    limits = [min(int(e.max_path_length), max_steps or int(e.max_path_length)) for e in envs]
    guard = ChunkGuard(policy.fallback_chunk(), n_exec)
    midpoint = guard.fallback[0]
    obs = [np.asarray(e.reset()[0], np.float32) for e in envs]
    queue: list[list[np.ndarray]] = [[] for _ in range(n)]
    previous: list[np.ndarray | None] = [None] * n
    steps, success, active = np.zeros(n, int), np.zeros(n, bool), np.ones(n, bool)
    nonfinite_actions, gen_s, dec_s, render_s, calls, batched_chunks = 0, 0.0, 0.0, 0.0, 0, 0
    states_seen: list[Sample] = []
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*Constant\\(s\\) may be too high.*")
        while active.any():
            need = [i for i in range(n) if active[i] and not queue[i]]
            for lo in range(0, len(need), max_batch):
                part = need[lo : lo + max_batch]
                images = None
                if vision:
                    t_render = time.perf_counter()
                    images = np.stack([render_frame(envs[i]) for i in part])
                    render_s += time.perf_counter() - t_render
                out = policy.generate_actions(
                    [instr[i] for i in part],
                    np.stack([obs[i] for i in part]),
                    images,
                    num_steps=num_steps,
                    mode=decode_mode,
                    prefix_tokens=prefix_tokens,
                )
                gen_s, dec_s, calls, batched_chunks = (
                    gen_s + out.generate_s,
                    dec_s + out.decode_s,
                    calls + 1,
                    batched_chunks + len(part),
                )
                for j, i in enumerate(part):
                    if len(states_seen) < collect_states and steps[i] % (4 * n_exec) == 0:
                        image = None if images is None else images[j].copy()
                        states_seen.append(Sample(instr[i], obs[i].copy(), image))
                    chunk = guard.check(
                        out.actions[j],
                        bool(out.valid[j]),
                        previous[i],
                        where=f"{env_task[i]} step {steps[i]}",
                    )
                    previous[i] = chunk
                    queue[i] = list(chunk[:n_exec])
            for i in np.flatnonzero(active):
                env = envs[i]
                a, bad = safe_action(queue[i].pop(0), env.action_space.low, env.action_space.high, midpoint)
                nonfinite_actions += bad
                o, _, terminated, truncated, info = env.step(a)
                obs[i] = np.asarray(o, np.float32)
                steps[i] += 1
                if float(info.get("success", 0.0)) > 0:
                    success[i], active[i] = True, False
                elif terminated or truncated or steps[i] >= limits[i]:
                    active[i] = False
    for e in envs:
        close_env(e)
    return {
        "env_task": env_task,
        "success": success,
        "steps": steps,
        "guard": guard,
        "nonfinite_actions": int(nonfinite_actions),
        "states": states_seen,
        "rollout": {
            "seconds": time.perf_counter() - t0,
            "generate_calls": calls,
            "chunks": batched_chunks,
            "generate_s": gen_s,
            "decode_s": dec_s,
            "render_s": render_s,
        },
    }


class Sample(NamedTuple):
    """One observation to time a chunk on: instruction, (S,) state, (h, w, 3) uint8 image or None."""

    instruction: str
    state: np.ndarray
    image: np.ndarray | None = None


def generate_one(
    policy: VLAPolicy,
    sample: Sample,
    num_steps: int = 1,
    prefix_tokens: int | None = None,
    lean: bool | None = None,
):
    """``policy.generate_actions`` at batch 1 on ``sample`` (its image only if the policy has vision).

    The returned ``ActionOutput`` carries the latency breakdown (``prefill_s``, ``per_token_s``,
    ``new_tokens``, ``decode_s``); ``lean`` picks the generation path (None: the policy's default).
    """
    image = sample.image[None] if policy.config.vision is not None else None
    if policy.config.vision is not None and sample.image is None:
        raise ValueError("a vision policy needs samples with images")
    return policy.generate_actions(
        [sample.instruction],
        sample.state[None],
        image,
        num_steps=num_steps,
        prefix_tokens=prefix_tokens,
        lean=lean,
    )


def latency_stats(values) -> dict:
    """Median, mean and 90th percentile of a list of times."""
    return {
        "median": float(np.median(values)),
        "mean": float(np.mean(values)),
        "p90": float(np.percentile(values, 90)),
    }


def measure_latency(
    policy: VLAPolicy,
    samples: Sequence[Sample],
    *,
    num_steps: int = 1,
    warmup: int = 2,
    prefix_tokens: int | None = None,
) -> dict:
    """Per-chunk latency at batch 1 (ms), median/mean/p90: token generation (split into the prefill
    and the time per generated token), decoding and total."""
    if not samples:
        raise ValueError("measure_latency needs at least one (instruction, state) sample")
    for sample in list(samples)[:warmup]:
        generate_one(policy, sample, num_steps, prefix_tokens)
    times: dict[str, list[float]] = {k: [] for k in ("generate", "prefill", "per_token", "decode", "total")}
    ntok = []
    for sample in samples:
        t = time.perf_counter()
        out = generate_one(policy, sample, num_steps, prefix_tokens)
        times["total"].append((time.perf_counter() - t) * 1e3)
        times["generate"].append(out.generate_s * 1e3)
        times["prefill"].append(out.prefill_s * 1e3)
        times["per_token"].append(out.per_token_s * 1e3)
        times["decode"].append(out.decode_s * 1e3)
        ntok.append(len(out.tokens[0]))
    return {
        **{k: float(np.median(v)) for k, v in times.items()},
        "detail": {k: latency_stats(v) for k, v in times.items()},
        "tokens_per_chunk": float(np.mean(ntok)),
        "chunks_timed": len(times["total"]),
        "batch_size": 1,
        "generation": "lean" if policy.lean_generation else "generate()",
        "statistic": "median over chunks",
    }


def evaluate_policy(
    policy: VLAPolicy,
    tasks: str | Sequence[str] = "mt10",
    episodes: int = 5,
    *,
    seed: int = 0,
    max_steps: int | None = None,
    n_execute: int | None = None,
    num_steps: int = 1,
    decode_mode: str = "strict",
    latency_chunks: int = 20,
    prefix_tokens: int | None = None,
) -> dict:
    """Closed-loop success per task (+ mean with a 95% CI), robustness counts and latency per chunk."""
    from ..data.metaworld import resolve_tasks

    names = resolve_tasks(tasks) if isinstance(tasks, str) else list(tasks)
    if episodes <= 0:
        raise ValueError(f"episodes must be positive, got {episodes}")
    run = run_episodes(
        policy,
        names,
        episodes,
        seed=seed,
        max_steps=max_steps,
        n_execute=n_execute,
        num_steps=num_steps,
        decode_mode=decode_mode,
        collect_states=latency_chunks,
        prefix_tokens=prefix_tokens,
    )
    succ, env_task, guard = run["success"], np.asarray(run["env_task"]), run["guard"]
    per_task = {t: float(succ[env_task == t].mean()) for t in names}
    total = int(succ.sum())
    result = {
        "success": {
            "mean": float(np.mean(list(per_task.values()))),
            "ci95": list(wilson_interval(total, len(succ))),
            "per_task": per_task,
            "episodes_per_task": episodes,
            "episodes": len(succ),
            "successes": total,
            "ci_method": "Wilson score interval over all episodes",
        },
        "episode_steps": {t: float(run["steps"][env_task == t].mean()) for t in names},
        "robustness": {
            "chunks": guard.chunks,
            "undecodable": guard.undecodable,
            "undecodable_fraction": guard.undecodable / max(guard.chunks, 1),
            "nonfinite_chunks": guard.nonfinite,
            "fallback_used": guard.fallback_used,
            "nonfinite_actions_replaced": run["nonfinite_actions"],
            "fallback": "previous chunk's unexecuted actions, else zeros in normalized units",
            "examples": guard.events,
        },
        "rollout": run["rollout"],
        "settings": {
            "tasks": names,
            "seed": seed,
            "eval_seed_base": EVAL_SEED_BASE,
            "n_execute": int(n_execute or policy.config.n_execute),
            "num_flow_steps": num_steps,
            "decode_mode": decode_mode,
            "prefix_tokens": prefix_tokens or policy.config.num_action_tokens,
            "max_steps": max_steps or "max_path_length (500)",
            "tokenizer": policy.config.tokenizer_name,
        },
    }
    if latency_chunks > 0 and run["states"]:
        result["latency_ms"] = measure_latency(
            policy, run["states"][:latency_chunks], num_steps=num_steps, prefix_tokens=prefix_tokens
        )
    return result


def format_eval(result: dict) -> str:
    """A markdown report of ``evaluate_policy``'s result."""
    s = result["success"]
    lines = [
        f"**success** {s['mean']:.3f} (95% CI {s['ci95'][0]:.3f}-{s['ci95'][1]:.3f}, "
        f"{s['successes']}/{s['episodes']} episodes)",
        "",
        "| task | success | mean steps |",
        "|---|---|---|",
    ]
    for t, v in s["per_task"].items():
        lines.append(f"| {t} | {v:.2f} | {result['episode_steps'][t]:.0f} |")
    r = result["robustness"]
    lines += [
        "",
        f"undecodable chunks: {r['undecodable']} / {r['chunks']} ({r['undecodable_fraction']:.1%}), "
        f"non-finite chunks: {r['nonfinite_chunks']}, non-finite actions replaced: "
        f"{r['nonfinite_actions_replaced']}; fallback: {r['fallback']}",
    ]
    if "latency_ms" in result:
        lat = result["latency_ms"]
        lines += [
            "",
            f"latency per chunk (batch 1, median ms): generate {lat['generate']:.1f} (prefill "
            f"{lat.get('prefill', float('nan')):.1f}, {lat.get('per_token', float('nan')):.2f} per token), "
            f"decode {lat['decode']:.2f}, total {lat['total']:.1f}; "
            f"{lat['tokens_per_chunk']:.1f} tokens/chunk",
        ]
    return "\n".join(lines) + "\n"
