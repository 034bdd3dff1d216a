"""CATokTokenizer: the public API. Raw action chunks <-> K discrete tokens.

``CATokTokenizer`` is an ``ActionTokenizer`` (``catok.interface``), so CATok, its Table-3 ablations
and the baselines run through the same code. By registry name (``catok.baselines.make_tokenizer``):

``catok``   the method (conditional annealing), ``catok-b`` without conditional annealing,
``catok-c`` VQ-VAE with the same MMDiT decoder trained with random token masking,
``catok-d`` VQ-VAE with the same MMDiT decoder (``catok.presets.ablation_config``);
``CATokTokenizer.build`` makes an unfitted one and ``fit`` trains it on chunks in memory.

A tokenizer folder holds ``config.json`` (architecture), ``model.safetensors`` (weights and the EMA
codebook buffers) and ``normalizer.json`` (per-dim q01/q99 fitted on the training data).
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ._io import atomic_write_dir, require_files
from .config import CATokConfig, TrainConfig
from .interface import (
    CONFIG_NAME,
    NORMALIZER_NAME,
    WEIGHTS_NAME,
    ActionTokenizer,
    ConfigSizes,
    DecodeOutput,
    UndecodableTokensError,
    check_layout,
    check_mode,
    check_num_steps,
    check_prefix_length,
    load_weights,
    save_weights,
)
from .model import CATokModel
from .normalize import QuantileNormalizer
from .presets import ablation_config, get_preset
from .sizing import SIZING_NAME
from .validation import ArrayLike, check_actions, check_tokens

logger = logging.getLogger(__name__)

__all__ = ["CONFIG_NAME", "NORMALIZER_NAME", "VARIANTS", "WEIGHTS_NAME", "CATokTokenizer", "variant_of"]

# registry name -> the paper's Table 3 row (``ablation_config``)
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


class CATokTokenizer(ConfigSizes, ActionTokenizer):
    """Causal action tokenizer.

    Args:
        config: the architecture.
        normalizer: quantile normalizer fitted on training actions (raw units <-> [-1, 1]); None
            for an unfitted tokenizer (``build``), which ``fit`` trains.
        model: an existing ``CATokModel`` (a fresh randomly initialised one if None and a
            normalizer is given).
        train_config: the run settings ``fit`` trains with (default: the ``small`` preset's).

    ``decode`` is deterministic by default: the ODE starts from x_0 = 0 (the mean of the training
    noise), so the same tokens give the same actions on every call. Pass ``seed`` to draw
    x_0 ~ N(0, I) from a seeded generator instead.

    Decoding takes the model's lean path by default (``CATokModel``: the code projections and the
    decoder's per-time constants are computed once and reused while the weights stay the same);
    ``decode(..., lean=False)`` or ``tokenizer.model.lean_decode = False`` runs the plain one.

    ``encode`` and ``decode`` return the array type they are given (numpy or torch); the other
    ``ActionTokenizer`` methods return numpy. ``encode_search`` / ``encode_sweeps`` set the
    encode-time search (``catok.search``) that ``encode`` uses when called without ``search``.
    """

    fixed_length = True
    supports_prefix = True

    def __init__(self, config: CATokConfig, normalizer: QuantileNormalizer | None = None,
                 model: CATokModel | None = None, *, train_config: TrainConfig | None = None):
        if normalizer is not None and normalizer.action_dim != config.action_dim:
            raise ValueError(
                f"normalizer has {normalizer.action_dim} dims but the config has "
                f"action_dim={config.action_dim}"
            )
        self.config = config
        self.horizon, self.action_dim = config.horizon, config.action_dim  # fit never changes them
        self.normalizer = normalizer
        if model is None and normalizer is not None:
            model = CATokModel(config)
        self.model = model.eval() if model is not None else None
        self.train_config = train_config
        self.batch_size = 4096  # chunks per forward pass inside encode/decode
        self.encode_search, self.encode_sweeps = 0, 1
        self.fit_info: dict[str, Any] = {}
        self.sizing: dict | None = None  # how K was chosen (catok.sizing, ``sizing.json``), if it was
        self.action_transform = None  # catok.action_transform: dims, relative actions, normalization mode
        # chunks ``encode`` was given, and those the linear code clipped (beyond its grid)
        self.beyond_grid = {"chunks": 0, "beyond": 0}

    @classmethod
    def build(cls, horizon: int, action_dim: int, variant: str = "catok",
              model_config: CATokConfig | None = None, train_config: TrainConfig | None = None,
              mask_prob: float = 0.5) -> CATokTokenizer:
        """An unfitted CATok variant of H x D chunks, to ``fit``.

        Args:
            horizon, action_dim: H and D (they override those of ``model_config``).
            variant: ``"catok"``, ``"catok-b"``, ``"catok-c"`` or ``"catok-d"``.
            model_config: base architecture (default: the ``small`` preset's); the variant is
                applied to it with ``ablation_config``.
            train_config: run settings (default: the ``small`` preset's). ``fit`` overrides
                ``val_fraction`` (0), ``seed`` and, when given, ``steps``.
            mask_prob: random token masking probability of variant C.
        """
        if variant not in VARIANTS:
            raise ValueError(f"unknown CATok variant {variant!r}; expected one of {list(VARIANTS)}")
        preset = get_preset("small")
        base = (model_config or preset.model).replace(horizon=int(horizon), action_dim=int(action_dim))
        config = ablation_config(base, VARIANTS[variant], mask_prob)
        return cls(config, train_config=train_config or preset.train)

    # ---- properties other code relies on -------------------------------------------------------
    @property
    def name(self) -> str:
        """Registry name of the variant (``catok``, ``catok-b``, ...), read off the config."""
        return variant_of(self.config)

    @property
    def device(self) -> torch.device:
        return next(self._require_model().parameters()).device

    def to(self, device: str | torch.device) -> CATokTokenizer:
        self._require_model().to(device)
        return self

    def _require_model(self) -> CATokModel:
        self._require_fitted()
        assert self.model is not None
        return self.model

    # ---- fit -----------------------------------------------------------------------------------
    def fit(self, train_chunks: np.ndarray, *, val_chunks: np.ndarray | None = None,
            budget_seconds: float | None = None, steps: int | None = None, seed: int = 0,
            progress: bool = False, num_tokens: int | str | None = None,
            target_vrr: float | None = None,
            sizing_chunks: tuple | None = None, vocab_sizes=None) -> CATokTokenizer:
        """Train on raw chunks (N, H, D) in memory for ``steps`` or as many as fit in ``budget_seconds``.

        The package's training loop (``catok.train.train_on_chunks``) runs with ``train_config``;
        the normalizer is fitted once on all the chunks' rows, as for the baselines. No validation
        split is taken inside, and ``val_chunks`` never steer training (they are often a
        benchmark's test chunks): they only give a held-out MSE in ``fit_info``.

        With a budget, the warm-up + cosine schedule is laid over wall-clock seconds
        (``TrainConfig.schedule_seconds``) and training stops when the time is up (or at ``steps``,
        whichever comes first), so the schedule ends with the budget whatever the machine's load.

        ``num_tokens``: K instead of the config's, or ``"auto"``: chosen before training, never on
        ``val_chunks``: on ``sizing_chunks`` = (training, validation) chunks of different episodes,
        raw arrays or chunk datasets, where given (``catok bench`` gives them;
        ``catok.sizing.size_config``, which cross-validates datasets with few episodes), else on the
        last tenth of ``train_chunks`` (``size_on_chunks``: with few episodes that tenth shares
        its episode with training chunks and K comes out too small). The choice is
        ``self.sizing`` and its seconds count against the budget. ``vocab_sizes`` (with "auto"):
        codebook sizes to choose the vocabulary from as K is chosen (``catok.sizing.VOCAB_SIZES``).
        """
        from . import sizing
        from .train import train_on_chunks  # the trainer builds tokenizers: imported when fitting

        start = time.perf_counter()
        self._fit_normalizer(train_chunks)  # checks the chunks too
        base = self.train_config or get_preset("small").train
        if sizing.parse_num_tokens(num_tokens) == "auto":
            chunks = np.asarray(train_chunks, np.float32)
            if base.discrete_levels and not self.normalizer.levels:  # the dims the pattern token codes
                self.normalizer = self.normalizer.with_levels(chunks.reshape(-1, chunks.shape[-1]),
                                                              base.discrete_levels)
            if sizing_chunks is not None:
                self.config, self.sizing = sizing.size_config(
                    self.config, *sizing_chunks, self.normalizer, margin=base.linear_code_margin,
                    target_vrr=target_vrr, vocab_sizes=vocab_sizes)
                logger.info("num_tokens auto: %s", sizing.describe(self.sizing))
            else:
                self.config, self.sizing = sizing.size_on_chunks(self.config, chunks, self.normalizer,
                                                                 margin=base.linear_code_margin,
                                                                 target_vrr=target_vrr, vocab_sizes=vocab_sizes)
        elif num_tokens is not None:
            self.config = self.config.with_num_tokens(sizing.parse_num_tokens(num_tokens))
        cfg = base.replace(val_fraction=0.0, seed=seed)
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
        result = train_on_chunks(train_chunks, self.config, cfg, normalizer=self.normalizer,
                                 progress=progress)
        trained = result.tokenizer
        self.config, self.normalizer, self.model = trained.config, trained.normalizer, trained.model
        last = result.history[-1] if result.history else {}
        self.fit_info = {"steps": result.steps, "seconds": time.perf_counter() - start,
                         "train_loss": last.get("loss", float("nan"))}
        if self.sizing is not None:
            self.fit_info["sizing_seconds"] = self.sizing["seconds"]
        if val_chunks is not None:
            self.fit_info["val_mse"] = self._held_out_mse(val_chunks)
        logger.info("%s: %s", self.name, self.fit_info)
        return self

    # ---- encode / decode in normalized units ---------------------------------------------------
    @torch.inference_mode()
    def encode_normalized(self, x: torch.Tensor) -> torch.Tensor:
        """Normalized chunks (B, H, D) float tensor -> (B, K) int64, no checks."""
        model = self._require_model()
        if model.training or model.quantizer.training:  # a training-mode bottleneck counts usage
            model.eval()  # the walk over every submodule costs more than a linear code's encode
        out = [model.encode(part.to(self.device)) for part in x.split(self.batch_size)]
        return torch.cat(out).cpu()

    @torch.inference_mode()
    def beyond_grid_count(self, x: torch.Tensor) -> int | None:
        """Normalized chunks (B, H, D) -> how many lie beyond the linear code's grid (a principal
        component beyond its training range, margin included: coded on the grid's outer cells, which
        grow with the distance, or clipped by a code saved without them); None for the learned
        bottlenecks."""
        model = self._require_model()
        if not model.linear:
            return None
        parts = x.split(self.batch_size)
        return sum(int(model.quantizer.beyond_grid(p.to(self.device)).sum()) for p in parts)

    @torch.inference_mode()
    def decode_normalized(
        self, ids: torch.Tensor, num_steps: int = 1, seed: int | None = None, *, lean: bool | None = None
    ) -> torch.Tensor:
        """(B, K) int64 -> normalized chunks (B, H, D), no checks (``lean``: see ``decode``).

        Discrete dims of the normalizer (a gripper's open/closed commands) are snapped to their
        nearest recorded value (``QuantileNormalizer.snap``)."""
        model = self._require_model()
        lean = model.lean_decode if lean is None else lean
        if not lean or model.training or model.decoder.training:
            model.eval()  # the lean path skips this walk over every submodule when it is not needed
        gen = torch.Generator().manual_seed(seed) if seed is not None else None
        out = []
        for part in ids.split(self.batch_size):
            x0 = None
            if gen is not None:
                x0 = torch.randn(part.shape[0], self.horizon, self.action_dim, generator=gen).to(self.device)
            out.append(model.decode(part.to(self.device), num_steps, x0, lean=lean).cpu())
        return self.normalizer.snap(out[0] if len(out) == 1 else torch.cat(out))

    @torch.inference_mode()
    def search_normalized(self, x: torch.Tensor, candidates: int = 4, sweeps: int = 1) -> torch.Tensor:
        """Normalized chunks (B, H, D) -> (B, K) int64 by encode-time search (``catok.search``)."""
        from .search import search_ids

        model = self._require_model().eval()
        # each trial decodes ``candidates`` copies of a part
        step = max(1, self.batch_size // candidates)
        out = [search_ids(model, part.to(self.device), candidates, sweeps) for part in x.split(step)]
        return torch.cat(out).cpu()

    @torch.inference_mode()
    def decode_with_zeroed_tail(self, ids: torch.Tensor, k: int, num_steps: int = 1) -> torch.Tensor:
        """(B, K) ids -> normalized (B, H, D), with the token embeddings at positions >= k set to zeros.

        CATok has no mask token: a masked slot is an exact-zero embedding (``flow.apply_token_mask``,
        the value conditional annealing and ablation C train with), so the dropped tail is zeroed
        the same way (``CATokModel.decode(keep=...)``) before the decoder adds its slot positions.
        Annealing masks the *leading* floor(tK) tokens, so a zeroed tail at t=0 is not a pattern
        the flow decoders (catok, catok-b) saw in training; ablation C's random masking covers it.
        """
        model = self._require_model().eval()
        ids = ids.to(self.device)
        keep = torch.arange(self.num_tokens, device=ids.device)[None].expand(ids.shape[0], -1) < k  # (B, K)
        return self.normalizer.snap(model.decode(ids, num_steps, keep=keep).cpu())  # as decode_normalized

    # ---- encode / decode in raw units ----------------------------------------------------------
    def encode(self, actions: ArrayLike, *, search: int | None = None,
               sweeps: int | None = None, state: ArrayLike | None = None) -> ArrayLike:
        """Raw action chunks [B, H, D] or [H, D] (numpy or torch) -> int64 tokens [B, K] or [K].

        Args:
            search: 0 for the VQ's nearest codes; M >= 2 for encode-time search (``catok.search``):
                each token position tries its M nearest codes and keeps the one whose 1-step
                decoding is closest to the chunk (about K * M * sweeps decodes per chunk). None:
                ``encode_search`` (0 unless set).
            sweeps: passes of that search over the K positions (None: ``encode_sweeps``).
            state: with an ``action_transform`` that has relative dims: the state (B, S) or (S,) at the
                chunks' first step; the actions are absolute and made relative to it here.

        A linear-code tokenizer counts the chunks beyond its training range, which it codes on its
        grid's coarser outer cells, in ``beyond_grid`` and logs a warning when a call has any.
        """
        from .search import check_search

        search = check_search(self.encode_search if search is None else search)
        sweeps = self.encode_sweeps if sweeps is None else sweeps
        if self.action_transform is not None:
            actions = self.action_transform.prepare(actions, state)
        x, was_numpy, batched = check_actions(actions, self.horizon, self.action_dim)
        x = self._require_fitted().normalize(x)
        beyond = self.beyond_grid_count(x)
        if beyond is not None:
            self.beyond_grid["chunks"] += len(x)
            self.beyond_grid["beyond"] += beyond
        if beyond:
            logger.warning(
                "%d of %d chunks lie beyond the training range of the linear code (a principal component "
                "outside its grid, margin included): they are coded %s, so expect a larger error on "
                "them; train on data that covers them (tok.beyond_grid counts them)", beyond, len(x),
                "clipped" if self._require_model().quantizer.compand is None else "on the grid's coarser outer cells")
        ids = self.search_normalized(x, search, sweeps) if search else self.encode_normalized(x)
        ids = ids if batched else ids[0]
        return ids.numpy() if was_numpy else ids

    def decode(self, tokens: ArrayLike, time_horizon: int | None = None, action_dim: int | None = None, *,
               mode: str = "strict", num_steps: int = 1, seed: int | None = None,
               lean: bool | None = None, state: ArrayLike | None = None) -> ArrayLike:
        """Tokens [B, K] or [K] -> raw action chunks [B, H, D] or [H, D], same array type as given.

        Args:
            tokens: integer ids in [0, vocab_size).
            time_horizon, action_dim: optional, as FAST's processor takes them; when given they
                must equal ``horizon`` / ``action_dim`` (ValueError otherwise).
            mode: ``"strict"`` or ``"relaxed"``; the same for CATok (every K ids decode).
            num_steps: Euler steps of the flow ODE; 1 is the single-step decoding used inside a VLA.
            seed: None for the deterministic x_0 = 0; an int draws x_0 ~ N(0, I) from that seed.
            lean: the lean decode path (True) or the plain one (False); None: the model's
                ``lean_decode`` (True unless changed). Both give the same actions up to float rounding.
            state: with an ``action_transform`` that has relative dims: the state at the chunks' first
                step, added back so that absolute actions come out (without it they stay relative).

        Raises:
            UndecodableTokensError: a sequence decodes to non-finite values.
        """
        check_layout(time_horizon, action_dim, self.horizon, self.action_dim)
        check_mode(mode)
        check_num_steps(num_steps)
        norm = self._require_fitted()
        ids, was_numpy, batched = check_tokens(tokens, self.num_tokens, self.vocab_size)
        x = norm.unnormalize(self.decode_normalized(ids, num_steps, seed, lean=lean))  # (B, H, D)
        finite = torch.isfinite(x).flatten(1).all(dim=1)
        if not finite.all():
            bad = [int(i) for i in torch.nonzero(~finite).flatten()]
            raise UndecodableTokensError(
                f"{len(bad)} of {len(x)} catok id sequences decode to non-finite values (sequence "
                f"{', '.join(map(str, bad[:8]))}); decode_with_validity() returns a validity mask instead",
                bad,
            )
        if state is not None and self.action_transform is not None:
            x = self.action_transform.to_absolute(x, state)
        x = x if batched else x[0]
        return x.numpy() if was_numpy else x

    def decode_with_validity(self, tokens: ArrayLike, *, mode: str = "strict",
                             num_steps: int = 1) -> DecodeOutput:
        ids, batched = self._decode_input(tokens, mode, num_steps)
        x = self._raw(self.decode_normalized(ids, num_steps))
        return self._finish(x, np.ones(x.shape[0], bool), batched)

    def prefix_decode(self, tokens: ArrayLike, k: int, *, num_steps: int = 1) -> np.ndarray:
        """Decode from the first k tokens, the rest zeroed (see ``decode_with_zeroed_tail``)."""
        k = check_prefix_length(k, self.num_tokens)
        check_num_steps(num_steps)
        self._require_fitted()
        ids, batched = self._fixed_tokens(tokens)
        parts = [self.decode_with_zeroed_tail(p, k, num_steps) for p in ids.split(self.batch_size)]
        x = self._raw(torch.cat(parts))
        return x if batched else x[0]

    # ---- persistence ---------------------------------------------------------------------------
    def save_pretrained(self, path: str | Path) -> Path:
        """Write the tokenizer folder atomically (a crash never leaves a half-written one)."""
        return atomic_write_dir(path, self._write_files)

    def _write_files(self, tmp: Path) -> None:
        """The files of the tokenizer folder, written into ``tmp``."""
        norm, model = self._require_fitted(), self._require_model()
        (tmp / CONFIG_NAME).write_text(json.dumps(self.config.to_dict(), indent=2) + "\n")
        save_weights(model, tmp / WEIGHTS_NAME)
        norm.save(tmp / NORMALIZER_NAME)
        model.save_fitted(tmp)  # the linear code's fitted state, beside the normalizer
        if self.sizing is not None:
            (tmp / SIZING_NAME).write_text(json.dumps(self.sizing, indent=2) + "\n")
        if self.action_transform is not None:
            self.action_transform.save(tmp)

    @property
    def coarse_tokens(self) -> int | None:
        """How many of the first tokens are a code of their own (a successive-refinement linear
        code, ``QuantizerConfig.coarse_tokens``); None where the tokens do not split so."""
        q = self.config.quantizer
        return q.coarse_tokens if q.kind == "linear" and 0 < q.coarse_tokens < self.num_tokens else None

    def prefix(self, k: int | None = None):
        """The first ``k`` tokens as a tokenizer of their own (``catok.coarse.PrefixTokenizer``):
        it encodes to k ids and decodes them as ``prefix_decode`` does; by default k is
        ``coarse_tokens``, the code the first tokens make alone."""
        from .coarse import PrefixTokenizer

        if k is None:
            if self.coarse_tokens is None:
                raise ValueError(f"this tokenizer's {self.num_tokens} tokens have no coarse code of their own "
                                 f"(QuantizerConfig.coarse_tokens); give k")
            k = self.coarse_tokens
        return PrefixTokenizer(self, k)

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
            raw = json.loads((path / CONFIG_NAME).read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{path / CONFIG_NAME} is not a valid CATok config: {e}") from e
        if isinstance(raw, dict) and "tokenizer_type" in raw:
            raise ValueError(f"{path} is a {raw['tokenizer_type']!r} tokenizer folder, not a CATok one; "
                             f"catok.baselines.load_tokenizer loads any tokenizer folder")
        try:
            config = CATokConfig.from_dict(raw)
        except TypeError as e:
            raise ValueError(f"{path / CONFIG_NAME} is not a valid CATok config: {e}") from e
        try:
            normalizer = QuantileNormalizer.load(path / NORMALIZER_NAME)
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise ValueError(f"{path / NORMALIZER_NAME} is not a valid normalizer file: {e}") from e
        model = CATokModel.for_folder(config, path)  # with the linear code's fitted state, if any
        load_weights(model, path / WEIGHTS_NAME, path / CONFIG_NAME)
        from .action_transform import load_transform

        tok = cls(config, normalizer, model.to(device))
        tok.action_transform = load_transform(path)
        if (path / SIZING_NAME).is_file():
            try:
                tok.sizing = json.loads((path / SIZING_NAME).read_text())
            except json.JSONDecodeError as e:
                raise ValueError(f"{path / SIZING_NAME} is not valid JSON: {e}") from e
        return tok

    def __repr__(self) -> str:
        n = sum(p.numel() for p in self.model.parameters()) if self.model is not None else 0
        fitted = "" if self.normalizer is not None else ", not fitted"
        return (
            f"CATokTokenizer(name={self.name!r}, horizon={self.horizon}, action_dim={self.action_dim}, "
            f"num_tokens={self.num_tokens}, vocab_size={self.vocab_size}, params={n / 1e6:.2f}M{fitted})"
        )
