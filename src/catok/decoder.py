"""Flow-matching decoder: an MMDiT velocity network v(x_t, t, Q~_t) with adaLN timestep conditioning.

The action stream is x_t (one token per timestep); the context stream is the K token embeddings
after conditional annealing (``flow.annealing_mask``): at time t the first floor(t K) are zeros.
With ``DecoderConfig.linear_read`` a linear map of that masked stream is added to the output.

Decoding evaluates the network at a few fixed times (the Euler grid), so everything that depends on
t alone -- the annealing mask, the timestep embedding and every adaLN modulation -- can be computed
once per time (``step_constants``), and with x_0 = 0 so can the first block's action-stream
queries, keys and values (``zero_start``). Because one time serves the whole batch, each adaLN
shift/scale/gate is folded into the linear layer next to it (``FoldedStream``), so a step is a plain
pre-norm transformer pass; ``forward_step`` is ``forward`` reusing all of this, in eval mode, equal
up to float rounding. ``CATokModel`` keeps these per weight version.

Axes: B batch, H horizon, D action dims, K tokens, W width.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from . import flow
from .config import CATokConfig
from .mmdit import TimestepEmbedding, joint_stack, modulate

# A fixed read of the tokens: active tokens (B or 1, K) bool, or None when all are -> (B, H, D).
ReadFn = Callable[[torch.Tensor | None], torch.Tensor]


Affine = tuple[torch.Tensor, torch.Tensor]  # a linear layer's (weight, bias)


class FoldedStream(NamedTuple):
    """One stream of one block at a fixed time, with its adaLN modulation folded into its linear
    layers: shift/scale after a norm into the layer that reads the norm, a gate into the layer whose
    output it gates. ``qkv`` of a stream whose output is discarded holds only the key/value rows."""

    qkv: Affine
    proj: Affine | None
    fc1: Affine | None
    fc2: Affine | None


class StepConstants(NamedTuple):
    """What an evaluation at one time t computes from t alone (eval mode)."""

    t: torch.Tensor  # (1,)
    active: torch.Tensor | None  # (1, K) bool; None when every token is active
    folded: tuple  # per block: (x-stream, c-stream) FoldedStream, the adaLN modulations folded in
    out: Affine  # the output layer with the final shift/scale folded in


def _fold_in(layer: nn.Linear, shift: torch.Tensor, scale: torch.Tensor, rows: slice = slice(None)) -> Affine:
    """layer(y * (1 + scale) + shift) = y W'^T + b' for shift, scale (1, W)."""
    w, b = layer.weight[rows], layer.bias[rows]
    return w * (1 + scale), b + w @ shift[0]


def _fold_out(layer: nn.Linear, gate: torch.Tensor) -> Affine:
    """gate * layer(y) = y W'^T + b' for gate (1, W)."""
    return layer.weight * gate[0, :, None], layer.bias * gate[0]


def _fold_stream(stream, mod: list[torch.Tensor], width: int) -> FoldedStream:
    if stream.pre_only:  # only keys and values are read
        return FoldedStream(_fold_in(stream.qkv, mod[0], mod[1], slice(width, None)), None, None, None)
    mlp = stream.mlp
    return FoldedStream(
        _fold_in(stream.qkv, mod[0], mod[1]),
        _fold_out(stream.proj, mod[2]),
        _fold_in(mlp[0], mod[3], mod[4]),
        _fold_out(mlp[2], mod[5]),
    )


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
        # the last block's conditioning-stream output is never read
        self.blocks = joint_stack(config.width, dec.num_heads, dec.mlp_ratio, dec.depth, conditioned=True,
                                  discard_last="c")
        self.final_norm = nn.LayerNorm(config.width, elementwise_affine=False, eps=1e-6)
        self.final_mod = nn.Linear(config.width, 2 * config.width)
        self.out = nn.Linear(config.width, config.action_dim)
        # The linear read of the conditioning stream (DecoderConfig.linear_read), zero at init.
        self.read = (
            nn.Linear(config.num_tokens * config.width, config.horizon * config.action_dim)
            if dec.linear_read
            else None
        )
        zeroed = (self.final_mod, self.out) + ((self.read,) if self.read is not None else ())
        for layer in zeroed:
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

    def forward(
        self, x_t: torch.Tensor, t: torch.Tensor, tokens: torch.Tensor, read: ReadFn | None = None
    ) -> torch.Tensor:
        """x_t (B, H, D), t (B,), tokens (B, K, W) = phi(e_c) -> velocity (B, H, D) (or x_1 with
        x-prediction). ``read``: a fixed read of the tokens (the linear code's), called with the
        active tokens (B, K) and added to the output."""
        active = self.active_tokens(t)  # (B, K)
        cond = flow.apply_token_mask(tokens, active) + self.token_pos  # (B, K, W)
        own = self._read(cond)
        x = self.x_in(x_t) + self.x_pos  # (B, H, W)
        temb = self.t_embed(t)  # (B, W)
        for block in self.blocks:
            x, cond = block(x, cond, temb)
        shift, scale = self.final_mod(F.silu(temb)).chunk(2, dim=-1)
        out = self.out(modulate(self.final_norm(x), shift, scale))  # (B, H, D)
        out = out if own is None else out + own
        return out if read is None else out + read(active)

    def _read(self, cond: torch.Tensor) -> torch.Tensor | None:
        """The linear read (B, H, D) of the masked conditioning stream cond (B, K, W), or None."""
        if self.read is None:
            return None
        return self.read(cond.flatten(1)).view(cond.shape[0], self.x_pos.shape[1], self.out.out_features)

    # ---- decoding at fixed times (eval mode) -------------------------------------------------------
    def cached_tensors(self) -> list[torch.Tensor]:
        """The tensors ``step_constants`` and ``zero_start`` read (a cache of theirs is valid while
        none of these changes): every layer folded with a modulation, as well as the modulations."""
        first = self.blocks[0].x_stream
        out = [self.x_in.bias, self.x_pos, first.q_norm.weight, first.k_norm.weight]
        out += [*self.t_embed.parameters(), *self.final_mod.parameters(), *self.out.parameters()]
        for block in self.blocks:
            for stream in (block.x_stream, block.c_stream):
                layers = [stream.modulation, stream.qkv]
                if not stream.pre_only:
                    layers += [stream.proj, stream.mlp[0], stream.mlp[2]]
                out += [p for layer in layers if layer is not None for p in layer.parameters()]
        return [p for p in out if p is not None]

    def step_constants(self, t: torch.Tensor) -> StepConstants:
        """Everything ``forward`` computes from the time t (1,) alone: the annealing mask, and the
        timestep embedding's adaLN modulations of every block and of the final layer, folded into
        the linear layers they modulate."""
        assert not self.training, "step constants are for decoding (eval mode)"
        active = self.active_tokens(t)  # (1, K)
        temb = F.silu(self.t_embed(t))  # (1, W)
        mods = []
        for block in self.blocks:
            pair = []
            for stream in (block.x_stream, block.c_stream):
                n = 2 if stream.pre_only else 6
                pair.append(None if stream.modulation is None else list(stream.modulation(temb).chunk(n, -1)))
            mods.append(tuple(pair))
        shift, scale = self.final_mod(temb).chunk(2, dim=-1)
        width = self.x_pos.shape[-1]
        folded = tuple(
            tuple(_fold_stream(s, m, width) for s, m in zip((block.x_stream, block.c_stream), pair))
            for block, pair in zip(self.blocks, mods)
        )
        return StepConstants(t, None if bool(active.all()) else active, folded, _fold_in(self.out, shift, scale))

    def zero_start(self, step: StepConstants) -> tuple[torch.Tensor, tuple]:
        """The embedded input x_in(0) + x_pos (1, H, W) and the first block's action-stream
        queries, keys and values for x_t = 0 at the time of ``step``."""
        x = self.x_in.bias + self.x_pos  # (1, H, W); x_in(0) is its bias, exactly
        first = self.blocks[0]
        return x, first._folded_pre(first.x_stream, x, step.folded[0][0])

    def forward_step(
        self,
        x_t: torch.Tensor | None,
        step: StepConstants,
        context: torch.Tensor,
        start: tuple[torch.Tensor, tuple] | None = None,
        read: ReadFn | None = None,
    ) -> torch.Tensor:
        """``forward`` at the time of ``step``: x_t (B, H, D) (None with ``start``, the zero input's
        ``zero_start``), context = tokens + token_pos (B, K, W) -> velocity (B, H, D); ``read`` as in
        ``forward`` (called with the step's active tokens, None when all are).

        A masked token's context is its slot embedding alone, as in ``forward``
        (``apply_token_mask`` then ``+ token_pos``)."""
        cond = context
        if step.active is not None:
            cond = torch.where(step.active[..., None], context, self.token_pos)  # (B, K, W)
        own = self._read(cond)
        if start is None:
            x, qkv = self.x_in(x_t) + self.x_pos, None  # (B, H, W)
        else:
            x, qkv = start  # (1, H, W)
        for i, block in enumerate(self.blocks):
            x, cond = block.folded(x, cond, *step.folded[i], qkv if i == 0 else None)
        out = F.linear(self.final_norm(x), *step.out)  # (B, H, D)
        out = out if own is None else out + own
        return out if read is None else out + read(step.active)
