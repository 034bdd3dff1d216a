"""Constrained generation: only action ids (plus EOS for variable length) can be generated.

Two paths give the same ids (a test checks it on several prefixes, greedy):

* **lean** (the default, ``generate_lm_ids_lean``): one prefill forward of the backbone's base model
  over the prefix embeddings, then a greedy (or seeded sampled) loop over its KV cache that feeds
  each new id's embedding. Logits are computed only for the allowed ids: the last hidden state times
  the rows of the LM head that belong to them (``ActionHead``, a view of the weight, so it follows
  training and weight tying), so a step costs the same whatever the vocabulary size;
* **reference** (``generate_lm_ids``): ``backbone.generate(inputs_embeds=...)`` with a logits
  processor that sets every other id to -inf.

Both emit exactly K new ids for fixed-length tokenizers; for variable length (FAST) the first id is
an action id, then action ids or EOS; a row that emitted EOS is filled with PAD, and generation
stops when every row has emitted EOS or after ``max_new_tokens``. Detokenization of the generated
ids is ``VLAPolicy.generate_actions``.

Axes: B batch, P prefix length, T' generated length, W width, A allowed ids, H horizon, D action dims.
"""

from __future__ import annotations

import functools
import inspect
import time
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..interface import Tokens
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
    (int64 (B, K), or a list of B arrays for variable length).

    Wall times, in seconds: ``generate_s`` the whole generation (text encoding, prefix embedding,
    generation), ``decode_s`` the detokenization; ``generate_s`` splits into ``prefill_s`` (from the
    call to the prefix's logits: text encoding, prefix embedding, any generation setup and the
    prefill forward) and ``new_tokens`` steps of ``per_token_s`` each (picking an id and, but for the
    last one, one cached forward of it).
    """

    actions: np.ndarray
    valid: np.ndarray
    tokens: Tokens
    generate_s: float
    decode_s: float
    prefill_s: float = 0.0
    per_token_s: float = 0.0
    new_tokens: int = 0


class Generated(NamedTuple):
    """New LM ids (B, T') and the ``time.perf_counter()`` reading when the prefill forward returned."""

    ids: torch.Tensor
    prefill_done: float


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def generate_lm_ids(backbone: nn.Module, config: PolicyConfig, embeds: torch.Tensor, max_new_tokens: int, *,
                    do_sample: bool = False, temperature: float = 1.0) -> Generated:
    """The reference path: prefix embeddings (B, P, W) -> (B, T') new LM ids (T' <= max_new_tokens)
    by ``backbone.generate``, constrained to the action range (and EOS, then PAD, for variable length)."""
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
    done: list[float] = []

    def first_forward_done(module, args, output) -> None:
        if not done:
            _synchronize(embeds.device)
            done.append(time.perf_counter())

    hook = backbone.register_forward_hook(first_forward_done)
    try:
        ids = backbone.generate(
            inputs_embeds=embeds,
            attention_mask=mask,
            generation_config=gen,
            logits_processor=LogitsProcessorList([ActionRangeProcessor(c)]),
        )
    finally:
        hook.remove()
    return Generated(ids, done[0] if done else time.perf_counter())


class ActionHead(NamedTuple):
    """The LM head restricted to the allowed ids [lo, lo + A): weight rows (A, W), bias (A,) or None
    (views of the head's own tensors), and the final logit soft-capping of the backbone (or None)."""

    weight: torch.Tensor
    bias: torch.Tensor | None
    softcap: float | None
    lo: int

    def logits(self, hidden: torch.Tensor, rows: int) -> torch.Tensor:
        """Last hidden states (B, W) -> float32 logits (B, rows) of the first ``rows`` allowed ids."""
        bias = None if self.bias is None else self.bias[:rows]
        logits = F.linear(hidden, self.weight[:rows], bias).float()  # (B, rows)
        if self.softcap is not None:
            logits = torch.tanh(logits / self.softcap) * self.softcap
        return logits


def action_head(backbone: nn.Module, config: PolicyConfig) -> ActionHead:
    """The rows of ``backbone``'s LM head for the action ids, then EOS (contiguous in the id layout:
    action ids [action_offset, eos_id), EOS = eos_id), so slicing them copies nothing.

    Raises:
        ValueError: the backbone's output embedding is not a linear layer, or is too small.
    """
    head = backbone.get_output_embeddings()
    if not isinstance(head, nn.Linear):
        raise ValueError(
            f"the lean generation path needs a linear LM head, got {type(head).__name__}; use lean=False"
        )
    c = config
    lo, hi = c.action_offset, c.eos_id + 1
    if head.out_features < hi:
        raise ValueError(f"the LM head has {head.out_features} rows, the id layout needs {hi}")
    bias = None if head.bias is None else head.bias[lo:hi]
    softcap = getattr(backbone.config, "final_logit_softcapping", None)
    return ActionHead(head.weight[lo:hi], bias, float(softcap) if softcap else None, lo)


@functools.cache
def _cache_keyword(model_type: type) -> str:
    """The name the base model's forward takes its KV cache under (``cache`` from transformers 5.x on,
    ``past_key_values`` before)."""
    params = inspect.signature(model_type.forward).parameters
    return "cache" if "cache" in params else "past_key_values"


def generate_lm_ids_lean(
    backbone: nn.Module,
    config: PolicyConfig,
    embeds: torch.Tensor,
    max_new_tokens: int,
    *,
    do_sample: bool = False,
    temperature: float = 1.0,
    generator: torch.Generator | None = None,
) -> Generated:
    """The lean path: prefix embeddings (B, P, W) -> (B, T') new LM ids, the same ids as
    ``generate_lm_ids`` when greedy. ``generator`` seeds the sampling (``do_sample=True``)."""
    c = config
    if do_sample and not temperature > 0:
        raise ValueError(f"temperature must be positive when sampling, got {temperature!r}")
    head = action_head(backbone, c)
    base = backbone.base_model
    key = _cache_keyword(type(base))
    embed = backbone.get_input_embeddings()
    out = base(inputs_embeds=embeds, use_cache=True)
    cache = getattr(out, key)
    hidden = out.last_hidden_state[:, -1]  # (B, W)
    _synchronize(embeds.device)
    prefill_done = time.perf_counter()
    n_act, b = c.action_vocab_size, embeds.shape[0]
    finished = torch.zeros(b, dtype=torch.bool, device=embeds.device)
    new: list[torch.Tensor] = []
    for step in range(max_new_tokens):
        if step > 0:
            out = base(inputs_embeds=embed(new[-1][:, None]), use_cache=True, **{key: cache})  # (B, 1, W)
            hidden = out.last_hidden_state[:, -1]  # (B, W)
        # EOS is allowed from the second id on (variable length only); the action ids come first
        logits = head.logits(hidden, n_act if c.fixed_length or step == 0 else n_act + 1)  # (B, A)
        if do_sample:
            probs = torch.softmax(logits / temperature, dim=-1)
            pick = torch.multinomial(probs, 1, generator=generator)[:, 0]
        else:
            pick = logits.argmax(dim=-1)
        ids = pick + head.lo  # (B,) LM ids
        if not c.fixed_length:
            ids = torch.where(finished, torch.full_like(ids, c.pad_id), ids)
            finished |= ids == c.eos_id
        new.append(ids)
        if not c.fixed_length and bool(finished.all()):
            break
    return Generated(torch.stack(new, dim=1), prefill_done)  # (B, T')
