"""Bottleneck vector quantizer with factorized codes (ViT-VQGAN) and an EMA codebook.

psi: W -> D' (linear), nearest neighbour in a C-entry codebook (Euclidean), phi: D' -> W.
Straight-through gradients; commitment loss ||psi(q) - sg(e)||^2; the codebook is not trained by
gradients but by exponential moving averages of the vectors assigned to each entry, and entries
whose EMA usage falls below a threshold are re-initialized from random projected vectors of the
current batch (van den Oord et al. 2017; Lee et al. 2022).

Written here rather than taken from vector-quantize-pytorch because the paper's dead-code rule (an
absolute EMA-usage threshold, re-initialization from the current batch, synchronized across
data-parallel ranks) is part of the method, and that library's dead-code semantics changed across
versions (a ratio of the mean count since 1.2x); ``FactorizedVQ`` is tested by hand.

``ResidualFSQ`` is the other bottleneck (``QuantizerConfig.kind = "rfsq"``): residual scalar
quantization on a fixed grid, beyond the paper.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn

from .config import QuantizerConfig


class VQOutput(NamedTuple):
    quantized: torch.Tensor  # (B, K, W) phi(e_c), straight-through w.r.t. the encoder
    indices: torch.Tensor  # (B, K) int64
    commit_loss: torch.Tensor  # scalar
    projected: torch.Tensor  # (B, K, D') psi(q)


def _distributed() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


@torch.no_grad()
def _track_usage(ema_count: torch.Tensor, indices: torch.Tensor, decay: float) -> None:
    """EMA of how often each id is used (summed over ranks), for the grid quantizers' statistics."""
    counts = torch.zeros_like(ema_count).scatter_add_(
        0, indices.flatten(), torch.ones(indices.numel(), device=indices.device)
    )
    if _distributed():
        dist.all_reduce(counts)
    ema_count.mul_(decay).add_(counts, alpha=1 - decay)


def _radix(levels: torch.Tensor) -> torch.Tensor:
    """(..., d) levels -> (..., d) mixed-radix place values, the first number the least significant."""
    return torch.cumprod(torch.cat([torch.ones_like(levels[..., :1]), levels[..., :-1]], -1), -1)


def _stage_sums(codes: torch.Tensor, stages: int, groups: int) -> torch.Tensor:
    """(B, K, X) per-token values, token s * G + g -> the running sum over each latent's stages."""
    b, k, x = codes.shape
    return codes.view(b, stages, groups, x).cumsum(dim=1).view(b, k, x)


