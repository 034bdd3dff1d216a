"""The MMDiT joint-attention block shared by the encoder and the decoder.

Two explicit streams, x (actions) and c (queries / token embeddings): each has its own norms, QKV,
output projection and MLP; one attention runs over the concatenation [x; c] and is split back by
length. With ``conditioned=True`` both streams are modulated by a timestep embedding (adaLN-Zero,
as in DiT/SD3); otherwise the block is a plain pre-norm transformer block per stream.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """x (B, N, W), shift/scale (B, W)."""
    return x * (1 + scale[:, None]) + shift[:, None]


def joint_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """softmax(q k^T / sqrt(d)) v over (B, heads, N, d).

    On a GPU this is ``F.scaled_dot_product_attention`` (its fused kernels). On a CPU, with the
    few dozen tokens a chunk has, PyTorch's fused CPU kernel costs more than the three plain ops
    (a training step of ``small`` takes 0.88x the time without it,
    benchmarks/results/step_time_attention.md), so the same product is written out; both give the
    same values and gradients up to float rounding (``tests/test_numeric.py``).
    """
    if q.is_cuda:
        return F.scaled_dot_product_attention(q, k, v)
    weights = torch.matmul(q, k.transpose(-2, -1)).mul_(q.shape[-1] ** -0.5).softmax(dim=-1)
    return torch.matmul(weights, v)


_GELU_2C = 2 * math.sqrt(2 / math.pi)


def gelu_tanh_(x: torch.Tensor) -> torch.Tensor:
    """``F.gelu(x, approximate="tanh")`` for inference, computing in the storage of x (no autograd):
    0.5 x (1 + tanh u) = x sigmoid(2u) with u = sqrt(2/pi) (x + 0.044715 x^3). The same function up to
    float rounding (tests/test_lean_decode.py); on a CPU PyTorch's tanh is several times slower than
    its sigmoid, and GELU was the largest op of a lean decode (benchmarks/results/decode_bound.md)."""
    u = x * x
    return u.mul_(0.044715).add_(1.0).mul_(x).mul_(_GELU_2C).sigmoid_().mul_(x)


class Mlp(nn.Sequential):
    def __init__(self, width: int, mlp_ratio: float) -> None:
        hidden = int(width * mlp_ratio)
        super().__init__(nn.Linear(width, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, width))


class StreamParams(nn.Module):
    """Everything one stream owns inside a joint block."""

    def __init__(
        self, width: int, num_heads: int, mlp_ratio: float, conditioned: bool, pre_only: bool
    ) -> None:
        super().__init__()
        affine = not conditioned
        self.pre_only = pre_only
        self.norm1 = nn.LayerNorm(width, elementwise_affine=affine, eps=1e-6)
        self.qkv = nn.Linear(width, 3 * width)
        # RMS norm of queries and keys per head (SD3) keeps joint attention logits bounded.
        self.q_norm = nn.RMSNorm(width // num_heads, eps=1e-6)
        self.k_norm = nn.RMSNorm(width // num_heads, eps=1e-6)
        if not pre_only:  # a stream whose output is discarded only supplies keys/values
            self.proj = nn.Linear(width, width)
            self.norm2 = nn.LayerNorm(width, elementwise_affine=affine, eps=1e-6)
            self.mlp = Mlp(width, mlp_ratio)
        self.modulation: nn.Linear | None = None
        if conditioned:
            self.modulation = nn.Linear(width, (2 if pre_only else 6) * width)
            nn.init.zeros_(self.modulation.weight)
            nn.init.zeros_(self.modulation.bias)


class JointBlock(nn.Module):
    """MMDiT block: returns (x, c) in the order they were given.

    ``discard`` names a stream whose output the model never reads (the action stream in the
    encoder's last block, the token stream in the decoder's last block, like SD3's
    ``context_pre_only``): that stream only supplies keys and values and is returned unchanged.
    """

    def __init__(
        self,
        width: int,
        num_heads: int,
        mlp_ratio: float = 4.0,
        conditioned: bool = False,
        discard: str | None = None,
    ) -> None:
        super().__init__()
        assert discard in (None, "x", "c")
        self.num_heads = num_heads
        self.x_stream = StreamParams(width, num_heads, mlp_ratio, conditioned, pre_only=discard == "x")
        self.c_stream = StreamParams(width, num_heads, mlp_ratio, conditioned, pre_only=discard == "c")

    def _pre_attention(self, s: StreamParams, h: torch.Tensor, mod: list[torch.Tensor] | None):
        y = s.norm1(h)
        if mod is not None:
            y = modulate(y, mod[0], mod[1])
        q, k, v = rearrange(s.qkv(y), "b n (three h d) -> three b h n d", three=3, h=self.num_heads)
        return s.q_norm(q), s.k_norm(k), v

    def _post_attention(
        self, s: StreamParams, h: torch.Tensor, attn: torch.Tensor, mod: list[torch.Tensor] | None
    ):
        if s.pre_only:
            return h
        out = s.proj(rearrange(attn, "b h n d -> b n (h d)"))
        if mod is None:
            h = h + out
            return h + s.mlp(s.norm2(h))
        h = h + mod[2][:, None] * out
        return h + mod[5][:, None] * s.mlp(modulate(s.norm2(h), mod[3], mod[4]))

    def forward(self, x: torch.Tensor, c: torch.Tensor, temb: torch.Tensor | None = None):
        """x (B, Nx, W), c (B, Nc, W), temb (B, W) or None -> (x, c) with the same shapes."""
        x_mod = c_mod = None
        if self.x_stream.modulation is not None:
            assert temb is not None, "a conditioned block needs a timestep embedding"
            x_mod = list(
                self.x_stream.modulation(F.silu(temb)).chunk(2 if self.x_stream.pre_only else 6, dim=-1)
            )
            c_mod = list(
                self.c_stream.modulation(F.silu(temb)).chunk(2 if self.c_stream.pre_only else 6, dim=-1)
            )
        return self.modulated(x, c, x_mod, c_mod)

    def modulated(self, x: torch.Tensor, c: torch.Tensor, x_mod, c_mod):
        """The block with its adaLN modulations given (None: unconditioned):
        x (B, Nx, W), c (B, Nc, W) -> (x, c)."""
        xq, xk, xv = self._pre_attention(self.x_stream, x, x_mod)
        cq, ck, cv = self._pre_attention(self.c_stream, c, c_mod)
        attn = joint_attention(
            torch.cat([xq, cq], dim=2), torch.cat([xk, ck], dim=2), torch.cat([xv, cv], dim=2)
        )  # (B, heads, Nx + Nc, W / heads)
        x_attn, c_attn = attn.split([x.shape[1], c.shape[1]], dim=2)
        return (
            self._post_attention(self.x_stream, x, x_attn, x_mod),
            self._post_attention(self.c_stream, c, c_attn, c_mod),
        )

    def folded(self, x: torch.Tensor, c: torch.Tensor, xf, cf, x_qkv=None):
        """``modulated`` with each stream's adaLN modulation, shared by the whole batch, folded into
        its linear layers (``decoder.FoldedStream`` xf, cf: lean decoding at a fixed time), and
        optionally the x stream's queries/keys/values (1, heads, Nx, W / heads) precomputed:
        x (B or 1, Nx, W), c (B, Nc, W) -> (x, c). Equal to ``modulated`` up to float rounding; a
        discarded stream's queries are not computed."""
        if x_qkv is None:
            xq, xk, xv = self._folded_pre(self.x_stream, x, xf)
        else:
            xq, xk, xv = (a.expand(c.shape[0], -1, -1, -1) for a in x_qkv)
        cq, ck, cv = self._folded_pre(self.c_stream, c, cf)
        k, v = torch.cat([xk, ck], dim=2), torch.cat([xv, cv], dim=2)
        if self.c_stream.pre_only:
            return self._folded_post(self.x_stream, x, joint_attention(xq, k, v), xf), c
        if self.x_stream.pre_only:
            return x, self._folded_post(self.c_stream, c, joint_attention(cq, k, v), cf)
        x_attn, c_attn = joint_attention(torch.cat([xq, cq], dim=2), k, v).split([x.shape[1], c.shape[1]], dim=2)
        return (self._folded_post(self.x_stream, x, x_attn, xf),
                self._folded_post(self.c_stream, c, c_attn, cf))

    def _folded_pre(self, s: StreamParams, h: torch.Tensor, f):
        y = F.linear(s.norm1(h), *f.qkv)
        if s.pre_only:  # keys and values only
            k, v = rearrange(y, "b n (two h d) -> two b h n d", two=2, h=self.num_heads)
            return None, s.k_norm(k), v
        q, k, v = rearrange(y, "b n (three h d) -> three b h n d", three=3, h=self.num_heads)
        return s.q_norm(q), s.k_norm(k), v

    @staticmethod
    def _folded_post(s: StreamParams, h: torch.Tensor, attn: torch.Tensor, f) -> torch.Tensor:
        h = h + F.linear(rearrange(attn, "b h n d -> b n (h d)"), *f.proj)
        return h + F.linear(gelu_tanh_(F.linear(s.norm2(h), *f.fc1)), *f.fc2)


class TimestepEmbedding(nn.Module):
    """Sinusoidal features of t in [0, 1] followed by an MLP: (B,) -> (B, W)."""

    def __init__(self, width: int, freq_dim: int = 128, max_period: float = 10_000.0) -> None:
        super().__init__()
        self.freq_dim = freq_dim
        self.max_period = max_period
        self.mlp = nn.Sequential(nn.Linear(freq_dim, width), nn.SiLU(), nn.Linear(width, width))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.freq_dim // 2
        freqs = torch.exp(-math.log(self.max_period) * torch.arange(half, device=t.device) / half)
        args = 1000.0 * t.float()[:, None] * freqs[None]  # (B, half)
        return self.mlp(torch.cat([torch.cos(args), torch.sin(args)], dim=-1))


def joint_stack(width: int, num_heads: int, mlp_ratio: float, depth: int, *, conditioned: bool,
                discard_last: str) -> nn.ModuleList:
    """``depth`` joint blocks; the last one drops the stream ``discard_last`` ("x" or "c"), whose
    output nothing reads."""
    return nn.ModuleList(
        JointBlock(width, num_heads, mlp_ratio, conditioned=conditioned,
                   discard=discard_last if i == depth - 1 else None)
        for i in range(depth)
    )
