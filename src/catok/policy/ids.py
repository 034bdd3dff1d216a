"""The action-id layout: action-tokenizer ids <-> LM ids, and the frozen tokenizer behind them.

Action ids take a reserved range at the end of the LM vocabulary, as FAST/openpi map onto the
vocabulary tail: LM id = ``action_offset + a`` with ``action_offset = text_vocab_size``; then EOS
and PAD. ``lm_vocab_size = text_vocab_size + action_vocab_size + 2``. Fixed-length tokenizers emit
exactly K action ids; variable-length ones (FAST) are EOS-terminated and PAD-filled.

The action tokenizer is frozen: it only encodes training labels and decodes generated ids; its
parameters are never in the optimizer and have ``requires_grad=False``.

Axes: B batch, T suffix length, K action tokens.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from ..interface import ActionTokenizer, Tokens
from .config import PolicyConfig


def to_lm_ids(config: PolicyConfig, tokens: Tokens) -> torch.Tensor:
    """Action-tokenizer ids -> (B, T) LM ids: + action_offset; variable length gets EOS then PAD.

    T = K for fixed length, else max_new_tokens (= upper bound K + 1 for the EOS).
    """
    c = config
    if c.fixed_length:
        ids = torch.as_tensor(np.asarray(tokens), dtype=torch.long)
        if ids.ndim != 2 or ids.shape[1] != c.num_action_tokens:
            raise ValueError(
                f"expected (B, {c.num_action_tokens}) action ids, got shape {tuple(ids.shape)}"
            )
        check_action_ids(c, ids)
        return ids + c.action_offset
    out = torch.full((len(tokens), c.max_new_tokens), c.pad_id, dtype=torch.long)
    for b, seq in enumerate(tokens):
        seq = torch.as_tensor(np.asarray(seq), dtype=torch.long).reshape(-1)
        if len(seq) > c.num_action_tokens:
            raise ValueError(
                f"sequence {b} has {len(seq)} action ids, more than the bound {c.num_action_tokens}"
            )
        check_action_ids(c, seq)
        out[b, : len(seq)] = seq + c.action_offset
        out[b, len(seq)] = c.eos_id
    return out


def from_lm_ids(config: PolicyConfig, lm_ids: torch.Tensor | np.ndarray) -> tuple[Tokens, np.ndarray]:
    """(B, T) LM ids -> (action-tokenizer ids, (B,) well-formed).

    Fixed length: (B, K) int64; a row that is not K action ids is not well-formed (its ids are
    clamped into range so the array stays decodable). Variable length: each row cut at its first
    EOS; a row without EOS, or with a non-action id before it, is not well-formed.
    """
    c = config
    ids = torch.as_tensor(np.asarray(lm_ids), dtype=torch.long)
    a = ids - c.action_offset
    in_range = (a >= 0) & (a < c.action_vocab_size)
    if c.fixed_length:
        ok = (in_range.all(dim=1) & torch.tensor(ids.shape[1] == c.num_action_tokens)).numpy()
        return a[:, : c.num_action_tokens].clamp(0, c.action_vocab_size - 1).numpy(), ok
    seqs, ok = [], np.zeros(ids.shape[0], bool)
    for b, row in enumerate(ids):
        eos = torch.nonzero(row == c.eos_id)
        end = int(eos[0]) if len(eos) else len(row)
        body = a[b, :end]
        good = bool(in_range[b, :end].all())
        ok[b] = good and len(eos) > 0
        seqs.append(body.numpy() if good else body[in_range[b, :end]].numpy())
    return seqs, ok


def check_action_ids(config: PolicyConfig, ids: torch.Tensor) -> None:
    """ValueError unless every id lies in [0, action_vocab_size)."""
    if ids.numel() and (ids.min() < 0 or ids.max() >= config.action_vocab_size):
        raise ValueError(
            f"action ids must lie in [0, {config.action_vocab_size}), got "
            f"[{int(ids.min())}, {int(ids.max())}]"
        )


def tokenizer_modules(tok: ActionTokenizer) -> list[nn.Module]:
    """The torch modules inside an action tokenizer (none for BIN/FAST)."""
    found: list[nn.Module] = []
    for value in vars(tok).values():
        if isinstance(value, nn.Module):
            found.append(value)
        elif isinstance(getattr(value, "model", None), nn.Module):
            found.append(value.model)
    return found


def freeze_tokenizer(tok: ActionTokenizer) -> ActionTokenizer:
    """eval(), requires_grad=False and no leftover .grad on every parameter of the tokenizer (in place)."""
    for m in tokenizer_modules(tok):
        m.eval()
        m.requires_grad_(False)
        for p in m.parameters():
            p.grad = None
    return tok


def check_tokenizer_matches(config: PolicyConfig, tok: ActionTokenizer, where: str = "the policy") -> None:
    """Refuse an action tokenizer whose layout differs from ``config`` (ValueError naming each field)."""
    expected = {
        "tokenizer name": config.tokenizer_name,
        "vocab_size": config.action_vocab_size,
        "horizon": config.horizon,
        "action_dim": config.action_dim,
        "num_tokens": config.num_action_tokens,
        "fixed_length": config.fixed_length,
    }
    got = {
        "tokenizer name": tok.name,
        "vocab_size": tok.vocab_size,
        "horizon": tok.horizon,
        "action_dim": tok.action_dim,
        "num_tokens": tok.num_tokens,
        "fixed_length": tok.fixed_length,
    }
    bad = [
        f"{k}: policy expects {expected[k]!r}, tokenizer has {got[k]!r}"
        for k in expected
        if expected[k] != got[k]
    ]
    if bad:
        raise ValueError(f"the action tokenizer does not match {where}: " + "; ".join(bad))
