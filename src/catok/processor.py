"""CATokProcessor: a Hugging Face processor over a CATok tokenizer folder, called the way FAST's is.

    from transformers import AutoProcessor
    proc = AutoProcessor.from_pretrained(folder, trust_remote_code=True)  # or CATokProcessor.from_pretrained
    ids = proc(actions)                                      # [B, H, D] raw units -> B lists of K ints
    chunks = proc.decode(ids, time_horizon=H, action_dim=D)  # -> np.ndarray (B, H, D), raw units

Axes: B batch, H horizon, D action dims, K tokens per chunk.

* Encode: ``proc(actions)`` takes raw-unit actions [B, H, D] or one chunk [H, D] (a batch of one,
  as FAST's processor treats it), numpy or torch, and returns a list of B lists of ints;
  ``return_tensors="np"`` / ``"pt"`` returns an int64 (B, K) array / tensor instead.
* Decode: ``proc.decode(tokens)`` takes a list of id lists, a (B, K) int array or tensor, or one
  1-D sequence (a batch of one) and always returns a float32 np.ndarray (B, H, D) in raw units.
  ``time_horizon`` / ``action_dim`` are optional; when given they must be the tokenizer's own.
* Normalization is inside: the per-dim q01/q99 statistics are the folder's ``normalizer.json``.
  Actions further than ``range_tolerance`` (normalized units, where q01/q99 are -1/+1; default 0.5,
  i.e. a quarter of the q01..q99 width beyond either end) outside the fitted range are reported per
  dim: ``out_of_range="warn"`` (default) issues an ``ActionRangeWarning`` (Python ``warnings``),
  ``"error"`` raises ValueError, ``"ignore"`` does neither. They are clipped to [-1, 1] either way.
* Errors name the bad value and the expected one: wrong H or D, NaN/inf actions, ids out of range,
  sequences of the wrong length, a time_horizon/action_dim that is not the tokenizer's. Every
  (B, K) array of ids in [0, |C|) decodes; nothing is ever replaced by zeros.

A processor folder (``save_pretrained``) is a tokenizer folder (``config.json``,
``model.safetensors``, ``normalizer.json`` at the top level, so ``CATokTokenizer.from_pretrained``
reads it) plus ``processor_config.json`` (options, ``processor_class`` and an ``auto_map`` entry),
``processing_catok.py`` (one import of this class, for ``trust_remote_code``), the model card
``README.md`` (``catok.card``) and ``eval.json`` when held-out metrics are known.

The package's baseline tokenizer folders (``catok.baselines``: bin, fast, oat) load too, with the
same calls: FAST ids are then variable-length lists, and a FAST sequence that does not decode
raises ``UndecodableTokensError`` (naming it) instead of becoming a zeros chunk.
"""

from __future__ import annotations

import json
import logging
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from transformers import ProcessorMixin

from . import __version__
from ._io import atomic_write_dir, atomic_write_json
from .card import EVAL_NAME, load_metrics, write_model_card
from .interface import ActionTokenizer, batch_of_actions, check_layout, format_ids
from .pretrained import resolve
from .tokenizer import CONFIG_NAME, CATokTokenizer
from .validation import ArrayLike, check_actions, check_tokens

logger = logging.getLogger(__name__)

PROCESSOR_CONFIG_NAME = "processor_config.json"  # transformers' PROCESSOR_NAME
MODULE_NAME = "processing_catok.py"
AUTO_MAP = {"AutoProcessor": "processing_catok.CATokProcessor"}
OUT_OF_RANGE = ("warn", "error", "ignore")
DEFAULT_RANGE_TOLERANCE = 0.5
_MODULE_SOURCE = '''"""Lets AutoProcessor.from_pretrained(this folder, trust_remote_code=True) load it: the
code is the installed catok package's (pip install catok); nothing else runs from here."""

from catok.processor import CATokProcessor

__all__ = ["CATokProcessor"]
'''
# Keyword arguments AutoProcessor / the Hub machinery pass along; a local folder needs none of them.
_HUB_KWARGS = frozenset(
    {
        "trust_remote_code",
        "_from_auto",
        "_from_pipeline",
        "revision",
        "code_revision",
        "cache_dir",
        "force_download",
        "local_files_only",
        "token",
        "proxies",
        "subfolder",
        "user_agent",
        "repo_type",
        "return_unused_kwargs",
    }
)


