"""Flow-matching decoder: an MMDiT velocity network v(x_t, t, Q~_t) with adaLN timestep conditioning.

The action stream is x_t (one token per timestep); the context stream is the K token embeddings
after conditional annealing (``flow.annealing_mask``): at time t the first floor(t K) are zeros.
Axes: B batch, H horizon, D action dims, K tokens, W width.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from . import flow
from .config import CATokConfig
from .mmdit import JointBlock, TimestepEmbedding, modulate


class FlowDecoder(nn.Module):
    def __init__(self, config: CATokConfig) -> None:
        super().__init__()
        dec = config.decoder
        self.num_tokens = config.num_tokens
        self.conditional_annealing = dec.conditional_annealing
        self.random_token_mask_prob = dec.random_token_mask_prob
        self.tail_dropout_prob = dec.tail_dropout_prob
        self.x_in = nn.Linear(config.action_dim, config.width)
        self.x_pos = nn.Parameter(torch.randn(1, config.horizon, config.width) * 0.02)
        # Slot embeddings are added after masking, so a masked slot carries no token information.
        self.token_pos = nn.Parameter(torch.randn(1, config.num_tokens, config.width) * 0.02)
        self.t_embed = TimestepEmbedding(config.width)
        self.blocks = nn.ModuleList(
            JointBlock(
                config.width,
                dec.num_heads,
                dec.mlp_ratio,
                conditioned=True,
                discard="c" if i == dec.depth - 1 else None,
            )
            for i in range(dec.depth)
        )
        self.final_norm = nn.LayerNorm(config.width, elementwise_affine=False, eps=1e-6)
        self.final_mod = nn.Linear(config.width, 2 * config.width)
        self.out = nn.Linear(config.width, config.action_dim)
        for layer in (self.final_mod, self.out):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)
        if dec.objective == "direct":
            # A VQ-VAE decoder runs at the fixed t = 0 on the fixed input 0, so the timestep
            # embedding is one constant: with adaLN-Zero's closed residual gates nothing varies
            # across samples to open them, and training sits on a plateau. Open the gates at init.
            width = config.width
            for block in self.blocks:
                for stream in (block.x_stream, block.c_stream):
                    if stream.modulation is not None and not stream.pre_only:
                        with torch.no_grad():
                            stream.modulation.bias[2 * width : 3 * width] = 1.0  # attention gate
                            stream.modulation.bias[5 * width : 6 * width] = 1.0  # MLP gate

    def active_tokens(self, t: torch.Tensor) -> torch.Tensor:
        """(B,) -> (B, K) bool: which token embeddings condition the velocity at time t."""
        if self.conditional_annealing:
            active = flow.annealing_mask(t, self.num_tokens)
            if self.training and self.tail_dropout_prob > 0:
                active &= self.tail_keep(t.shape[0], t.device)
            return active
        active = torch.ones(t.shape[0], self.num_tokens, dtype=torch.bool, device=t.device)
        if self.training and self.tail_dropout_prob > 0:
            active &= self.tail_keep(t.shape[0], t.device)
        if self.training and self.random_token_mask_prob > 0:  # seam for the VQ-VAE ablation C
            active &= torch.rand(active.shape, device=t.device) >= self.random_token_mask_prob
        return active

    def tail_keep(self, batch: int, device: torch.device) -> torch.Tensor:
        """(B, K) bool: True on a prefix of k ~ U{1..K} tokens for a ``tail_dropout_prob`` share of the
        rows, all True elsewhere (training only)."""
        k = torch.randint(1, self.num_tokens + 1, (batch,), device=device)
        k = torch.where(torch.rand(batch, device=device) < self.tail_dropout_prob, k, self.num_tokens)
        return torch.arange(self.num_tokens, device=device)[None] < k[:, None]

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        """x_t (B, H, D), t (B,), tokens (B, K, W) = phi(e_c) -> velocity (B, H, D)."""
        cond = flow.apply_token_mask(tokens, self.active_tokens(t)) + self.token_pos  # (B, K, W)
        x = self.x_in(x_t) + self.x_pos  # (B, H, W)
        temb = self.t_embed(t)  # (B, W)
        for block in self.blocks:
            x, cond = block(x, cond, temb)
        shift, scale = self.final_mod(F.silu(temb)).chunk(2, dim=-1)
        return self.out(modulate(self.final_norm(x), shift, scale))  # (B, H, D)
