"""End-to-end latency per chunk of finished policies, measured round-robin on the same states."""

from __future__ import annotations

import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

from .model import VLAPolicy
from .report import comparison
from .rollout import Sample, generate_one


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
    """Load each final policy folder; add ``latency_interleaved`` to ``results``, update ``comparison``.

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
    results["comparison"] = comparison(
        results["tokenizers"], results["setup"]["train"]["steps"], results["latency_interleaved"]
    )