class ActionRangeWarning(UserWarning):
    """Actions lie far outside the range the tokenizer's normalizer was fitted on."""


def _check_options(out_of_range: str, range_tolerance: float) -> tuple[str, float]:
    if out_of_range not in OUT_OF_RANGE:
        raise ValueError(f"out_of_range must be one of {OUT_OF_RANGE}, got {out_of_range!r}")
    if (
        isinstance(range_tolerance, bool)
        or not isinstance(range_tolerance, int | float)
        or not np.isfinite(range_tolerance)
        or range_tolerance < 0
    ):
        raise ValueError(f"range_tolerance must be a number >= 0 (normalized units), got {range_tolerance!r}")
    return out_of_range, float(range_tolerance)


def load_action_tokenizer(
    path: str | Path, device: str | torch.device = "cpu"
) -> CATokTokenizer | ActionTokenizer:
    """A CATok folder -> ``CATokTokenizer`` (with ``prefix.json``: the view of its first tokens,
    ``PrefixTokenizer``); a baseline folder (``tokenizer_type``) -> its own class."""
    path = resolve(path)
    try:
        config = json.loads((path / CONFIG_NAME).read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"tokenizer folder {str(path)!r} is missing ['{CONFIG_NAME}']") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path / CONFIG_NAME} is not valid JSON: {e}") from e
    from .coarse import PREFIX_NAME

    if isinstance(config, dict) and "tokenizer_type" in config or (path / PREFIX_NAME).is_file():
        from .baselines import load_tokenizer

        return load_tokenizer(path)  # a baseline, or the first tokens of a CATok folder
    return CATokTokenizer.from_pretrained(path, device=device)


