"""CATokModel: encoder -> factorized VQ -> flow-matching decoder, and the training loss.

A linear-code model (``QuantizerConfig.kind = "linear"``, ``catok.lincode``) has no encoder: its
bottleneck ``LinearCode`` reads the chunk itself, and its fixed linear read of the tokens is added
to the decoder's output.

Works in normalized action space; ``CATokTokenizer`` wraps it with the normalizer and input checks.

Decoding has two paths with the same outputs (within float rounding; tests hold them to 1e-5):
the plain one, and the lean one (the default, ``lean_decode``; ``catok.lean``) that runs in eval
mode without autograd and reuses what does not depend on the ids. ``train()`` drops its tables; call
``clear_decode_cache()`` after an in-place edit through ``.data``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import torch
from torch import nn

from . import flow
from .config import CATokConfig
from .decoder import FlowDecoder
from .encoder import DualStreamEncoder
from .lean import LeanCache, LeanTables, decode_lean
from .lincode import LinearCode, LinearCodeState
from .quantizer import make_quantizer

# Rounds of (move into the ids' cells, clamp to [-1, 1]) after a linear code's decode.
PROJECTION_ROUNDS = 2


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
    ``lean``; False: the plain one. ``lincode``: the fitted state a linear-code model
    (``QuantizerConfig.kind = "linear"``) is built from (``catok.lincode.fit_linear_code``).
    """

    def __init__(self, config: CATokConfig, lincode: LinearCodeState | None = None) -> None:
        super().__init__()
        self.config = config
        self.linear = config.quantizer.kind == "linear"
        if self.linear:
            if lincode is None:
                raise ValueError("a linear-code model (quantizer.kind='linear') is built from its fitted "
                                 "state: CATokModel(config, lincode=catok.lincode.fit_linear_code(...)); "
                                 "catok train fits it from the training chunks")
            self.encoder = None  # the ids are the chunk's own linear code
            self.quantizer = LinearCode(config, lincode)
        else:
            if lincode is not None:
                raise ValueError(f"lincode is the fitted state of quantizer.kind='linear', got kind="
                                 f"{config.quantizer.kind!r}")
            self.encoder = DualStreamEncoder(config)
            self.quantizer = make_quantizer(config.width, config.quantizer, config.num_tokens)
        self.decoder = FlowDecoder(config)
        self.register_buffer("dct", dct_matrix(config.horizon), persistent=False)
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

    @property
    def lincode(self) -> LinearCodeState | None:
        """The fitted state of a linear-code model (None for the learned bottlenecks)."""
        return self.quantizer.state if self.linear else None

    def save_fitted(self, folder: str | Path) -> None:
        """Write the fitted state beside the weights (the linear code's ``lincode.json`` and
        ``lincode.safetensors``; nothing for the learned bottlenecks)."""
        if self.linear:
            self.quantizer.state.save(folder)

    @classmethod
    def for_folder(cls, config: CATokConfig, folder: str | Path) -> CATokModel:
        """A fresh model of ``config`` with the fitted state saved in ``folder`` (weights not loaded)."""
        return cls(config, LinearCodeState.load(folder) if config.quantizer.kind == "linear" else None)

    def quantize(self, x1: torch.Tensor):
        """Normalized chunks (B, H, D) -> the bottleneck's ``VQOutput`` (a linear code reads the chunk
        itself)."""
        return self.quantizer(x1) if self.linear else self.quantizer(self.encoder(x1))

    def encode(self, x1: torch.Tensor) -> torch.Tensor:
        """Normalized chunks (B, H, D) -> token ids (B, K)."""
        if self.linear and not self.quantizer.training:  # its usage statistics count in training only
            return self.quantizer.ids(x1)
        return self.quantize(x1).indices

    def fixed_read(self, indices: torch.Tensor, keep: torch.Tensor | None = None,
                   estimate: torch.Tensor | None = None):
        """The linear code's read of the tokens ``indices`` (B, K), for the decoder's ``read``
        argument: active tokens -> (B, H, D); None for the learned bottlenecks.

        ``estimate`` (B, H, D): the chunk as the flow state at time t implies it,
        (x_t - (1 - t) x_0) / t (``anchor``). A token that conditional annealing masks at t (but
        ``keep`` keeps) is read from the estimate's numbers rather than as its grid's middle: the
        masked tokens' part of the chunk is what x_t already holds, so the read stays the whole
        linear decode at every t and an Euler solve of any number of steps keeps what one step
        gives (beyond the paper; docs/recipe.md, "Multi-step decoding of the linear code"). The
        decoder network still sees the masked tokens as zeros."""
        if not self.linear:
            return None
        values = self.quantizer.values(indices)  # (B, K, d)

        def read(active: torch.Tensor | None) -> torch.Tensor:
            shown = active if keep is None else (keep if active is None else active & keep)
            if active is None or estimate is None:
                return self.quantizer.read(values, shown)
            annealed = ~active if keep is None else ~active & keep  # (B or 1, K)
            v = self.quantizer.annealed_values(values, estimate, annealed)
            return self.quantizer.read(v, shown | annealed)

        return read

    @staticmethod
    def anchor(x_t: torch.Tensor, t: torch.Tensor, x0: torch.Tensor) -> torch.Tensor:
        """The chunk the flow state implies: (x_t - (1 - t) x_0) / t, and x_t where t = 0 (no
        token is masked there)."""
        tt = t.reshape(-1, 1, 1)
        return torch.where(tt > 0, (x_t - (1 - tt) * x0) / tt.clamp(min=1e-6), x_t)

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
        A linear code's decode is moved into the cells its ids name (``LinearCode.cell_bounds``,
        ``LinearCode.project``), which
        brings no chunk farther from its ground truth (alternated with the clamp below,
        ``PROJECTION_ROUNDS`` times). With ``config.decode_clamp`` the result is clamped to [-1, 1],
        the range of every
        normalized chunk (the normalizer clips to it), so the clamp never moves a chunk away from
        its ground truth.
        """
        x = self._decode(indices, num_steps, x0, keep, lean)
        clamp = self.config.decode_clamp
        if not self.linear:
            return x.clamp(-1.0, 1.0) if clamp else x
        x = self.quantizer.write_patterns(x, indices, keep)  # token 0 names the discrete dims' pattern
        bounds = self.quantizer.cell_bounds(indices, keep)
        if not clamp:
            return self.quantizer.project(x, bounds)
        # Alternating the two projections (both sets hold the ground truth) brings no chunk farther
        # from it than the clamp alone, and ends in [-1, 1].
        x = x.clamp(-1.0, 1.0)
        for _ in range(PROJECTION_ROUNDS):
            x = self.quantizer.project(x, bounds).clamp(-1.0, 1.0)
        return x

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
            return self._direct(tokens, self.fixed_read(indices, keep))
        if x0 is None:
            x0 = tokens.new_zeros(indices.shape[0], self.config.horizon, self.config.action_dim)
        if self.config.decoder.prediction == "data":  # v = (x1_hat - x_t) / (1 - t); t < 1 on the grid
            def velocity(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
                read = self.fixed_read(indices, keep, self.anchor(x, t, x0))
                kw = {} if read is None else {"read": read}
                return (self.decoder(x, t, tokens, **kw) - x) / (1 - t).reshape(-1, 1, 1)

            return flow.euler(velocity, x0, num_steps)
        return flow.euler(lambda x, t: self.decoder(x, t, tokens), x0, num_steps)

    def _decode_lean(self, tables: LeanTables, indices: torch.Tensor, num_steps: int,
                     x0: torch.Tensor | None, keep: torch.Tensor | None) -> torch.Tensor:
        return decode_lean(self, tables, indices, num_steps, x0, keep)

    def _direct(self, tokens: torch.Tensor, read=None) -> torch.Tensor:
        b = tokens.shape[0]
        zeros = tokens.new_zeros(b, self.config.horizon, self.config.action_dim)
        kw = {} if read is None else {"read": read}
        return self.decoder(zeros, tokens.new_zeros(b), tokens, **kw)  # (B, H, D)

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
            v, target = self._direct(vq.quantized, self.fixed_read(vq.indices)), x1
        else:
            t = self.sample_t(x1.shape[0], x1.device)  # (B,)
            x0 = torch.randn_like(x1)
            n_start = int(round(cfg.zero_start_fraction * x1.shape[0]))
            if n_start:  # the last rows: one-step decoding's start, t = 0 and x_0 = 0 (LossConfig)
                t[-n_start:] = 0.0
                x0[-n_start:] = 0.0
            x_t = flow.interpolate(x0, x1, t)
            read = self.fixed_read(vq.indices, estimate=x1)  # the anchor of x_t is x1 itself here
            kw = {} if read is None else {"read": read}
            if self.config.decoder.prediction == "data":  # x-prediction: the loss is on x1_hat
                v, target = self.decoder(x_t, t, vq.quantized, **kw), x1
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
