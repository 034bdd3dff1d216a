"""CATokModel: encoder -> factorized VQ -> flow-matching decoder, and the training loss.

Works in normalized action space; ``CATokTokenizer`` wraps it with the normalizer and input checks.

Decoding has two paths with the same outputs (within float rounding; tests hold them to 1e-5):
the plain one, and the lean one (the default, ``lean_decode``; ``catok.lean``) that runs in eval
mode without autograd and reuses what does not depend on the ids. ``train()`` drops its tables; call
``clear_decode_cache()`` after an in-place edit through ``.data``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import nn

from . import flow
from .allocation import MIN_COMPONENT_RANGE, discrete_pattern_table, principal_components  # noqa: F401
from .config import CATokConfig
from .decoder import FlowDecoder
from .encoder import DualStreamEncoder
from .lean import LeanCache, LeanTables, decode_lean
from .quantizer import make_quantizer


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
    """Encoder -> factorized VQ -> flow decoder.

    ``lean_decode`` (default True): ``decode`` takes the lean path when a call does not pass
    ``lean``; False: the plain one.
    """

    def __init__(self, config: CATokConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = DualStreamEncoder(config)
        self.quantizer = make_quantizer(
            config.width, config.quantizer, config.num_tokens, config.horizon * config.action_dim
        )
        self.decoder = FlowDecoder(config)
        self.register_buffer("dct", dct_matrix(config.horizon), persistent=False)
        dims = config.quantizer.discrete_dims
        if dims:  # the pattern token's table (quantizer.discrete_dims), set by init_linear_code
            self.register_buffer("discrete_index", torch.tensor(dims, dtype=torch.long), persistent=False)
            size = config.quantizer.codebook_size
            self.register_buffer("patterns", torch.zeros(size, config.horizon, len(dims)))
        self.lean_decode = True
        self._lean_cache = LeanCache()

    def train(self, mode: bool = True) -> CATokModel:
        """``nn.Module.train``; ``train()`` also drops the lean-decoding tables."""
        self._lean_cache.forget_sources()  # look up again which tensors the tables come from
        if mode:
            self._lean_cache.tables = None
        return super().train(mode)

    def clear_decode_cache(self) -> None:
        """Drop the lean-decoding tables (they are rebuilt on the next decode)."""
        self._lean_cache.clear()

    @property
    def _lean(self) -> LeanTables | None:
        """The lean-decoding tables built so far (None before the first lean decode)."""
        return self._lean_cache.tables

    def quantize(self, x1: torch.Tensor):
        """Normalized chunks (B, H, D) -> the bottleneck's ``VQOutput`` (a ``linear_code`` quantizer
        reads the chunk beside the encoder's queries; with ``discrete_dims`` token 0 is the id of the
        nearest pattern)."""
        if self.config.quantizer.linear_code:
            pattern = None
            if self.config.quantizer.discrete_dims:
                size = self.patterns.shape[0]
                pattern = 2 * (self.pattern_ids(x1).to(x1.dtype) + 0.5) / size - 1  # its cell's midpoint
            return self.quantizer(self.encoder(x1), x1, pattern)
        return self.quantizer(self.encoder(x1))

    @torch.no_grad()
    def pattern_ids(self, x1: torch.Tensor) -> torch.Tensor:
        """Normalized chunks (B, H, D) -> (B,) the nearest pattern of their discrete dims (Euclidean;
        the first, most frequent, of equally near ones)."""
        sub = x1[:, :, self.discrete_index].flatten(1)  # (B, H * n)
        return torch.cdist(sub.float(), self.patterns.flatten(1).float()).argmin(dim=1)

    def encode(self, x1: torch.Tensor) -> torch.Tensor:
        """Normalized chunks (B, H, D) -> token ids (B, K)."""
        return self.quantize(x1).indices

    @torch.no_grad()
    def init_linear_code(self, chunks: torch.Tensor, tail: float = 1e-3) -> dict:
        """Start a ``linear_code`` model from the linear code of ``chunks`` (N, H, D), normalized
        training chunks; returns what was set (for the training log).

        The principal components of the chunks, in order of variance, go to the G x d numbers in
        order of their levels (``fsq_levels`` or ``token_levels``; more levels first, then latent by
        latent; a number of one level takes none). Number n
        reads its component c as 2 (c - lo) / (hi - lo) - 1, with lo, hi the ``tail`` and 1 - ``tail``
        quantiles of c over the chunks (widened by ``quantizer.linear_code_margin`` x (hi - lo) on each
        side), so that the grid spans the training range. psi's own output
        starts at zero, so the tokens are at first exactly the linear code's. The decoder's linear
        read of the last stage's tokens (the full value of every latent) is set to map the
        numbers back to the chunk, x = mean + sum_n component_n c_n, and the network's own output
        starts at zero (as always), so decoding reproduces the linear code until training moves it.
        Numbers beyond the rank of the chunks (components whose range is below
        ``MIN_COMPONENT_RANGE``) stay at 0.
        """
        q, cfg = self.quantizer, self.config
        if getattr(q, "skip", None) is None:
            raise ValueError("init_linear_code needs a model with quantizer.linear_code=True")
        if chunks.ndim != 3 or chunks.shape[1:] != (cfg.horizon, cfg.action_dim) or len(chunks) < 2:
            raise ValueError(
                f"init_linear_code expects normalized chunks (N >= 2, {cfg.horizon}, {cfg.action_dim}), "
                f"got shape {tuple(chunks.shape)}"
            )
        levels = q.levels.double().flatten()  # (G * d,) slot g * d + i
        groups, d, stages, k = q.groups, q.levels.shape[1], q.num_stages, cfg.num_tokens
        dims = list(cfg.quantizer.discrete_dims)
        info = {}
        if dims:  # token 0 is the pattern token: its numbers take no component
            info = self._fit_patterns(chunks)
            levels[:d] = 1
            chunks = chunks.clone()
            chunks[:, :, dims] = 0.0  # the components of the other dims
        x = chunks.double().flatten(1)  # (N, H*D)
        n = int((levels > 1).sum())  # a number of one level (token_levels) carries nothing
        mean, comps, coef, lo, hi = principal_components(chunks, n, tail, cfg.quantizer.linear_code_margin)
        half, mid = (hi - lo) / 2, (hi + lo) / 2
        # Slots g * d + i, the numbers with more levels first (stable: latent by latent).
        slots = sorted((s for s in range(groups * d) if levels[s] > 1), key=lambda s: (-float(levels[s]), s))
        w_skip = torch.zeros(groups * d, x.shape[1], dtype=torch.float64)
        b_skip = torch.zeros(groups * d, dtype=torch.float64)
        to_chunk = torch.zeros(x.shape[1], groups * d, dtype=torch.float64)  # number value -> chunk
        const = mean.clone()
        for rank, slot in enumerate(slots[: len(comps)]):
            w_skip[slot] = comps[rank] / half[rank]
            b_skip[slot] = -(mean @ comps[rank] + mid[rank]) / half[rank]
            to_chunk[:, slot] = comps[rank] * half[rank]
            const += comps[rank] * mid[rank]
        q.skip.weight.copy_(w_skip)
        q.skip.bias.copy_(b_skip)
        q.proj_in.weight.zero_()
        q.proj_in.bias.zero_()
        # The read of the masked stream: cond_k = phi(value_k) + token_pos_k for an active token.
        read = self.decoder.read
        phi_w, phi_b = q.proj_out.weight.double(), q.proj_out.bias.double()  # (W, d), (W,)
        inv = torch.linalg.pinv(phi_w)  # (d, W)
        pos = self.decoder.token_pos[0].double()  # (K, W)
        weight = torch.zeros(x.shape[1], k, cfg.width, dtype=torch.float64)
        bias = const
        for g in range(groups):
            tok = (stages - 1) * groups + g  # the last stage of latent g
            block = to_chunk[:, g * d : (g + 1) * d] @ inv  # (H*D, W)
            weight[:, tok] = block
            bias = bias - block @ (phi_b + pos[tok])
        read.weight.copy_(weight.reshape(x.shape[1], k * cfg.width))
        read.bias.copy_(bias)
        self.clear_decode_cache()
        explained = float(coef.var(0).sum() / (x - mean).var(0).sum().clamp(min=1e-12))
        return {"components": len(comps), "explained_variance": explained, **info}

    def _fit_patterns(self, chunks: torch.Tensor) -> dict:
        """The pattern table from ``chunks`` (N, H, D): ``discrete_pattern_table`` of their
        discrete dims' parts, copied into ``patterns``."""
        table, info = discrete_pattern_table(chunks[:, :, self.discrete_index], self.patterns.shape[0])
        self.patterns.copy_(table.to(self.patterns.dtype))
        return info

    def decode(
        self,
        indices: torch.Tensor,
        num_steps: int = 1,
        x0: torch.Tensor | None = None,
        keep: torch.Tensor | None = None,
        *,
        lean: bool | None = None,
    ) -> torch.Tensor:
        """Token ids (B, K) -> normalized chunks (B, H, D) by an Euler solve from x_0 (zeros by default).

        ``keep`` (B, K) bool: token embeddings where it is False are replaced by zeros -- the
        neutral value conditional annealing uses -- for prefix decoding and token removal.
        ``lean``: the lean path (True; it needs eval mode and no autograd, else the plain one runs)
        or the plain one (False); None: ``lean_decode``.
        With ``config.decode_clamp`` the result is clamped to [-1, 1], the range of every
        normalized chunk (the normalizer clips to it), so the clamp never moves a chunk away from
        its ground truth.
        """
        x = self._decode(indices, num_steps, x0, keep, lean)
        if self.config.quantizer.discrete_dims:  # token 0 names the discrete dims' pattern exactly
            known = indices[:, 0] if keep is None else indices[:, 0].where(keep[:, 0], -1)
            sub = self.patterns[known.clamp(min=0) % self.patterns.shape[0]]  # (B, H, n)
            write = (known >= 0).view(-1, 1, 1)
            x = x.clone()
            x[:, :, self.discrete_index] = torch.where(write, sub.to(x.dtype), x[:, :, self.discrete_index])
        return x.clamp(-1.0, 1.0) if self.config.decode_clamp else x

    def _decode(
        self,
        indices: torch.Tensor,
        num_steps: int,
        x0: torch.Tensor | None,
        keep: torch.Tensor | None,
        lean: bool | None,
    ) -> torch.Tensor:
        lean = self.lean_decode if lean is None else lean
        if lean and not (self.training or self.decoder.training) and not torch.is_grad_enabled():
            tables = self._lean_cache.tables_for(self)
            if tables is not None:
                return self._decode_lean(tables, indices, num_steps, x0, keep)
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

    def _decode_lean(
        self,
        tables: LeanTables,
        indices: torch.Tensor,
        num_steps: int,
        x0: torch.Tensor | None,
        keep: torch.Tensor | None,
    ) -> torch.Tensor:
        return decode_lean(self, tables, indices, num_steps, x0, keep)

    def _direct(self, tokens: torch.Tensor) -> torch.Tensor:
        b = tokens.shape[0]
        zeros = tokens.new_zeros(b, self.config.horizon, self.config.action_dim)
        return self.decoder(zeros, tokens.new_zeros(b), tokens)  # (B, H, D)

    def sample_t(self, batch: int, device: torch.device) -> torch.Tensor:
        """(B,) training flow times, U[0, 1] (rectified flow)."""
        return torch.rand(batch, device=device)

    def forward(self, x1: torch.Tensor) -> LossOutput:
        """The training loss (so that data-parallel wrappers see it as the forward pass)."""
        return self.loss(x1)

    def loss(self, x1: torch.Tensor) -> LossOutput:
        """x1: normalized chunks (B, H, D) -> L = L_FM + alpha L_smooth + beta L_VQ and metrics."""
        cfg = self.config.loss
        vq = self.quantize(x1)
        if self.config.decoder.objective == "direct":
            # VQ-VAE ablations: the same loss terms on the one-pass reconstruction.
            v, target = self._direct(vq.quantized), x1
        else:
            t = self.sample_t(x1.shape[0], x1.device)  # (B,)
            x0 = torch.randn_like(x1)
            n_start = int(round(cfg.zero_start_fraction * x1.shape[0]))
            if n_start:  # the last rows: one-step decoding's start, t = 0 and x_0 = 0 (LossConfig)
                t[-n_start:] = 0.0
                x0[-n_start:] = 0.0
            x_t = flow.interpolate(x0, x1, t)
            if self.config.decoder.prediction == "data":  # x-prediction: the loss is on x1_hat
                v, target = self.decoder(x_t, t, vq.quantized), x1
            else:
                target = flow.target_velocity(x0, x1)  # (B, H, D)
                v = self.decoder(x_t, t, vq.quantized)
        err = v - target
        spectral = torch.einsum("kh,bhd->bkd", self.dct, err)  # DCT along time: (H, H) @ (B, H, D)
        l_fm, l_smooth = err.abs().mean(), spectral.abs().mean()  # L1, the paper's Eq. 4 and 6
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
