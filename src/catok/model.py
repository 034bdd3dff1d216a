"""CATokModel: encoder -> factorized VQ -> flow-matching decoder, and the training loss.

Works in normalized action space; ``CATokTokenizer`` wraps it with the normalizer and input checks.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import nn

from . import flow
from .config import CATokConfig
from .decoder import FlowDecoder
from .encoder import DualStreamEncoder
from .quantizer import FactorizedVQ


def dct_matrix(n: int) -> torch.Tensor:
    """Orthonormal DCT-II matrix M (n, n): dct(x) = M @ x along time (matches scipy norm='ortho')."""
    k = torch.arange(n, dtype=torch.float64)[:, None]
    i = torch.arange(n, dtype=torch.float64)[None, :]
    m = torch.cos(math.pi * (i + 0.5) * k / n) * math.sqrt(2.0 / n)
    m[0] /= math.sqrt(2.0)
    return m.float()


class LossOutput(NamedTuple):
    loss: torch.Tensor
    metrics: dict[str, torch.Tensor]  # 0-d tensors: read them (a host sync) only when logging


class CATokModel(nn.Module):
    def __init__(self, config: CATokConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = DualStreamEncoder(config)
        self.quantizer = FactorizedVQ(config.width, config.quantizer)
        self.decoder = FlowDecoder(config)
        self.register_buffer("dct", dct_matrix(config.horizon), persistent=False)

    def encode(self, x1: torch.Tensor) -> torch.Tensor:
        """Normalized chunks (B, H, D) -> token ids (B, K)."""
        return self.quantizer(self.encoder(x1)).indices

    def decode(
        self,
        indices: torch.Tensor,
        num_steps: int = 1,
        x0: torch.Tensor | None = None,
        keep: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Token ids (B, K) -> normalized chunks (B, H, D) by an Euler solve from x_0 (zeros by default).

        ``keep`` (B, K) bool: token embeddings where it is False are replaced by zeros -- the
        neutral value conditional annealing uses -- for prefix decoding and token removal.
        """
        tokens = self.quantizer.lookup(indices)  # (B, K, W)
        if keep is not None:
            tokens = flow.apply_token_mask(tokens, keep)
        if self.config.decoder.objective == "direct":  # VQ-VAE ablations: one pass, no ODE
            return self._direct(tokens)
        if x0 is None:
            x0 = tokens.new_zeros(indices.shape[0], self.config.horizon, self.config.action_dim)
        if self.config.decoder.prediction == "data":  # v = (x1_hat - x_t) / (1 - t); t < 1 on the grid
            return flow.euler(
                lambda x, t: (self.decoder(x, t, tokens) - x) / (1 - t).reshape(-1, 1, 1), x0, num_steps
            )
        return flow.euler(lambda x, t: self.decoder(x, t, tokens), x0, num_steps)

    def _direct(self, tokens: torch.Tensor) -> torch.Tensor:
        b = tokens.shape[0]
        zeros = tokens.new_zeros(b, self.config.horizon, self.config.action_dim)
        return self.decoder(zeros, tokens.new_zeros(b), tokens)  # (B, H, D)

    def sample_t(self, batch: int, device: torch.device) -> torch.Tensor:
        """(B,) flow times from ``LossConfig.t_sampling`` (a ``t_zero_fraction`` of them set to 0)."""
        cfg = self.config.loss
        if cfg.t_sampling == "logit_normal":
            t = torch.sigmoid(cfg.t_loc + cfg.t_scale * torch.randn(batch, device=device))
        elif cfg.t_sampling == "power":
            t = torch.rand(batch, device=device) ** cfg.t_scale
        else:
            t = torch.rand(batch, device=device)
        n_zero = int(round(self.config.loss.t_zero_fraction * batch))
        if n_zero:
            t[:n_zero] = 0.0
        return t

    def forward(self, x1: torch.Tensor) -> LossOutput:
        """The training loss (so that data-parallel wrappers see it as the forward pass)."""
        return self.loss(x1)

    def loss(self, x1: torch.Tensor) -> LossOutput:
        """x1: normalized chunks (B, H, D) -> L = L_FM + alpha L_smooth + beta L_VQ and metrics."""
        cfg = self.config.loss
        vq = self.quantizer(self.encoder(x1))
        if self.config.decoder.objective == "direct":
            # VQ-VAE ablations: the same loss terms on the one-pass reconstruction.
            v, target = self._direct(vq.quantized), x1
        else:
            t = self.sample_t(x1.shape[0], x1.device)  # (B,)
            x0 = torch.randn_like(x1)
            x_t = flow.interpolate(x0, x1, t)
            if self.config.decoder.prediction == "data":  # x-prediction: the loss is on x1_hat
                v, target = self.decoder(x_t, t, vq.quantized), x1
            else:
                target = flow.target_velocity(x0, x1)  # (B, H, D)
                v = self.decoder(x_t, t, vq.quantized)
        l_fm = (v - target).abs().mean()
        # DCT along time: (H, H) @ (B, H, D)
        l_smooth = (torch.einsum("kh,bhd->bkd", self.dct, v - target)).abs().mean()
        loss = l_fm + cfg.alpha * l_smooth + cfg.beta * vq.commit_loss
        with torch.no_grad():  # scatter_add, not bincount: no host sync on a GPU
            flat = vq.indices.flatten()
            counts = torch.zeros(self.quantizer.codebook_size, device=flat.device).scatter_add_(
                0, flat, torch.ones_like(flat, dtype=torch.float32)
            )
            p = counts / counts.sum()
            perplexity = torch.exp(-torch.xlogy(p, p).sum())
        metrics = {
            "l_fm": l_fm.detach(),
            "l_smooth": l_smooth.detach(),
            "l_vq": vq.commit_loss.detach(),
            "batch_codes_used": (counts > 0).sum().float(),
            "batch_perplexity": perplexity,
            "restarts": torch.as_tensor(self.quantizer.last_num_restarts).float(),
        }
        return LossOutput(loss, metrics)
