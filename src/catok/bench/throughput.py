"""Encode / decode throughput of the raw-unit API (chunks/s)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from .. import metrics
from ..baselines import ActionTokenizer
from .scoring import is_flow_decoder


def measure_throughput(tok: ActionTokenizer, chunks: np.ndarray, batches: Sequence[int] = (1, 256),
                       flow_steps: Sequence[int] = (1, 10), min_seconds: float = 0.5) -> tuple[dict, dict]:
    """(encode, decode) chunks/s of the raw-unit API, keyed ``batch{B}`` (decode at 1 step) and, for
    flow decoders, ``batch{B}_steps{S}`` for each S."""
    reps = math.ceil(max(batches) / len(chunks))
    pool = np.concatenate([chunks] * reps) if reps > 1 else chunks
    enc, dec = {}, {}
    for b in batches:
        x = pool[:b]
        ids = tok.encode(x)
        enc[f"batch{b}"] = metrics.throughput(lambda x=x: tok.encode(x), b, min_seconds)
        dec[f"batch{b}"] = metrics.throughput(lambda i=ids: tok.decode(i), b, min_seconds)
        if is_flow_decoder(tok):
            for s in flow_steps:
                dec[f"batch{b}_steps{s}"] = dec[f"batch{b}"] if s == 1 else metrics.throughput(
                    lambda i=ids, s=s: tok.decode(i, num_steps=s), b, min_seconds)
    return enc, dec
