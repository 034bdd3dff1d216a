"""Next-token entropy of a small action-only autoregressive transformer over a tokenizer's ids,
forward and reversed, with the slope of H_k over the relative position and its 95% CI over seeds
(paper Figure 5a).

Axes: N chunks, L sequence length, V vocabulary.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


class TinyGPT(nn.Module):
    """Action-only causal transformer over token ids (+ BOS, + PAD for variable length)."""

    def __init__(self, vocab: int, max_len: int, width: int = 64, depth: int = 2, heads: int = 4) -> None:
        super().__init__()
        self.embed = nn.Embedding(vocab, width)
        self.pos = nn.Parameter(torch.randn(1, max_len, width) * 0.02)
        layer = nn.TransformerEncoderLayer(
            width, heads, 4 * width, dropout=0.0, batch_first=True, norm_first=True
        )
        self.blocks = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(width)
        self.head = nn.Linear(width, vocab)

    def forward(self, ids: torch.Tensor) -> torch.Tensor:
        """(B, L) -> logits (B, L, vocab)."""
        n = ids.shape[1]
        mask = torch.triu(torch.full((n, n), float("-inf")), diagonal=1)
        h = self.blocks(self.embed(ids) + self.pos[:, :n], mask=mask, is_causal=True)
        return self.head(self.norm(h))


def pad_sequences(
    seqs: Sequence[np.ndarray] | np.ndarray, pad: int, length: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Variable-length ids -> (N, L) padded array and (N, L) bool mask of real tokens.

    ``length`` fixes L (longer sequences are cut); by default L is the longest sequence.
    """
    if isinstance(seqs, np.ndarray) and seqs.ndim == 2 and (length is None or length == seqs.shape[1]):
        return seqs.astype(np.int64), np.ones(seqs.shape, bool)
    length = length or max(len(s) for s in seqs)
    out = np.full((len(seqs), length), pad, np.int64)
    mask = np.zeros((len(seqs), length), bool)
    for i, s in enumerate(seqs):
        s = np.asarray(s)[:length]
        out[i, : len(s)] = s
        mask[i, : len(s)] = True
    return out, mask


def next_token_entropy(
    train_ids: np.ndarray,
    train_mask: np.ndarray,
    test_ids: np.ndarray,
    test_mask: np.ndarray,
    vocab_size: int,
    seed: int,
    steps: int = 400,
    batch: int = 256,
    lr: float = 3e-3,
) -> dict[str, list[float]]:
    """Train a TinyGPT on (N, L) ids; per-position entropy and NLL of the next token on held-out ids.

    Position k's distribution is predicted from tokens < k (position 0 from BOS alone).
    """
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    bos, pad = vocab_size, vocab_size + 1
    length = train_ids.shape[1]
    model = TinyGPT(vocab_size + 2, length)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)

    def inputs(ids: np.ndarray, mask: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = np.where(mask, ids, pad)
        inp = np.concatenate([np.full((len(x), 1), bos), x[:, :-1]], axis=1)
        return torch.from_numpy(inp), torch.from_numpy(x), torch.from_numpy(mask)

    model.train()
    for _ in range(steps):
        idx = rng.integers(0, len(train_ids), size=min(batch, len(train_ids)))
        inp, tgt, m = inputs(train_ids[idx], train_mask[idx])
        logits = model(inp)[..., :vocab_size]  # never predict BOS/PAD
        loss = F.cross_entropy(logits[m], tgt[m])
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    model.eval()
    ent_sum, nll_sum, count = np.zeros(length), np.zeros(length), np.zeros(length)
    with torch.no_grad():
        for lo in range(0, len(test_ids), 1024):
            inp, tgt, m = inputs(test_ids[lo : lo + 1024], test_mask[lo : lo + 1024])
            logp = F.log_softmax(model(inp)[..., :vocab_size], dim=-1)  # (B, L, V)
            ent = -(logp.exp() * logp).sum(-1)  # (B, L)
            nll = -logp.gather(-1, tgt.clamp_max(vocab_size - 1)[..., None])[..., 0]
            mf = m.float()
            ent_sum += (ent * mf).sum(0).numpy()
            nll_sum += (nll * mf).sum(0).numpy()
            count += mf.sum(0).numpy()
    keep = count > 0
    return {"entropy": (ent_sum[keep] / count[keep]).tolist(), "nll": (nll_sum[keep] / count[keep]).tolist()}


def slope_ci(curves: Sequence[Sequence[float]]) -> dict[str, float]:
    """Least-squares slope of each curve over the relative position k / (L - 1) in [0, 1], then the
    mean and a 95% t-interval over the curves (seeds)."""
    slopes = []
    for c in curves:
        y = np.asarray(c, float)
        x = np.linspace(0, 1, len(y)) if len(y) > 1 else np.zeros(1)
        slopes.append(float(np.polyfit(x, y, 1)[0]) if len(y) > 1 else 0.0)
    n = len(slopes)
    mean = float(np.mean(slopes))
    if n > 1:
        from scipy.stats import t as student

        half = float(student.ppf(0.975, n - 1) * np.std(slopes, ddof=1) / math.sqrt(n))
    else:
        half = float("nan")
    return {"slope": mean, "ci95": [mean - half, mean + half], "per_seed": slopes}


def entropy_probe(
    encode,
    vocab_size: int,
    train_chunks: np.ndarray,
    test_chunks: np.ndarray,
    seeds: Sequence[int],
    steps: int,
    reverse: bool,
    batch: int = 128,
) -> dict:
    """Forward (and reversed) next-token entropy curves of one tokenizer, with slopes and CIs."""

    def ids_of(chunks, length=None):
        toks = encode(chunks)
        return pad_sequences(toks if isinstance(toks, np.ndarray) else list(toks), pad=0, length=length)

    tr, trm = ids_of(train_chunks)
    te, tem = ids_of(test_chunks, length=tr.shape[1])  # held-out positions beyond training's are cut
    out: dict = {}
    for direction in ("forward", "reverse") if reverse else ("forward",):
        if direction == "reverse":  # reverse each sequence's real tokens (padding stays at the end)
            tr, te = _reverse(tr, trm), _reverse(te, tem)
        runs = [
            next_token_entropy(tr, trm, te, tem, vocab_size, seed=s, steps=steps, batch=batch) for s in seeds
        ]
        ent = np.mean([r["entropy"] for r in runs], axis=0)
        out[direction] = ent.tolist()
        out[f"{direction}_nll"] = np.mean([r["nll"] for r in runs], axis=0).tolist()
        out[f"{direction}_slope"] = slope_ci([r["entropy"] for r in runs])
        out[f"{direction}_per_seed"] = [r["entropy"] for r in runs]
    out["tokens_per_chunk_max"] = int(tr.shape[1])
    return out


def _reverse(ids: np.ndarray, mask: np.ndarray) -> np.ndarray:
    out = ids.copy()
    for i in range(len(ids)):
        n = int(mask[i].sum())
        out[i, :n] = ids[i, :n][::-1]
    return out
