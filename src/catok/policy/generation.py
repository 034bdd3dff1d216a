"""Constrained generation: only action ids (plus EOS for variable length) can be generated.

``backbone.generate(inputs_embeds=...)`` with a logits processor that keeps only the action ids
(plus EOS for variable length), exactly K new tokens for fixed length, greedy by default, with the
KV cache. Detokenization of the generated ids is ``VLAPolicy.generate_actions``.

Axes: B batch, P prefix length, T' generated length, W width, H horizon, D action dims.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from ..baselines.protocol import Tokens
from .config import PolicyConfig


class ActionRangeProcessor:
    """A ``LogitsProcessor``: every id outside the action range (and EOS when allowed) gets -inf."""

    def __init__(self, config: PolicyConfig) -> None:
        allowed = torch.zeros(config.lm_vocab_size, dtype=torch.bool)
        allowed[config.action_offset : config.action_offset + config.action_vocab_size] = True
        if not config.fixed_length:
            allowed[config.eos_id] = True
        self.allowed = allowed

    def __call__(self, input_ids: torch.LongTensor, scores: torch.FloatTensor) -> torch.FloatTensor:
        allowed = self.allowed.to(scores.device)
        if scores.shape[-1] > allowed.shape[0]:  # a backbone with padded embedding rows
            allowed = torch.cat([allowed, allowed.new_zeros(scores.shape[-1] - allowed.shape[0])])
        return scores.masked_fill(~allowed[: scores.shape[-1]], float("-inf"))


class ActionOutput(NamedTuple):
    """``actions`` (B, H, D) raw units; ``valid`` (B,) decodable and finite; ``tokens`` the action ids
    (int64 (B, K), or a list of B arrays for variable length); ``generate_s``/``decode_s`` wall time."""

    actions: np.ndarray
    valid: np.ndarray
    tokens: Tokens
    generate_s: float
    decode_s: float


def generate_lm_ids(
    backbone: nn.Module,
    config: PolicyConfig,
    embeds: torch.Tensor,
    max_new_tokens: int,
    *,
    do_sample: bool = False,
    temperature: float = 1.0,
) -> torch.Tensor:
    """Prefix embeddings (B, P, W) -> (B, T') new LM ids (T' <= max_new_tokens), constrained to the
    action range (and EOS, then PAD, for variable length)."""
    from transformers import GenerationConfig, LogitsProcessorList

    c = config
    gen = GenerationConfig(
        max_new_tokens=max_new_tokens,
        min_new_tokens=max_new_tokens if c.fixed_length else 1,
        do_sample=do_sample,
        temperature=temperature if do_sample else None,
        top_k=None,
        top_p=None,
        eos_token_id=None if c.fixed_length else c.eos_id,
        pad_token_id=c.pad_id,
        bos_token_id=None,
        use_cache=True,
    )
    mask = torch.ones(embeds.shape[:2], dtype=torch.long, device=embeds.device)
    return backbone.generate(
        inputs_embeds=embeds,
        attention_mask=mask,
        generation_config=gen,
        logits_processor=LogitsProcessorList([ActionRangeProcessor(c)]),
    )
