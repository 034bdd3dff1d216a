"""Scoring decoded chunks: one shared normalized space, fidelity passes in slices, prefix decoding.

Scoring units. One quantile normalizer (q01/q99 -> [-1, 1]) is fitted on the rows of the training
chunks -- exactly what every tokenizer's own ``fit`` fits -- and every tokenizer is scored with it:
the target is the clipped normalized chunk (what the tokenizers see), the prediction the decoded raw
chunk mapped through the same affine map *without* clipping, so overshoot counts as error.

Axes: N chunks, H horizon, D action dims, K tokens.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .. import metrics
from ..baselines import ActionTokenizer
from ..normalize import QuantileNormalizer
from ..tokenizer import CATokTokenizer

HEADLINE_SIGMA = 0.02
_CHUNK = 1024  # chunks per encode/decode call in the fidelity passes


class Scorer:
    """Scores decoded raw chunks against the ground truth in one shared normalized space."""

    def __init__(self, normalizer: QuantileNormalizer) -> None:
        self.normalizer = normalizer
        lo, hi = normalizer.q_low.astype(np.float64), normalizer.q_high.astype(np.float64)
        half = (hi - lo) / 2
        self.center, self.half = (hi + lo) / 2, np.where(half < normalizer.eps, 1.0, half)

    def unclipped(self, raw: np.ndarray) -> np.ndarray:
        return (np.asarray(raw, np.float64) - self.center) / self.half

    def target(self, raw: np.ndarray) -> np.ndarray:
        return np.clip(self.unclipped(raw), -1.0, 1.0)

    def score(self, pred_raw: np.ndarray, gt_raw: np.ndarray, sigmas: Sequence[float]) -> dict:
        out = metrics.reconstruction_metrics(self.unclipped(pred_raw), self.target(gt_raw), sigmas)
        diff = np.asarray(pred_raw, np.float64) - np.asarray(gt_raw, np.float64)
        out.update(mse_raw=float((diff**2).mean()), mae_raw=float(np.abs(diff).mean()))
        return out


def _slices(n: int, size: int = _CHUNK):
    return [slice(i, min(i + size, n)) for i in range(0, n, size)]


def encode_all(tok: ActionTokenizer, chunks: np.ndarray) -> list[np.ndarray] | np.ndarray:
    parts = [tok.encode(chunks[s]) for s in _slices(len(chunks))]
    if tok.fixed_length:
        return np.concatenate(parts)
    return [ids for part in parts for ids in part]


def decode_all(tok: ActionTokenizer, ids, mode: str = "strict",
               num_steps: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(raw actions (N, H, D), valid (N,)) in slices of ``_CHUNK``."""
    outs = [tok.decode_with_validity(ids[s], mode=mode, num_steps=num_steps) for s in _slices(len(ids))]
    return np.concatenate([o.actions for o in outs]), np.concatenate([o.valid for o in outs])


def is_flow_decoder(tok: ActionTokenizer) -> bool:
    """True for decoders whose output depends on the number of ODE steps (catok, catok-b)."""
    return isinstance(tok, CATokTokenizer) and tok.config.decoder.objective != "direct"


def prefix_curve(tok: ActionTokenizer, ids: np.ndarray, gt_raw: np.ndarray, scorer: Scorer,
                 num_steps: int = 1) -> dict:
    """MSE and VRR(0.02) vs the number k of leading tokens kept (k = 0 .. K, at most 17 points)."""
    k_all = tok.num_tokens
    ks = list(range(k_all + 1)) if k_all <= 16 else sorted(
        {0, k_all, *(2**i for i in range(k_all.bit_length()) if 2**i <= k_all),
         *range(0, k_all + 1, max(k_all // 8, 1))})
    mse, vrr = [], []
    for k in ks:
        pred = np.concatenate([tok.prefix_decode(ids[s], k, num_steps=num_steps) for s in _slices(len(ids))])
        s = scorer.score(pred, gt_raw, (HEADLINE_SIGMA,))
        mse.append(s["mse"])
        vrr.append(s["vrr"][metrics.sigma_key(HEADLINE_SIGMA)])
    return {"k": ks, "mse": mse, "vrr": vrr, "num_chunks": int(len(ids)), "num_steps": num_steps}