class FactorizedVQ(nn.Module):
    """(B, K, W) -> VQOutput. Buffers: codebook (C, D'), ema_count (C,), ema_sum (C, D')."""

    def __init__(self, width: int, config: QuantizerConfig) -> None:
        super().__init__()
        self.config = config
        self.proj_in = nn.Linear(width, config.code_dim)  # psi
        self.proj_out = nn.Linear(config.code_dim, width)  # phi
        self.register_buffer("codebook", torch.randn(config.codebook_size, config.code_dim) * 0.01)
        # All counts start at zero: every entry is "dead" before the first update, so the first
        # training batch initializes the codebook from data.
        self.register_buffer("ema_count", torch.zeros(config.codebook_size))
        self.register_buffer("ema_sum", torch.zeros(config.codebook_size, config.code_dim))
        self.last_num_restarts = torch.zeros((), dtype=torch.long)

    @property
    def codebook_size(self) -> int:
        return self.config.codebook_size

    def scores(self, z: torch.Tensor) -> torch.Tensor:
        """(N, D') -> (N, C) scores whose order is the order of nearness (highest = nearest).

        argmin_j ||z - e_j||^2 = argmax_j (z . e_j - ||e_j||^2 / 2): ||z||^2 is the same for every j,
        so one matrix product of [z, 1] with [e, -||e||^2 / 2] scores all entries. On CPU the full
        distance, ``argmin`` and a broadcast bias (which ``addmm`` copies into its (N, C) output
        first) each cost several times more: together they were a fifth of a training step.
        """
        codes = torch.cat([self.codebook, self.codebook.pow(2).sum(-1, keepdim=True).mul_(-0.5)], dim=1)
        return torch.cat([z, z.new_ones(z.shape[0], 1)], dim=1) @ codes.t()  # (N, C)

    def nearest(self, z: torch.Tensor) -> torch.Tensor:
        """(N, D') -> (N,) index of the nearest codebook entry (Euclidean)."""
        return self.scores(z).max(dim=-1).indices

    def lookup(self, indices: torch.Tensor) -> torch.Tensor:
        """(B, K) int64 -> (B, K, W) phi(e_c)."""
        return self.proj_out(F.embedding(indices, self.codebook))

    def table_lookup(self, indices: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
        """``lookup`` from ``table`` = phi(codebook) (C, W), computed once: (B, K) -> (B, K, W)."""
        return F.embedding(indices, table)

    def project(self, latent: torch.Tensor) -> torch.Tensor:
        """psi: (B, K, W) -> (B, K, D'), on the unit sphere when ``l2_normalize``."""
        projected = self.proj_in(latent)
        return F.normalize(projected, dim=-1) if self.config.l2_normalize else projected

    def forward(self, latent: torch.Tensor) -> VQOutput:
        projected = self.project(latent)  # (B, K, D')
        flat = projected.reshape(-1, projected.shape[-1])  # (B*K, D')
        indices = self.nearest(flat.detach())
        if self.training:
            self.ema_update(flat.detach(), indices)
            indices = self.nearest(flat.detach())  # re-assign against the updated codebook
        codes = F.embedding(indices, self.codebook).view_as(projected)  # (B, K, D')
        commit = F.mse_loss(projected, codes.detach())
        straight = projected + (codes - projected).detach()
        return VQOutput(self.proj_out(straight), indices.view(projected.shape[:-1]), commit, projected)

    @torch.no_grad()
    def ema_update(self, flat: torch.Tensor, indices: torch.Tensor) -> None:
        """One EMA step on the assignment statistics, then dead-code re-initialization.

        counts n_j = #{i : c_i = j}, sums s_j = sum_{c_i = j} z_i (summed over ranks),
        N_j <- d N_j + (1 - d) n_j,  S_j <- d S_j + (1 - d) s_j,  e_j <- S_j / N_j (then scaled to unit
        norm when ``l2_normalize``);
        entries with N_j < threshold get e_j <- a random z of the batch, N_j <- reset, S_j <- reset e_j.
        """
        cfg = self.config
        # A scatter-add, not a dense (N, C) one-hot matrix and its product: the same sums at a
        # fraction of the cost (at N = 1024 and C = 4096 the one-hot product dominated the update).
        counts = torch.zeros(cfg.codebook_size, dtype=flat.dtype, device=flat.device).index_add_(
            0, indices, torch.ones_like(indices, dtype=flat.dtype)
        )  # (C,)
        sums = torch.zeros(cfg.codebook_size, flat.shape[1], dtype=flat.dtype, device=flat.device).index_add_(
            0, indices, flat
        )  # (C, D')
        if _distributed():
            dist.all_reduce(counts)
            dist.all_reduce(sums)
        self.ema_count.mul_(cfg.ema_decay).add_(counts, alpha=1 - cfg.ema_decay)
        self.ema_sum.mul_(cfg.ema_decay).add_(sums, alpha=1 - cfg.ema_decay)
        dead = self.ema_count < cfg.dead_code_threshold  # (C,)
        # Whole-tensor ops and a select, not boolean indexing (which finds the live rows first).
        means = self.ema_sum / self.ema_count[:, None].clamp_min(cfg.eps)  # (C, D')
        if cfg.l2_normalize:  # spherical k-means step: the mean of unit vectors, renormalized
            means = F.normalize(means, dim=-1)
        self.codebook.copy_(torch.where(dead[:, None], self.codebook, means))
        # Without a host sync: draw a candidate for every entry and keep those of the dead ones.
        self.last_num_restarts = dead.sum()
        choice = torch.randint(0, flat.shape[0], (cfg.codebook_size,), device=flat.device)
        new_codes = flat[choice].contiguous()  # (C, D')
        if _distributed():
            dist.broadcast(new_codes, src=0)
        dead_col = dead[:, None]
        self.codebook.copy_(torch.where(dead_col, new_codes, self.codebook))
        self.ema_count.copy_(torch.where(dead, torch.full_like(self.ema_count, cfg.dead_code_reset_count),
                                         self.ema_count))
        self.ema_sum.copy_(torch.where(dead_col, new_codes * cfg.dead_code_reset_count, self.ema_sum))


class ResidualFSQ(nn.Module):
    """(B, K, W) -> VQOutput by residual finite scalar quantization across the K positions
    (``QuantizerConfig.kind = "rfsq"``).

    Beyond the paper. A nearest-entry codebook covers the combinations of levels it was fitted on;
    held-out chunks that combine them anew (absolute joint targets: every chunk a new mix of
    per-joint levels) fall between its entries. A grid covers every combination, as FAST's rounded
    DCT coefficients do. Here psi reads the K query outputs together into G latents of d =
    len(levels) numbers (``rvq_groups``), each bounded by tanh to (-1, 1), and stage s of a latent
    (S = K / G stages) is one base-L digit of each number: with u = (z + 1) / 2 in [0, 1),

        j_s = floor(L^(s+1) u) mod L,

    so the S tokens of a latent give each number L^S levels. The token id is the mixed-radix number
    of its d digits (``fsq_levels`` may differ per number; |C| = prod(levels)). Token s * G + g
    (0-based) is stage s of latent g: the first G tokens are every latent's coarse digit, the last
    G its finest, so a prefix of the ids is a coarse-to-fine approximation. The decoder reads a
    token as phi of the midpoint of the cell its latent's digits so far leave, 2 (floor(L^(s+1) u)
    + 1/2) / L^(s+1) - 1, the best estimate the ids so far give; that is a sum of one value per
    stage (``codebook``, (S, C, d), fixed), so lookups are a table gather and a running sum. The
    straight-through gradient of every partial value goes to its bounded latent. No entry can die,
    there is no commitment loss, and every id sequence decodes; ``ema_count`` tracks usage only.
    """

    def __init__(self, width: int, config: QuantizerConfig, num_tokens: int) -> None:
        super().__init__()
        if num_tokens % config.rvq_groups:
            raise ValueError(f"num_tokens {num_tokens} is not divisible by rvq_groups={config.rvq_groups}")
        self.config = config
        self.num_tokens, self.groups = num_tokens, config.rvq_groups
        self.num_stages = num_tokens // config.rvq_groups
        levels = list(config.fsq_levels)
        d = len(levels)
        self.proj_in = nn.Linear(width * num_tokens, d * self.groups)  # psi over all K
        self.proj_out = nn.Linear(d, width)  # phi
        ids = torch.arange(config.codebook_size, dtype=torch.float64)[:, None]
        lv = torch.tensor(levels, dtype=torch.float64).expand(self.groups, d)  # (G, d)
        radix = _radix(lv)
        digits = (ids // radix[0]) % lv[0]  # (C, d)
        stage = torch.arange(self.num_stages, dtype=torch.float64)[:, None, None]
        # Stage 0: the cell midpoint 2 (j + 1/2) / L - 1; stage s > 0: what the finer digit adds
        # to the midpoint of the coarser cell, 2 (j + 1/2) / L^(s+1) - 1 / L^s.
        values = 2 * (digits + 0.5) / lv[0] ** (stage + 1) - torch.where(
            stage == 0, 1.0, 1.0 / lv[0] ** stage
        )  # (S, C, d)
        token_book = torch.arange(num_tokens) // self.groups  # a table per stage
        self.register_buffer("codebook", values.float(), persistent=False)  # (S, C, d)
        self.register_buffer("levels", lv.float().contiguous(), persistent=False)  # (G, d)
        self.register_buffer("radix", radix.long(), persistent=False)  # (G, d)
        self.register_buffer("token_book", token_book, persistent=False)  # (K,) token -> table
        self.register_buffer("ema_count", torch.zeros(config.codebook_size))
        self.last_num_restarts = torch.zeros((), dtype=torch.long)

    @property
    def codebook_size(self) -> int:
        return self.config.codebook_size

    def latent(self, latent: torch.Tensor) -> torch.Tensor:
        """(B, K, W) query outputs -> (B, G, d) latents bounded by tanh to (-1, 1)."""
        z = self.proj_in(latent.flatten(1)).view(latent.shape[0], self.groups, len(self.config.fsq_levels))
        return torch.tanh(z)

    @torch.no_grad()
    def digits(self, zb: torch.Tensor) -> torch.Tensor:
        """Bounded latents (B, G, d) -> ids (B, K), stage-major: token s * G + g."""
        lv = self.levels.double()
        r = ((zb.double() + 1) / 2).clamp(0.0, 1.0)
        ids = []
        for _ in range(self.num_stages):
            scaled = r * lv
            j = torch.minimum(scaled.floor(), lv - 1)
            r = (scaled - j).clamp(0.0, 1.0)
            ids.append((j.long() * self.radix).sum(-1))  # (B, G)
        return torch.cat(ids, dim=1)

    def _partial(self, codes: torch.Tensor) -> torch.Tensor:
        """(B, K, X) per-token values -> the running sum over each latent's stages, same shape."""
        return _stage_sums(codes, self.num_stages, self.groups)

    def values(self, indices: torch.Tensor) -> torch.Tensor:
        """(B, K) int64 -> (B, K, d) each token's stage value."""
        return self.codebook[self.token_book, indices]

    def lookup(self, indices: torch.Tensor) -> torch.Tensor:
        """(B, K) int64 -> (B, K, W) phi of each token's cell midpoint."""
        return self.proj_out(self._partial(self.values(indices)))

    def table_lookup(self, indices: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
        """phi is affine, so phi(sum e) = sum (phi(e) - b) + b from ``table`` = phi(codebook) (S, C, W)."""
        bias = self.proj_out.bias
        return self._partial(table[self.token_book, indices] - bias) + bias

    def project(self, latent: torch.Tensor) -> torch.Tensor:
        """(B, K, W) -> (B, K, d): the bounded latent each token's digit is taken from."""
        return self.latent(latent).repeat(1, self.num_stages, 1)

    def forward(self, latent: torch.Tensor) -> VQOutput:
        zb = self.latent(latent)  # (B, G, d)
        indices = self.digits(zb.detach())
        if self.training:
            _track_usage(self.ema_count, indices, self.config.ema_decay)
        partial = self._partial(self.values(indices))  # (B, K, d)
        target = zb.repeat(1, self.num_stages, 1)  # token s * G + g reads latent g
        straight = target + (partial - target).detach()
        return VQOutput(self.proj_out(straight), indices, latent.new_zeros(()), target)


def make_quantizer(width: int, config: QuantizerConfig, num_tokens: int) -> nn.Module:
    """The learned bottleneck ``config.kind`` names: ``FactorizedVQ`` ("vq") or ``ResidualFSQ``
    ("rfsq"; it reads all ``num_tokens`` query outputs together). The linear code ("linear") is
    ``catok.lincode.LinearCode``, built from its fitted state."""
    if config.kind == "rfsq":
        return ResidualFSQ(width, config, num_tokens)
    if config.kind != "vq":
        raise ValueError(f"make_quantizer builds the learned bottlenecks 'vq', 'rfsq'; got {config.kind!r}")
    return FactorizedVQ(width, config)
