"""Decodability under token errors.

Each corrupted sequence is derived from the clean ids of a held-out chunk (seeded):
``drop_last`` removes the last id; a fixed-length decoder always receives exactly K ids (a policy
with constrained decoding emits K), so for fixed-length tokenizers the dropped last position is
filled with a uniformly random valid id (the same rule for BIN, OAT and every CATok variant).
``replace_one`` replaces one uniformly chosen position by a uniformly random *different* valid id.
``random`` draws every id uniformly from the vocabulary, with the length of the clean sequence.
A sequence "decodes" when ``decode_with_validity`` marks it valid; the error of those that do is
measured against the ground-truth chunk.

Axes: N chunks, H horizon, D action dims, K tokens.
"""

from __future__ import annotations

import zlib
from typing import Any

import numpy as np

from .. import metrics
from ..baselines import DECODE_MODES, ActionTokenizer
from .scoring import HEADLINE_SIGMA, Scorer, decode_all

CORRUPTIONS = ("drop_last", "replace_one", "random")


def corrupt(ids: list[np.ndarray], kind: str, vocab_size: int, fixed_length: bool,
            rng: np.random.Generator) -> list[np.ndarray]:
    """Corrupted copies of clean id sequences (see the module docstring for the rules)."""
    if kind not in CORRUPTIONS:
        raise ValueError(f"corruption must be one of {CORRUPTIONS}, got {kind!r}")
    out = []
    for seq in ids:
        s = np.array(seq, dtype=np.int64, copy=True)
        if kind == "drop_last" and len(s):
            if fixed_length:  # K ids always arrive: the missing last one is a random valid id
                s[-1] = rng.integers(vocab_size)
            else:
                s = s[:-1]
        elif kind == "replace_one" and len(s) and vocab_size > 1:
            pos = rng.integers(len(s))
            s[pos] = (s[pos] + rng.integers(1, vocab_size)) % vocab_size  # uniform over the other ids
        elif kind == "random":
            s = rng.integers(0, vocab_size, len(s)).astype(np.int64)
        out.append(s)
    return out


def decodability(tok: ActionTokenizer, ids, gt_raw: np.ndarray, scorer: Scorer, seed: int,
                 num_steps: int = 1) -> dict:
    """{mode: {corruption: {valid_fraction, mse_valid, mae_valid, vrr_valid}}} incl. a ``clean`` row."""
    seqs = [np.asarray(s, np.int64) for s in ids]
    out: dict = {}
    rows: dict[str, Any] = {"clean": seqs}
    for kind in CORRUPTIONS:  # the same corrupted sequences for both modes
        rng = np.random.default_rng([seed, zlib.crc32(kind.encode()), zlib.crc32(tok.name.encode())])
        rows[kind] = corrupt(seqs, kind, tok.vocab_size, tok.fixed_length, rng)
    for mode in DECODE_MODES:
        out[mode] = {}
        for kind, rows_k in rows.items():
            batch = np.stack(rows_k) if tok.fixed_length else rows_k
            pred, valid = decode_all(tok, batch, mode=mode, num_steps=num_steps)
            entry: dict = {"valid_fraction": float(valid.mean()), "num_chunks": int(len(valid))}
            if valid.any():
                s = scorer.score(pred[valid], gt_raw[valid], (HEADLINE_SIGMA,))
                entry.update(mse_valid=s["mse"], mae_valid=s["mae"], vrr_valid=s["vrr"][metrics.sigma_key(
                    HEADLINE_SIGMA)])
            else:
                entry.update(mse_valid=None, mae_valid=None, vrr_valid=None)
            out[mode][kind] = entry
    return out

