"""OAT (Liu et al. 2026, "Ordered Action Tokenization"), re-implemented as a baseline.

Encoder: the action chunk (one linear embedding per timestep + learned positions) and K learnable
register tokens go through one transformer; actions attend to all actions, register i attends to all
actions and to registers 0..i (causal), so token i can only add to what tokens < i carry. The
register outputs are quantized by FSQ (levels [8, 5, 5, 5] -> 1000 codes, vector-quantize-pytorch,
which also projects W -> 4 -> W). Decoder: H learned positional queries self-attend and
cross-attend to the K token embeddings. Nested dropout while training: per chunk, keep a prefix of
k tokens with k drawn uniformly from {1, 2, 4, ..., K} and replace the rest by a learned mask
token; MSE in normalized space. ``prefix_decode(tokens, k)`` masks positions >= k the same way.

Written by hand (it is the baseline model itself) from torch's maintained transformer layers.
Axes: B batch, H horizon, D action dims, K tokens, W width, L = len(levels).

The paper's defaults are ``OAT_PAPER_MODEL`` / ``OAT_PAPER_TRAIN`` (H=32, K=8, width 256, encoder
depth 2, decoder depth 4, AdamW lr 5e-5, batch 256; heads and weight decay are not stated, ours).
The default ``OATConfig`` is CPU-sized (width 64, 2 + 2 layers, 4 heads, K=8) with a higher lr.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from .._io import atomic_write_dir, require_files
from ..config import OptimConfig
from ..interface import (
    CONFIG_NAME,
    NORMALIZER_NAME,
    ActionTokenizer,
    ConfigSizes,
    DecodeOutput,
    check_mode,
    check_num_steps,
    check_prefix_length,
    expect_type,
    read_config,
)
from ..normalize import QuantileNormalizer
from ..validation import ArrayLike

logger = logging.getLogger(__name__)
WEIGHTS_NAME = "model.safetensors"


@dataclass(frozen=True)
class OATConfig:
    """Architecture of an OAT tokenizer."""

    horizon: int = 20
    action_dim: int = 7
    num_tokens: int = 8
    width: int = 64
    encoder_depth: int = 2
    decoder_depth: int = 2
    num_heads: int = 4
    mlp_ratio: float = 4.0
    levels: tuple[int, ...] = (8, 5, 5, 5)

    def __post_init__(self) -> None:
        ints = ("horizon", "action_dim", "num_tokens", "width", "encoder_depth", "decoder_depth", "num_heads")
        for name in ints:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"OATConfig.{name} must be a positive int, got {value!r}")
        if self.width % self.num_heads:
            raise ValueError(f"width {self.width} is not divisible by num_heads={self.num_heads}")
        if not self.levels or any(int(v) < 2 for v in self.levels):
            raise ValueError(f"FSQ levels must be ints >= 2, got {self.levels!r}")
        object.__setattr__(self, "levels", tuple(int(v) for v in self.levels))

    @property
    def vocab_size(self) -> int:
        return math.prod(self.levels)

    @property
    def prefix_lengths(self) -> tuple[int, ...]:
        """The nested-dropout choices {1, 2, 4, ..., K} (K itself included when not a power of 2)."""
        out = [2**i for i in range(self.num_tokens.bit_length()) if 2**i <= self.num_tokens]
        return tuple(out if out[-1] == self.num_tokens else [*out, self.num_tokens])

    def replace(self, **changes: Any) -> OATConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["levels"] = list(self.levels)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> OATConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"OAT config has unknown fields {sorted(unknown)}; known: {sorted(known)}")
        return cls(**{**data, "levels": tuple(data.get("levels", (8, 5, 5, 5)))})


@dataclass(frozen=True)
class OATTrainConfig(OptimConfig):
    """Settings of an OAT training run (not saved with the tokenizer); the optimizer's are
    ``OptimConfig``'s, with OAT's warm-up."""

    warmup_steps: int = 50
    steps: int = 2000
    batch_size: int = 64

    def replace(self, **changes: Any) -> OATTrainConfig:
        return dataclasses.replace(self, **changes)


OAT_PAPER_MODEL = OATConfig(horizon=32, action_dim=7, num_tokens=8, width=256, encoder_depth=2,
                            decoder_depth=4, num_heads=8)
OAT_PAPER_TRAIN = OATTrainConfig(steps=100_000, batch_size=256, lr=5e-5, warmup_steps=1000)


def register_attention_mask(horizon: int, num_tokens: int) -> torch.Tensor:
    """(H+K, H+K) bool, True where attention is *blocked* (torch's convention).

    Rows/cols 0..H-1 are actions, H..H+K-1 registers: actions see actions only; register i sees all
    actions and registers 0..i.
    """
    n = horizon + num_tokens
    blocked = torch.zeros(n, n, dtype=torch.bool)
    blocked[:horizon, horizon:] = True  # actions never see registers
    blocked[horizon:, horizon:] = torch.triu(torch.ones(num_tokens, num_tokens, dtype=torch.bool), diagonal=1)
    return blocked


class OATModel(nn.Module):
    """Normalized chunks (B, H, D) <-> FSQ ids (B, K)."""

    def __init__(self, config: OATConfig) -> None:
        super().__init__()
        from vector_quantize_pytorch import FSQ

        self.config = config
        w, h, k = config.width, config.horizon, config.num_tokens
        ff = int(w * config.mlp_ratio)

        def layer(kind):
            return kind(w, config.num_heads, ff, dropout=0.0, activation="gelu", batch_first=True,
                        norm_first=True)

        self.action_in = nn.Linear(config.action_dim, w)
        self.action_pos = nn.Parameter(torch.randn(1, h, w) * 0.02)
        self.registers = nn.Parameter(torch.randn(1, k, w) * 0.02)
        self.encoder = nn.TransformerEncoder(layer(nn.TransformerEncoderLayer), config.encoder_depth,
                                             enable_nested_tensor=False)
        self.encoder_norm = nn.LayerNorm(w)
        self.fsq = FSQ(levels=list(config.levels), dim=w)  # W -> L, round to the grid, L -> W
        self.mask_token = nn.Parameter(torch.randn(1, 1, w) * 0.02)
        self.token_pos = nn.Parameter(torch.randn(1, k, w) * 0.02)
        self.queries = nn.Parameter(torch.randn(1, h, w) * 0.02)
        self.decoder = nn.TransformerDecoder(layer(nn.TransformerDecoderLayer), config.decoder_depth)
        self.decoder_norm = nn.LayerNorm(w)
        self.action_out = nn.Linear(w, config.action_dim)
        self.register_buffer("attn_mask", register_attention_mask(h, k), persistent=False)
        # The decoder starts as the all-zeros (= mid-range) predictor, like CATok's zero-initialised
        # output layer; with a random output layer the first steps teach the decoder to ignore the
        # tokens and the FSQ codes collapse to a handful.
        nn.init.zeros_(self.action_out.weight)
        nn.init.zeros_(self.action_out.bias)

    def latent(self, x: torch.Tensor) -> torch.Tensor:
        """(B, H, D) -> register outputs (B, K, W)."""
        a = self.action_in(x) + self.action_pos  # (B, H, W)
        seq = torch.cat([a, self.registers.expand(x.shape[0], -1, -1)], dim=1)  # (B, H+K, W)
        out = self.encoder(seq, mask=self.attn_mask)
        return self.encoder_norm(out[:, self.config.horizon:])  # (B, K, W)

    def quantize(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, H, D) -> (token embeddings (B, K, W) with straight-through gradients, ids (B, K))."""
        codes, ids = self.fsq(self.latent(x))
        return codes, ids.long()

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        return self.quantize(x)[1]

    def decode_embeddings(self, codes: torch.Tensor, keep: torch.Tensor | None = None) -> torch.Tensor:
        """codes (B, K, W), keep (B, K) bool or None (all) -> chunks (B, H, D); dropped slots = mask token."""
        if keep is not None:
            codes = torch.where(keep[..., None], codes, self.mask_token.to(codes.dtype))
        memory = codes + self.token_pos  # (B, K, W)
        q = self.queries.expand(codes.shape[0], -1, -1)  # (B, H, W)
        return self.action_out(self.decoder_norm(self.decoder(q, memory)))  # (B, H, D)

    def decode(self, ids: torch.Tensor, k: int | None = None) -> torch.Tensor:
        """ids (B, K) -> (B, H, D), from the first k tokens (all if None)."""
        codes = self.fsq.indices_to_codes(ids)  # (B, K, W)
        keep = None
        if k is not None:
            keep = torch.arange(self.config.num_tokens, device=ids.device)[None] < k
            keep = keep.expand(ids.shape[0], -1)  # (B, K)
        return self.decode_embeddings(codes, keep)

    def loss(self, x: torch.Tensor) -> torch.Tensor:
        """Nested-dropout MSE on normalized chunks (B, H, D)."""
        codes, _ = self.quantize(x)
        choices = torch.tensor(self.config.prefix_lengths, device=x.device)
        k = choices[torch.randint(len(choices), (x.shape[0],), device=x.device)]  # (B,)
        keep = torch.arange(self.config.num_tokens, device=x.device)[None] < k[:, None]  # (B, K)
        return F.mse_loss(self.decode_embeddings(codes, keep), x)


class OATTokenizer(ConfigSizes, ActionTokenizer):
    """OAT behind the common interface.

    Args:
        horizon, action_dim: H and D (they override those of ``config``).
        config: architecture (CPU-sized ``OATConfig()`` by default; see ``OAT_PAPER_MODEL``).
        train_config: optimizer settings used by ``fit``.
    """

    name = "oat"
    fixed_length = True
    supports_prefix = True

    def __init__(self, horizon: int, action_dim: int, config: OATConfig | None = None,
                 train_config: OATTrainConfig | None = None) -> None:
        self.config = (config or OATConfig()).replace(horizon=int(horizon), action_dim=int(action_dim))
        self.train_config = train_config or OATTrainConfig()
        self.horizon, self.action_dim = self.config.horizon, self.config.action_dim
        self.normalizer: QuantileNormalizer | None = None
        self.model = OATModel(self.config).eval()
        self.fit_info: dict[str, Any] = {}

    def fit(self, train_chunks: np.ndarray, *, val_chunks: np.ndarray | None = None,
            budget_seconds: float | None = None, steps: int | None = None, seed: int = 0,
            progress: bool = False) -> OATTokenizer:
        """Train from scratch for ``steps`` (default ``train_config.steps``) or until ``budget_seconds``.

        With a budget (and no ``steps``), the cosine schedule is laid over wall-clock seconds, as
        ``catok.train`` does with ``schedule_seconds``, and training stops when the time is up;
        with both, progress is the larger of the two fractions.
        """
        from ..loop import LoopConfig, run_loop

        start = time.perf_counter()  # the budget covers the whole fit, setup included
        cfg = self.train_config
        x = torch.from_numpy(self._fit_normalizer(train_chunks))  # (N, H, D) normalized
        total = int(steps) if steps is not None else cfg.steps
        if total <= 0:
            raise ValueError(f"steps must be positive, got {steps!r}")
        if budget_seconds is not None and not budget_seconds > 0:
            raise ValueError(f"budget_seconds must be positive, got {budget_seconds!r}")
        by_steps = budget_seconds is None or steps is not None
        warmup = min(cfg.warmup_steps, total // 5) if budget_seconds is None else cfg.warmup_steps
        schedule_seconds = None
        if budget_seconds is not None:
            schedule_seconds = max(budget_seconds - (time.perf_counter() - start), 1e-3)
        torch.manual_seed(seed)
        self.model = model = OATModel(self.config)
        loop_cfg = LoopConfig(
            steps=total if by_steps else 10**9,
            optim=dataclasses.replace(cfg.optim, warmup_steps=max(warmup, 1)),
            log_every=max(total // 20, 1) if by_steps else 100, save_every=10**9, seed=seed,
            schedule_seconds=schedule_seconds,
        )
        result = run_loop(
            model, [{"params": list(model.parameters()), "weight_decay": cfg.weight_decay}],
            lambda step, rng: x[torch.from_numpy(rng.integers(0, len(x), cfg.batch_size))],
            lambda m, batch: (m.loss(batch), {}), loop_cfg, None, write_model=lambda folder: None,
            progress=progress, desc="oat",
        )
        step = result.steps
        loss = result.history[-1]["loss"] if result.history else float("nan")
        model.eval()
        self.fit_info = {"steps": step, "seconds": time.perf_counter() - start, "train_loss": loss}
        if val_chunks is not None:
            pred = self._normalized_chunks(self.decode(self.encode(val_chunks)))[0]
            self.fit_info["val_mse"] = float(((pred - self._normalized_chunks(val_chunks)[0]) ** 2).mean())
        logger.info("oat: %s", self.fit_info)
        return self

    @torch.inference_mode()
    def encode(self, chunks: ArrayLike) -> np.ndarray:
        x, batched = self._normalized_chunks(chunks)
        self.model.eval()
        ids = torch.cat([self.model.encode(p) for p in torch.from_numpy(x).split(4096)]).numpy()
        return ids if batched else ids[0]

    @torch.inference_mode()
    def _decode(self, tokens: ArrayLike, k: int | None) -> tuple[np.ndarray, bool]:
        self._require_fitted()
        ids, batched = self._fixed_tokens(tokens)
        self.model.eval()
        x = torch.cat([self.model.decode(p, k) for p in ids.split(4096)])  # (B, H, D)
        return self._raw(x.numpy()), batched

    def decode_with_validity(self, tokens: ArrayLike, *, mode: str = "strict",
                             num_steps: int = 1) -> DecodeOutput:
        check_mode(mode)
        check_num_steps(num_steps)
        x, batched = self._decode(tokens, None)
        return self._finish(x, np.ones(x.shape[0], bool), batched)

    def prefix_decode(self, tokens: ArrayLike, k: int, *, num_steps: int = 1) -> np.ndarray:
        """Decode from the first k tokens; positions >= k get the learned mask token (as in training)."""
        k = check_prefix_length(k, self.num_tokens)
        check_num_steps(num_steps)
        x, batched = self._decode(tokens, k)
        return x if batched else x[0]

    def save_pretrained(self, path: str | Path) -> Path:
        norm = self._require_fitted()

        def write(tmp: Path) -> None:
            cfg = {**self._base_config(), "model": self.config.to_dict()}
            (tmp / CONFIG_NAME).write_text(json.dumps(cfg, indent=2) + "\n")
            state = {k: v.detach().cpu().contiguous() for k, v in self.model.state_dict().items()}
            save_file(state, str(tmp / WEIGHTS_NAME), metadata={"format": "pt", "library": "catok"})
            norm.save(tmp / NORMALIZER_NAME)

        return atomic_write_dir(path, write)

    @classmethod
    def from_pretrained(cls, path: str | Path) -> OATTokenizer:
        path = Path(path)
        cfg = read_config(path)
        expect_type(cfg, cls.name, path)
        require_files(path, (WEIGHTS_NAME, NORMALIZER_NAME))
        config = OATConfig.from_dict(cfg["model"])
        tok = cls(config.horizon, config.action_dim, config)
        tok.normalizer = QuantileNormalizer.load(path / NORMALIZER_NAME)
        try:
            tok.model.load_state_dict(load_file(str(path / WEIGHTS_NAME)), strict=True)
        except (SafetensorError, OSError, RuntimeError) as e:
            raise ValueError(
                f"{path / WEIGHTS_NAME} is corrupted or does not match {path / CONFIG_NAME}: {e}"
            ) from e
        tok.model.eval()
        return tok
