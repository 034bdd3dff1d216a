"""``VLAModel``: the module Accelerate/DDP wraps -- backbone, state projection, optional vision encoder.

The prefix of every sample is [image embeddings x N, if configured] [text ids] [state embedding x
num_state_tokens] [prompt suffix ids]; the state (the 39-D observation) is standardized with the
training mean/std, clipped to +-STATE_CLIP and projected to ``num_state_tokens`` embeddings.

Axes: B batch, P prefix length, T suffix length, W width, S state dims.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .config import PolicyConfig, config_from_spec
from .vision import VisionEncoder

STATE_CLIP = 5.0


class VLAModel(nn.Module):
    """Backbone + state projection (+ vision encoder); the embedding lookup happens in ``forward``
    (inside DDP).

    Args:
        config: the policy config.
        backbone: an existing causal LM (built from ``config.backbone`` with random weights if None).
        vision: an existing ``VisionEncoder`` (built from ``config.vision`` if None and configured).
    """

    def __init__(
        self, config: PolicyConfig, backbone: nn.Module | None = None, vision: nn.Module | None = None
    ) -> None:
        super().__init__()
        from transformers import AutoModelForCausalLM

        self.config = config
        self.backbone = (
            backbone
            if backbone is not None
            else AutoModelForCausalLM.from_config(config_from_spec(config.backbone))
        )
        width = self.backbone.get_input_embeddings().embedding_dim
        if self.backbone.get_input_embeddings().num_embeddings < config.lm_vocab_size:
            raise ValueError(
                f"backbone vocabulary {self.backbone.get_input_embeddings().num_embeddings} is "
                f"smaller than the id layout needs ({config.lm_vocab_size})"
            )
        self.state_proj = nn.Linear(config.state_dim, width * config.num_state_tokens)
        self.register_buffer("state_mean", torch.zeros(config.state_dim))
        self.register_buffer("state_std", torch.ones(config.state_dim))
        self.vision = None
        if config.vision is not None:
            self.vision = vision if vision is not None else VisionEncoder(config.vision, width)

    def embed_prefix(
        self,
        text_ids: torch.Tensor,
        state: torch.Tensor,
        suffix_ids: torch.Tensor,
        images: torch.Tensor | np.ndarray | None = None,
    ) -> torch.Tensor:
        """[images (B, h, w, 3) uint8], text (B, Lt), state (B, S), prompt suffix (Ls,) -> (B, P, W)."""
        emb = self.backbone.get_input_embeddings()
        b = text_ids.shape[0]
        s = ((state.float() - self.state_mean) / self.state_std).clamp(-STATE_CLIP, STATE_CLIP)
        s = self.state_proj(s).view(b, self.config.num_state_tokens, -1)  # (B, NS, W)
        mid = emb(suffix_ids.to(text_ids.device))[None].expand(b, -1, -1)  # (B, Ls, W)
        parts = [emb(text_ids), s.to(mid.dtype), mid]
        if self.vision is not None:
            if images is None:
                raise ValueError(
                    "this policy has a vision tower: pass images, uint8 (B, h, w, 3), with the states"
                )
            if len(images) != b:
                raise ValueError(f"{len(images)} images for {b} states")
            parts.insert(0, self.vision(images).to(mid.dtype))  # (B, N, W)
        elif images is not None:
            raise ValueError("this policy is state-only (no vision tower) but images were passed")
        return torch.cat(parts, dim=1)  # (B, P, W)

    def forward(
        self,
        text_ids: torch.Tensor,
        state: torch.Tensor,
        suffix_ids: torch.Tensor,
        targets: torch.Tensor,
        images: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Teacher-forced cross-entropy on the action tokens (+EOS) only.

        Args:
            targets: (B, T) LM ids of the action suffix; PAD positions carry no loss.
        Returns:
            the mean loss over the non-PAD target tokens.
        """
        prefix = self.embed_prefix(text_ids, state, suffix_ids, images)  # (B, P, W)
        inputs = torch.cat([prefix, self.backbone.get_input_embeddings()(targets[:, :-1])], dim=1)
        t = targets.shape[1]
        logits = self.backbone(inputs_embeds=inputs, use_cache=False, logits_to_keep=t).logits  # (B, T, V)
        labels = targets.masked_fill(targets == self.config.pad_id, -100)
        return nn.functional.cross_entropy(
            logits.float().reshape(-1, logits.shape[-1]), labels.reshape(-1), ignore_index=-100
        )
