"""Dual-stream action encoder: 2D CNN (weight-normalized) over the [H, D] grid + K learnable queries
joined by MMDiT blocks; the K query outputs are the latent. Optionally (``linear_queries``) each
query also starts from a linear read of the whole chunk.

Axes: B batch, H horizon, D action dims, K queries, W width, C CNN channels.
"""

from __future__ import annotations

import torch
from einops import rearrange
from torch import nn
from torch.nn.utils.parametrizations import weight_norm

from .config import CATokConfig
from .mmdit import joint_stack


class ActionCNN(nn.Module):
    """(B, H, D) -> (B, C, H, D): 3x3 convolutions with weight normalization, same padding."""

    def __init__(self, channels: int, num_layers: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        in_ch = 1
        for _ in range(max(num_layers, 1)):
            layers += [weight_norm(nn.Conv2d(in_ch, channels, kernel_size=3, padding=1)), nn.GELU()]
            in_ch = channels
        self.net = nn.Sequential(*layers[:-1])  # no activation after the last convolution

    def forward(self, actions: torch.Tensor) -> torch.Tensor:
        return self.net(actions[:, None])  # (B, C, H, D)


class DualStreamEncoder(nn.Module):
    """Normalized action chunk (B, H, D) -> latent queries (B, K, W)."""

    def __init__(self, config: CATokConfig) -> None:
        super().__init__()
        enc = config.encoder
        self.patch_time, self.patch_dims = enc.patch_time, config.patch_dims
        self.cnn = ActionCNN(enc.cnn_channels, enc.cnn_layers)
        self.patch_proj = nn.Linear(enc.cnn_channels * self.patch_time * self.patch_dims, config.width)
        grid = (config.horizon // self.patch_time, config.action_dim // self.patch_dims)
        # Learnable 2D positional embedding over the (time patch, dim patch) grid.
        self.action_pos = nn.Parameter(torch.randn(1, grid[0], grid[1], config.width) * 0.02)
        self.queries = nn.Parameter(torch.randn(1, config.num_tokens, config.width) * 0.02)
        self.query_pos = nn.Parameter(torch.randn(1, config.num_tokens, config.width) * 0.02)
        self.query_in = (
            nn.Linear(config.horizon * config.action_dim, config.num_tokens * config.width)
            if enc.linear_queries
            else None
        )
        self.blocks = joint_stack(config.width, enc.num_heads, enc.mlp_ratio, enc.depth, conditioned=False,
                                  discard_last="x")
        self.out_norm = nn.LayerNorm(config.width)

    def forward(self, actions: torch.Tensor) -> torch.Tensor:
        feats = self.cnn(actions)  # (B, C, H, D)
        patches = rearrange(
            feats, "b c (h ph) (d pd) -> b h d (ph pd c)", ph=self.patch_time, pd=self.patch_dims
        )
        x = self.patch_proj(patches) + self.action_pos  # (B, H/ph, D/pd, W)
        x = rearrange(x, "b h d w -> b (h d) w")  # (B, N_patches, W)
        q = (self.queries + self.query_pos).expand(actions.shape[0], -1, -1)  # (B, K, W)
        if self.query_in is not None:  # a linear read of the whole chunk per query
            q = q + self.query_in(actions.flatten(1)).view_as(q)
        for block in self.blocks:
            x, q = block(x, q)
        return self.out_norm(q)  # (B, K, W)