class CATokProcessor(ProcessorMixin):
    """Action chunks <-> token ids behind the Hugging Face processor interface (see the module docstring).

    Args:
        catok: the tokenizer (a ``CATokTokenizer``, or a baseline ``ActionTokenizer``).
        out_of_range: ``"warn"``, ``"error"`` or ``"ignore"`` for actions beyond the fitted range.
        range_tolerance: how far beyond the fitted range (normalized units) counts as out of range.
        training_data, training_command: provenance written into the model card.
        metrics: a held-out evaluation report (``eval.json``) for the model card, if known.
    """

    normalizes_actions = True  # raw units in and out; the statistics live in the folder
    # No Hugging Face sub-processors: transformers 4.x reads these class attributes in
    # ``ProcessorMixin.__init__`` (its defaults ask for a feature extractor and a tokenizer);
    # 5.x infers them from ``__init__``'s argument names, where ``catok`` names none.
    attributes: list[str] = []
    feature_extractor_class = None
    tokenizer_class = None

    def __init__(
        self,
        catok: CATokTokenizer | ActionTokenizer,
        out_of_range: str = "warn",
        range_tolerance: float = DEFAULT_RANGE_TOLERANCE,
        training_data: str | None = None,
        training_command: str | None = None,
        metrics: dict | None = None,
    ) -> None:
        if not isinstance(catok, CATokTokenizer | ActionTokenizer):
            raise TypeError(
                "catok must be a CATokTokenizer or a catok.baselines ActionTokenizer, "
                f"got {type(catok).__name__}"
            )
        if catok.normalizer is None:
            raise ValueError(f"the {getattr(catok, 'name', 'catok')} tokenizer is not fitted")
        super().__init__()
        self.tokenizer = catok
        self.out_of_range, self.range_tolerance = _check_options(out_of_range, range_tolerance)
        self.training_data = training_data
        self.training_command = training_command
        self.metrics = metrics

    # ---- what FAST users read off a processor --------------------------------------------------
    @property
    def time_horizon(self) -> int:
        return self.tokenizer.horizon

    @property
    def action_dim(self) -> int:
        return self.tokenizer.action_dim

    @property
    def vocab_size(self) -> int:
        """Ids lie in [0, vocab_size)."""
        return self.tokenizer.vocab_size

    @property
    def num_tokens(self) -> int:
        """K, tokens per chunk (an upper bound for variable-length tokenizers)."""
        return self.tokenizer.num_tokens

    @property
    def fixed_length(self) -> bool:
        return bool(getattr(self.tokenizer, "fixed_length", True))

    @property
    def name(self) -> str:
        return getattr(self.tokenizer, "name", "catok")

    # ---- encode --------------------------------------------------------------------------------
    def __call__(
        self,
        actions: ArrayLike,
        return_tensors: str | None = None,
        out_of_range: str | None = None,
        search: int = 0,
        state: ArrayLike | None = None,
        **kwargs: Any,
    ) -> list[list[int]] | np.ndarray | torch.Tensor:
        """Raw action chunks [B, H, D] (or one [H, D], a batch of one) -> token ids.

        Args:
            actions: numpy array, torch tensor or nested list, raw units.
            return_tensors: None (a list of B lists of ints), ``"np"`` or ``"pt"`` (int64 (B, K)).
            out_of_range: overrides the processor's ``out_of_range`` for this call.
            search: 0 for the VQ's nearest codes; M >= 2 for encode-time search over M candidate
                codes per token (``catok.search``): more precise ids for a dataset a policy will
                train on, at about K * M decodes per chunk. CATok tokenizers only.
            state: for a tokenizer trained on relative actions (``catok.action_transform``): the
                state (B, S) at the chunks' first step; the actions given are then absolute.
        """
        if kwargs:
            raise TypeError(
                f"unexpected keyword arguments {sorted(kwargs)}; CATokProcessor takes actions only"
            )
        transform = getattr(self.tokenizer, "action_transform", None)
        if transform is not None:  # dataset dims -> the encoded ones; absolute -> relative to the state
            actions = transform.prepare(batch_of_actions(actions), state)
        x, _, _ = check_actions(batch_of_actions(actions), self.time_horizon, self.action_dim)  # (B, H, D)
        policy, _ = _check_options(out_of_range or self.out_of_range, self.range_tolerance)
        if policy != "ignore":
            self._check_range(x, policy)
        if isinstance(self.tokenizer, CATokTokenizer):
            ids = self.tokenizer.encode(x, search=search).numpy()  # (B, K)
        elif search:
            raise ValueError(f"search={search!r} needs a CATok tokenizer; this processor wraps {self.name!r}")
        else:
            ids = self.tokenizer.encode(x)  # (B, K) or a list of B arrays
        return format_ids(ids, return_tensors, self.name)

    def _check_range(self, x: torch.Tensor, policy: str) -> None:
        """Warn or raise, naming each dim, if x (B, H, D) lies beyond the fitted range by > tolerance."""
        norm = self.tokenizer.normalizer
        center, half = norm._center_scale()
        raw_x = x.detach().cpu().double().numpy()  # (B, H, D)
        z = (raw_x - center) / half  # (B, H, D) normalized, unclipped
        beyond = np.abs(z).max(axis=(0, 1)) - 1.0  # (D,)
        dims = np.flatnonzero(beyond > self.range_tolerance)
        if not dims.size:
            return
        parts = []
        for d in dims[:8]:
            flat = z[..., d].reshape(-1)
            i = int(np.abs(flat).argmax())
            raw = float(raw_x[..., d].reshape(-1)[i])
            lo, hi = float(norm.q_low[d]), float(norm.q_high[d])
            parts.append(
                f"dim {d} reaches {raw:.4g}, {beyond[d] * float(half[d]):.3g} beyond its fitted range "
                f"[{lo:.4g}, {hi:.4g}] ({beyond[d]:.3g} in normalized units)"
            )
        n = int((np.abs(z) > 1.0 + self.range_tolerance).sum())
        msg = (
            f"{n} action value(s) lie more than range_tolerance={self.range_tolerance:g} outside the range "
            f"the tokenizer was fitted on (normalizer.json q01/q99 -> -1/+1): "
            + "; ".join(parts)
            + (f"; and {dims.size - 8} more dims" if dims.size > 8 else "")
            + ". They are clipped to [-1, 1] before tokenizing, so they do not round-trip."
        )
        if policy == "error":
            raise ValueError(msg + " (out_of_range='error'; pass out_of_range='warn' or 'ignore' to go on)")
        warnings.warn(msg, ActionRangeWarning, stacklevel=3)

    # ---- decode --------------------------------------------------------------------------------
    def decode(
        self,
        tokens: Any,
        time_horizon: int | None = None,
        action_dim: int | None = None,
        *,
        num_steps: int = 1,
        seed: int | None = None,
        state: ArrayLike | None = None,
    ) -> np.ndarray:
        """Token ids -> float32 raw-unit chunks (B, H, D), always batched.

        Args:
            tokens: a list of B id lists, a (B, K) int array or tensor, or one 1-D sequence.
            time_horizon, action_dim: optional (FAST's processor takes them); they must be the
                tokenizer's own H and D, else ValueError naming both.
            num_steps: flow ODE steps (CATok; 1 is the single-step decoding used in a VLA).
            seed: CATok only: None for the deterministic x_0 = 0, an int draws x_0 from that seed.
            state: for a tokenizer trained on relative actions: the state (B, S) at the chunks' first
                step, added back so that absolute actions come out.
        """
        check_layout(time_horizon, action_dim, self.time_horizon, self.action_dim)
        tok = self.tokenizer
        if isinstance(tok, CATokTokenizer):
            ids = self._fixed_ids(tokens)
            return tok.decode(ids, num_steps=num_steps, seed=seed, state=state).numpy().astype(np.float32)
        if seed is not None:
            raise ValueError(f"seed is for CATok flow decoders; the {self.name} decoder is deterministic")
        if tok.fixed_length:
            tokens = self._fixed_ids(tokens)
        elif _is_flat_sequence(tokens) or (
            isinstance(tokens, np.ndarray | torch.Tensor) and tokens.ndim == 1
        ):
            tokens = [tokens]  # one sequence: a batch of one
        out = tok.decode(tokens, mode="strict", num_steps=num_steps)  # raises on undecodable sequences
        return np.asarray(out, dtype=np.float32)

    batch_decode = decode

    def _fixed_ids(self, tokens: Any) -> torch.Tensor:
        """Any accepted id container -> checked int64 (B, K) tensor; errors name the bad sequence."""
        k = self.num_tokens
        if isinstance(tokens, list | tuple) and not _is_flat_sequence(tokens):
            for b, seq in enumerate(tokens):
                n = len(seq) if hasattr(seq, "__len__") else None
                if n != k:
                    got = f"{n} ids" if n is not None else f"a {type(seq).__name__}, not a sequence of ids"
                    raise ValueError(f"token sequence {b} has {got}; this tokenizer's chunks are K={k} ids")
            tokens = np.asarray([np.asarray(seq) for seq in tokens]) if tokens else np.zeros((0, k), np.int64)
        ids, _, _ = check_tokens(tokens, k, self.vocab_size)
        return ids  # (B, K)

    @classmethod
    def fit(cls, action_data: Any, *, time_horizon: int, action_dim: int, **kwargs: Any) -> CATokProcessor:
        """Train a processor from chunks (a list of (H, D) or an (N, H, D) array, raw units), as FAST's
        ``fit``; ``catok.processor_fit``: ``preset`` and ``num_tokens`` (neither: the default,
        K chosen from the data; ``"auto"`` with a preset), ``target_vrr``, ``vocab_size`` (ids per
        token), ``steps``, ``budget_minutes`` (a wall-time budget), ``seed``, ``out_dir``, ``progress``."""
        from .processor_fit import fit_processor

        return fit_processor(cls, action_data, time_horizon=time_horizon, action_dim=action_dim, **kwargs)

    # ---- persistence ---------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """What ``processor_config.json`` holds."""
        return {
            "processor_class": type(self).__name__,
            "auto_map": dict(AUTO_MAP),
            "out_of_range": self.out_of_range,
            "range_tolerance": self.range_tolerance,
            "training_data": self.training_data,
            "training_command": self.training_command,
            "catok_version": __version__,
        }

    def save_pretrained(
        self,
        save_directory: str | os.PathLike,
        push_to_hub: bool = False,
        *,
        metrics: str | Path | dict | None = None,
        data: str | None = None,
        command: str | None = None,
        **kwargs: Any,
    ) -> Path:
        """Write the processor folder atomically (see the module docstring); returns its path.

        Args:
            metrics: a held-out evaluation report (dict, JSON file, or a folder holding eval.json)
                for the model card and ``eval.json``; default: the one this processor was loaded with.
            data, command: training data and the command that made the tokenizer, for the card
                (default: the ones recorded in the folder it was loaded from).
        """
        if push_to_hub or kwargs:
            raise ValueError(
                "CATokProcessor.save_pretrained writes a local folder only (upload it with "
                f"huggingface_hub's upload_folder); got push_to_hub={push_to_hub}, {sorted(kwargs)}"
            )
        path = Path(save_directory)
        report = load_metrics(metrics) if metrics is not None else self.metrics
        data = data if data is not None else self.training_data or (report or {}).get("data")
        command = command if command is not None else self.training_command
        config = {**self.to_dict(), "training_data": data, "training_command": command}

        def write(tmp: Path) -> None:
            staging = self.tokenizer.save_pretrained(tmp / ".tokenizer")
            for f in staging.iterdir():
                os.replace(f, tmp / f.name)
            staging.rmdir()
            atomic_write_json(tmp / PROCESSOR_CONFIG_NAME, config)
            (tmp / MODULE_NAME).write_text(_MODULE_SOURCE)
            if report is not None:
                atomic_write_json(tmp / EVAL_NAME, report)
            write_model_card(tmp, self.tokenizer, report, data, command, path.name)

        return atomic_write_dir(path, write)

    @classmethod
    def from_pretrained(
        cls,
        pretrained_model_name_or_path: str | os.PathLike,
        *,
        device: str | torch.device = "cpu",
        out_of_range: str | None = None,
        range_tolerance: float | None = None,
        **kwargs: Any,
    ) -> CATokProcessor:
        """Load a processor folder, any CATok (or catok baseline) tokenizer folder, or a shipped name.

        ``processor_config.json`` is optional (a plain tokenizer folder gets the defaults);
        ``out_of_range`` / ``range_tolerance`` override what it says. ``eval.json`` in the folder,
        if any, becomes ``metrics``.
        """
        unknown = sorted(set(kwargs) - _HUB_KWARGS)
        if unknown:
            raise TypeError(f"CATokProcessor.from_pretrained got unexpected keyword arguments {unknown}")
        path = resolve(pretrained_model_name_or_path)
        options: dict[str, Any] = {}
        cfg_file = path / PROCESSOR_CONFIG_NAME
        if cfg_file.is_file():
            try:
                options = json.loads(cfg_file.read_text())
            except json.JSONDecodeError as e:
                raise ValueError(f"{cfg_file} is not valid JSON: {e}") from e
            if not isinstance(options, dict):
                raise ValueError(f"{cfg_file} holds a {type(options).__name__}, expected a JSON object")
        try:
            metrics = load_metrics(path)
        except ValueError as e:
            logger.warning("ignoring the evaluation report: %s", e)
            metrics = None
        return cls(
            load_action_tokenizer(path, device),
            out_of_range=out_of_range or options.get("out_of_range", "warn"),
            range_tolerance=range_tolerance
            if range_tolerance is not None
            else options.get("range_tolerance", DEFAULT_RANGE_TOLERANCE),
            training_data=options.get("training_data"),
            training_command=options.get("training_command"),
            metrics=metrics,
        )

    def __repr__(self) -> str:
        return (
            f"CATokProcessor({self.tokenizer!r}, out_of_range={self.out_of_range!r}, "
            f"range_tolerance={self.range_tolerance:g})"
        )


def _is_flat_sequence(tokens: Any) -> bool:
    """True for one sequence of ids given as a list/tuple of ints (not a batch of sequences)."""
    return (
        isinstance(tokens, list | tuple)
        and len(tokens) > 0
        and all(isinstance(t, int | np.integer) and not isinstance(t, bool) for t in tokens)
    )
