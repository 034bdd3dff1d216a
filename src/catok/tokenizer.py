"""CATokTokenizer: the public API. Raw action chunks <-> K discrete tokens.

A tokenizer folder holds ``config.json`` (architecture), ``model.safetensors`` (weights and the EMA
codebook buffers) and ``normalizer.json`` (per-dim q01/q99 fitted on the training data).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from ._io import atomic_write_dir, require_files
from .config import CATokConfig
from .model import CATokModel
from .normalize import QuantileNormalizer
from .validation import ArrayLike, check_actions, check_tokens

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
NORMALIZER_NAME = "normalizer.json"


class CATokTokenizer:
    """Causal action tokenizer.

    Args:
        config: the architecture.
        normalizer: quantile normalizer fitted on training actions (raw units <-> [-1, 1]).
        model: an existing ``CATokModel`` (a fresh randomly initialised one if None).

    ``decode`` is deterministic by default: the ODE starts from x_0 = 0 (the mean of the training
    noise), so the same tokens give the same actions on every call. Pass ``seed`` to draw
    x_0 ~ N(0, I) from a seeded generator instead.

    Decoding takes the model's lean path by default (``CATokModel``: the code projections and the
    decoder's per-time constants are computed once and reused while the weights stay the same);
    ``decode(..., lean=False)`` or ``tokenizer.model.lean_decode = False`` runs the plain one.
    """

    def __init__(self, config: CATokConfig, normalizer: QuantileNormalizer, model: CATokModel | None = None):
        if normalizer.action_dim != config.action_dim:
            raise ValueError(
                f"normalizer has {normalizer.action_dim} dims but the config has "
                f"action_dim={config.action_dim}"
            )
        self.config = config
        self.normalizer = normalizer
        self.model = (model or CATokModel(config)).eval()
        self.batch_size = 4096  # chunks per forward pass inside encode/decode

    # ---- properties other code relies on -------------------------------------------------------
    @property
    def vocab_size(self) -> int:
        return self.config.vocab_size

    @property
    def num_tokens(self) -> int:
        return self.config.num_tokens

    @property
    def horizon(self) -> int:
        return self.config.horizon

    @property
    def action_dim(self) -> int:
        return self.config.action_dim

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    def to(self, device: str | torch.device) -> CATokTokenizer:
        self.model.to(device)
        return self

    # ---- encode / decode -----------------------------------------------------------------------
    @torch.inference_mode()
    def encode_normalized(self, x: torch.Tensor) -> torch.Tensor:
        """Normalized chunks (B, H, D) float tensor -> (B, K) int64, no checks."""
        self.model.eval()
        out = [self.model.encode(part.to(self.device)) for part in x.split(self.batch_size)]
        return torch.cat(out).cpu()

    @torch.inference_mode()
    def decode_normalized(
        self, ids: torch.Tensor, num_steps: int = 1, seed: int | None = None, *, lean: bool | None = None
    ) -> torch.Tensor:
        """(B, K) int64 -> normalized chunks (B, H, D), no checks (``lean``: see ``decode``).

        Discrete dims of the normalizer (a gripper's open/closed commands) are snapped to their
        nearest recorded value (``QuantileNormalizer.snap``)."""
        lean = self.model.lean_decode if lean is None else lean
        if not lean or self.model.training or self.model.decoder.training:
            self.model.eval()  # the lean path skips this walk over every submodule when it is not needed
        gen = torch.Generator().manual_seed(seed) if seed is not None else None
        out = []
        for part in ids.split(self.batch_size):
            x0 = None
            if gen is not None:
                x0 = torch.randn(part.shape[0], self.horizon, self.action_dim, generator=gen).to(self.device)
            out.append(self.model.decode(part.to(self.device), num_steps, x0, lean=lean).cpu())
        return self.normalizer.snap(out[0] if len(out) == 1 else torch.cat(out))

    @torch.inference_mode()
    def search_normalized(self, x: torch.Tensor, candidates: int = 4, sweeps: int = 1) -> torch.Tensor:
        """Normalized chunks (B, H, D) -> (B, K) int64 by encode-time search (``catok.search``)."""
        from .search import search_ids

        self.model.eval()
        # each trial decodes ``candidates`` copies of a part
        step = max(1, self.batch_size // candidates)
        out = [search_ids(self.model, part.to(self.device), candidates, sweeps) for part in x.split(step)]
        return torch.cat(out).cpu()

    def encode(self, actions: ArrayLike, *, search: int = 0, sweeps: int = 1) -> ArrayLike:
        """Raw action chunks [B, H, D] or [H, D] (numpy or torch) -> int64 tokens [B, K] or [K].

        Args:
            search: 0 (the default) for the VQ's nearest codes; M >= 2 for encode-time search
                (``catok.search``): each token position tries its M nearest codes and keeps the one
                whose 1-step decoding is closest to the chunk (about K * M * sweeps decodes per chunk).
            sweeps: passes of that search over the K positions.
        """
        from .search import check_search

        check_search(search)
        x, was_numpy, batched = check_actions(actions, self.horizon, self.action_dim)
        x = self.normalizer.normalize(x)
        ids = self.search_normalized(x, search, sweeps) if search else self.encode_normalized(x)
        ids = ids if batched else ids[0]
        return ids.numpy() if was_numpy else ids

    def decode(
        self, tokens: ArrayLike, num_steps: int = 1, seed: int | None = None, *, lean: bool | None = None
    ) -> ArrayLike:
        """Tokens [B, K] or [K] -> raw action chunks [B, H, D] or [H, D], same array type as given.

        Args:
            tokens: integer ids in [0, vocab_size).
            num_steps: Euler steps of the flow ODE; 1 is the single-step decoding used inside a VLA.
            seed: None for the deterministic x_0 = 0; an int draws x_0 ~ N(0, I) from that seed.
            lean: the lean decode path (True) or the plain one (False); None: the model's
                ``lean_decode`` (True unless changed). Both give the same actions up to float rounding.
        """
        if not isinstance(num_steps, int) or isinstance(num_steps, bool) or num_steps < 1:
            raise ValueError(f"num_steps must be a positive int, got {num_steps!r}")
        ids, was_numpy, batched = check_tokens(tokens, self.num_tokens, self.vocab_size)
        x = self.normalizer.unnormalize(self.decode_normalized(ids, num_steps, seed, lean=lean))
        x = x if batched else x[0]
        return x.numpy() if was_numpy else x

    # ---- persistence ---------------------------------------------------------------------------
    def save_pretrained(self, path: str | Path) -> Path:
        """Write the tokenizer folder atomically (a crash never leaves a half-written one)."""

        def write(tmp: Path) -> None:
            (tmp / CONFIG_NAME).write_text(json.dumps(self.config.to_dict(), indent=2) + "\n")
            state = {k: v.detach().cpu().contiguous() for k, v in self.model.state_dict().items()}
            save_file(state, str(tmp / WEIGHTS_NAME), metadata={"format": "pt", "library": "catok"})
            self.normalizer.save(tmp / NORMALIZER_NAME)
            self.model.save_fitted(tmp)  # the linear code's fitted state, beside the normalizer

        return atomic_write_dir(path, write)

    @classmethod
    def from_pretrained(cls, path: str | Path, device: str | torch.device = "cpu") -> CATokTokenizer:
        """Load a tokenizer folder, or a tokenizer shipped with the package by name (``catok.pretrained``).

        An existing folder wins over a shipped name; anything else raises FileNotFoundError with
        the nearest shipped name.
        """
        from .pretrained import resolve

        path = resolve(path)
        require_files(path, (CONFIG_NAME, WEIGHTS_NAME, NORMALIZER_NAME))
        try:
            config = CATokConfig.from_dict(json.loads((path / CONFIG_NAME).read_text()))
        except (json.JSONDecodeError, TypeError) as e:
            raise ValueError(f"{path / CONFIG_NAME} is not a valid CATok config: {e}") from e
        try:
            normalizer = QuantileNormalizer.load(path / NORMALIZER_NAME)
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise ValueError(f"{path / NORMALIZER_NAME} is not a valid normalizer file: {e}") from e
        try:
            state = load_file(str(path / WEIGHTS_NAME))
        except (SafetensorError, OSError, RuntimeError) as e:
            raise ValueError(f"{path / WEIGHTS_NAME} is corrupted or not a safetensors file: {e}") from e
        model = CATokModel.for_folder(config, path)  # with the linear code's fitted state, if any
        try:
            model.load_state_dict(state, strict=True)
        except RuntimeError as e:
            raise ValueError(f"{path / WEIGHTS_NAME} does not match {path / CONFIG_NAME}: {e}") from e
        return cls(config, normalizer, model.to(device))

    def __repr__(self) -> str:
        n = sum(p.numel() for p in self.model.parameters())
        return (
            f"CATokTokenizer(horizon={self.horizon}, action_dim={self.action_dim}, "
            f"num_tokens={self.num_tokens}, vocab_size={self.vocab_size}, params={n / 1e6:.2f}M)"
        )


def to_numpy(x: ArrayLike) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
