"""CATok and its Table-3 ablations behind the common tokenizer interface.

``catok``   the method (conditional annealing), ``catok-b`` without conditional annealing,
``catok-c`` VQ-VAE with the same MMDiT decoder trained with random token masking,
``catok-d`` VQ-VAE with the same MMDiT decoder (``catok.presets.ablation_config``).

``fit`` runs the package's one training loop on the given chunks in memory
(``catok.train.train_on_chunks``); the normalizer is fitted once on all their rows, as for the
baselines. No validation split is taken inside, and ``val_chunks`` never steer training (they are
often a benchmark's test chunks): they only give a held-out MSE in ``fit_info``. A folder written
by ``save_pretrained`` is a plain ``CATokTokenizer`` folder.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..config import CATokConfig, TrainConfig
from ..presets import ablation_config, get_preset
from ..tokenizer import CATokTokenizer
from ..validation import ArrayLike
from .protocol import (
    ActionTokenizer,
    DecodeOutput,
    check_mode,
    check_num_steps,
    check_prefix_length,
    read_config,
)

logger = logging.getLogger(__name__)

VARIANTS = {"catok": "a", "catok-b": "b", "catok-c": "c", "catok-d": "d"}
# Fraction of the budget left after setup that the time-based schedule gets (saving takes the rest).
_BUDGET_SAFETY = 0.95
_UNBOUNDED_STEPS = 10**9  # step cap when only a time budget bounds the run


def variant_of(config: CATokConfig) -> str:
    """The registry name of a CATok config, read off its decoder settings."""
    dec = config.decoder
    if dec.objective == "direct":
        return "catok-c" if dec.random_token_mask_prob > 0 else "catok-d"
    return "catok" if dec.conditional_annealing else "catok-b"


class CATokAdapter(ActionTokenizer):
    """A CATok variant as an ``ActionTokenizer``.

    Args:
        horizon, action_dim: H and D (they override those of ``model_config``).
        variant: ``"catok"``, ``"catok-b"``, ``"catok-c"`` or ``"catok-d"``.
        model_config: base architecture (default: the ``small`` preset's); the variant is applied
            to it with ``ablation_config``.
        train_config: run settings (default: the ``small`` preset's). ``fit`` overrides ``stride``
            (H), ``val_fraction`` (0), ``seed`` and, when given, ``steps``.
        mask_prob: random token masking probability of variant C.
    """

    fixed_length = True
    supports_prefix = True

    def __init__(self, horizon: int, action_dim: int, variant: str = "catok",
                 model_config: CATokConfig | None = None, train_config: TrainConfig | None = None,
                 mask_prob: float = 0.5) -> None:
        if variant not in VARIANTS:
            raise ValueError(f"unknown CATok variant {variant!r}; expected one of {list(VARIANTS)}")
        preset = get_preset("small")
        base = (model_config or preset.model).replace(horizon=int(horizon), action_dim=int(action_dim))
        self._setup(ablation_config(base, VARIANTS[variant], mask_prob), train_config or preset.train)

    def _setup(self, config: CATokConfig, train_config: TrainConfig,
               tokenizer: CATokTokenizer | None = None) -> None:
        self.model_config, self.train_config = config, train_config
        self.name = variant_of(config)
        self.horizon, self.action_dim = config.horizon, config.action_dim
        self.tokenizer = tokenizer
        self.normalizer = tokenizer.normalizer if tokenizer is not None else None
        self.fit_info: dict[str, Any] = {}
        # Encode-time search (``catok.search``): 0 for the VQ's nearest codes, M >= 2 candidates.
        self.encode_search, self.encode_sweeps = 0, 1

    @classmethod
    def from_tokenizer(cls, tokenizer: CATokTokenizer,
                       train_config: TrainConfig | None = None) -> CATokAdapter:
        """Wrap an existing (trained) ``CATokTokenizer``; the variant is read off its config."""
        self = cls.__new__(cls)
        self._setup(tokenizer.config, train_config or get_preset("small").train, tokenizer)
        return self

    @property
    def vocab_size(self) -> int:
        return self.model_config.vocab_size

    @property
    def num_tokens(self) -> int:
        return self.model_config.num_tokens

    def _require_tokenizer(self) -> CATokTokenizer:
        self._require_fitted()
        assert self.tokenizer is not None
        return self.tokenizer

    # ---- fit -----------------------------------------------------------------------------------
    def fit(self, train_chunks: np.ndarray, *, val_chunks: np.ndarray | None = None,
            budget_seconds: float | None = None, steps: int | None = None, seed: int = 0,
            progress: bool = False) -> CATokAdapter:
        """Train with ``catok.train.train`` for ``steps`` or as many as fit in ``budget_seconds``.

        With a budget, the warm-up + cosine schedule is laid over wall-clock seconds
        (``TrainConfig.schedule_seconds``) and training stops when the time is up (or at ``steps``,
        whichever comes first), so the schedule ends with the budget whatever the machine's load.
        """
        from ..train import train_on_chunks

        start = time.perf_counter()
        self._fit_normalizer(train_chunks)  # checks the chunks too
        n, h, d = np.asarray(train_chunks).shape  # (N, H, D)
        cfg = self.train_config.replace(val_fraction=0.0, seed=seed)
        total = int(steps) if steps is not None else cfg.steps
        if steps is not None and total <= 0:
            raise ValueError(f"steps must be positive, got {steps!r}")
        if budget_seconds is not None:
            if not budget_seconds > 0:
                raise ValueError(f"budget_seconds must be positive, got {budget_seconds!r}")
            left = budget_seconds - (time.perf_counter() - start)
            cfg = cfg.replace(schedule_seconds=max(_BUDGET_SAFETY * left, 1e-3))
            total = total if steps is not None else _UNBOUNDED_STEPS
            warmup = cfg.warmup_steps
        else:
            warmup = min(cfg.warmup_steps, total // 5)
        cfg = cfg.replace(steps=total, warmup_steps=warmup, save_every=total,
                          eval_every=min(cfg.eval_every, total), log_every=min(cfg.log_every, total))
        result = train_on_chunks(train_chunks, self.model_config, cfg, normalizer=self.normalizer,
                                 progress=progress)
        self.tokenizer = result.tokenizer
        self.normalizer = result.tokenizer.normalizer
        last = result.history[-1] if result.history else {}
        self.fit_info = {"steps": result.steps, "seconds": time.perf_counter() - start,
                         "train_loss": last.get("loss", float("nan"))}
        if val_chunks is not None:
            pred = self._normalized_chunks(self.decode(self.encode(val_chunks)))[0]
            self.fit_info["val_mse"] = float(((pred - self._normalized_chunks(val_chunks)[0]) ** 2).mean())
        logger.info("%s: %s", self.name, self.fit_info)
        return self

    # ---- encode / decode -----------------------------------------------------------------------
    def encode(self, chunks: ArrayLike) -> np.ndarray:
        tok = self._require_tokenizer()
        x, batched = self._normalized_chunks(chunks)
        x = torch.from_numpy(x)
        if self.encode_search:
            ids = tok.search_normalized(x, self.encode_search, self.encode_sweeps).numpy()
        else:
            ids = tok.encode_normalized(x).numpy()
        return ids if batched else ids[0]

    def decode_with_validity(self, tokens: ArrayLike, *, mode: str = "strict",
                             num_steps: int = 1) -> DecodeOutput:
        check_mode(mode)
        check_num_steps(num_steps)
        tok = self._require_tokenizer()
        ids, batched = self._fixed_tokens(tokens)
        x = self._raw(tok.decode_normalized(ids, num_steps))
        return self._finish(x, np.ones(x.shape[0], bool), batched)

    @torch.inference_mode()
    def decode_with_zeroed_tail(self, ids: torch.Tensor, k: int, num_steps: int = 1) -> torch.Tensor:
        """(B, K) ids -> normalized (B, H, D), with the token embeddings at positions >= k set to zeros.

        CATok has no mask token: a masked slot is an exact-zero embedding (``flow.apply_token_mask``,
        the value conditional annealing and ablation C train with), so the dropped tail is zeroed
        the same way (``CATokModel.decode(keep=...)``) before the decoder adds its slot positions.
        Annealing masks the *leading* floor(tK) tokens, so a zeroed tail at t=0 is not a pattern
        the flow decoders (catok, catok-b) saw in training; ablation C's random masking covers it.
        """
        tok = self._require_tokenizer()
        model = tok.model.eval()
        ids = ids.to(next(model.parameters()).device)
        keep = torch.arange(self.num_tokens, device=ids.device)[None].expand(ids.shape[0], -1) < k  # (B, K)
        return tok.normalizer.snap(model.decode(ids, num_steps, keep=keep).cpu())  # as decode_normalized

    def prefix_decode(self, tokens: ArrayLike, k: int, *, num_steps: int = 1) -> np.ndarray:
        """Decode from the first k tokens, the rest zeroed (see ``decode_with_zeroed_tail``)."""
        k = check_prefix_length(k, self.num_tokens)
        check_num_steps(num_steps)
        ids, batched = self._fixed_tokens(tokens)
        x = self._raw(torch.cat([self.decode_with_zeroed_tail(p, k, num_steps) for p in ids.split(4096)]))
        return x if batched else x[0]

    # ---- persistence ---------------------------------------------------------------------------
    def save_pretrained(self, path: str | Path) -> Path:
        return self._require_tokenizer().save_pretrained(path)

    @classmethod
    def from_pretrained(cls, path: str | Path) -> CATokAdapter:
        cfg = read_config(path)
        if cfg.get("model_type", "catok") != "catok":
            raise ValueError(
                f"{Path(path)} is not a CATok tokenizer folder (model_type={cfg.get('model_type')!r})"
            )
        return cls.from_tokenizer(CATokTokenizer.from_pretrained(path))
