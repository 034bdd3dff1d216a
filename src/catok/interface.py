"""``ActionTokenizer``: the one interface of every action tokenizer (CATok, its ablations, the baselines).

Every tokenizer maps raw action chunks (B, H, D) to discrete ids and back, through the same
per-dim quantile normalization (q01/q99 -> [-1, 1], clipped; ``catok.normalize``) fitted on the
training chunks. Numpy in, numpy out; an unbatched chunk (H, D) gives unbatched tokens and back.
``catok.tokenizer.CATokTokenizer`` implements it; the baselines (``catok.baselines``: BIN, FAST,
OAT) do too, and ``catok.baselines.make_tokenizer`` / ``load_tokenizer`` give any of them by name.

Every tokenizer also takes the calls of a Hugging Face action processor (FAST's, and
``catok.processor.CATokProcessor``), so one loop compares any of them::

    ids = tok(actions)                                       # list of B lists of ints
    chunks = tok.decode(ids, time_horizon=H, action_dim=D)   # (B, H, D) raw units

``decode`` never returns a made-up chunk: a sequence it cannot decode (FAST in strict mode, not
H x D coefficients long) raises ``UndecodableTokensError`` naming it; ``decode_with_validity``
returns a validity mask instead, and ``mode="relaxed"`` pads/truncates as lerobot does.

A tokenizer folder always holds ``config.json`` and ``normalizer.json``; a baseline's config names
its class in ``"tokenizer_type"``, a CATok folder is ``"model_type": "catok"`` (its variant is read
off the decoder config).
"""

from __future__ import annotations

import abc
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar, NamedTuple

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from ._io import atomic_write_dir, require_files
from .normalize import QuantileNormalizer
from .validation import ArrayLike, as_tensor, check_actions, check_tokens

CONFIG_NAME = "config.json"
NORMALIZER_NAME = "normalizer.json"
WEIGHTS_NAME = "model.safetensors"
DECODE_MODES = ("strict", "relaxed")

Tokens = np.ndarray | list[np.ndarray]


class DecodeOutput(NamedTuple):
    """``actions`` (B, H, D) raw units (or (H, D)); ``valid`` (B,) bool (or a 0-d array).

    ``valid`` is False where the decoder fell back to the all-zeros chunk in normalized units
    (FAST strict on a sequence that is not H*D coefficients long), or where the output is not finite.
    """

    actions: np.ndarray
    valid: np.ndarray


class UndecodableTokensError(ValueError):
    """Some id sequences do not decode to a chunk; ``indices`` lists them (positions in the batch)."""

    def __init__(self, message: str, indices: list[int]) -> None:
        super().__init__(message)
        self.indices = indices


RETURN_TENSORS = (None, "np", "pt")


def batch_of_actions(actions: ArrayLike) -> torch.Tensor | np.ndarray:
    """[H, D] -> [1, H, D]; [B, H, D] and anything else unchanged (the shape checks come later)."""
    x, _ = as_tensor(actions, "actions")
    return x[None] if x.dim() == 2 else x


def format_ids(ids: np.ndarray | list[np.ndarray], return_tensors: str | None, name: str
               ) -> list[list[int]] | np.ndarray | torch.Tensor:
    """(B, K) ids or a list of B id arrays -> what ``__call__`` returns.

    ``return_tensors`` None: a list of B lists of ints (FAST's processor output); ``"np"``: an
    int64 (B, K) array; ``"pt"``: an int64 (B, K) tensor. The last two need fixed-length ids.
    """
    if return_tensors not in RETURN_TENSORS:
        raise ValueError(f"return_tensors must be one of {RETURN_TENSORS}, got {return_tensors!r}")
    if isinstance(ids, torch.Tensor):
        ids = ids.numpy()
    if return_tensors is None:
        return [np.asarray(row).astype(np.int64).tolist() for row in ids]
    if isinstance(ids, list):
        lengths = sorted({len(row) for row in ids})
        raise ValueError(
            f"return_tensors={return_tensors!r} needs fixed-length ids, but {name} ids are variable length "
            f"(lengths {lengths[0]}..{lengths[-1]} here); leave return_tensors=None for a list of lists"
        )
    arr = np.ascontiguousarray(ids, dtype=np.int64)  # (B, K)
    return torch.from_numpy(arr) if return_tensors == "pt" else arr


def check_layout(time_horizon: int | None, action_dim: int | None, horizon: int, expected_dim: int) -> None:
    """A ``time_horizon`` / ``action_dim`` passed to ``decode`` must be the tokenizer's own (or None)."""
    checks = (("time_horizon", time_horizon, horizon), ("action_dim", action_dim, expected_dim))
    for arg, value, expected in checks:
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or int(value) != expected:
            raise ValueError(
                f"{arg}={value!r} does not match this tokenizer, which decodes chunks of "
                f"time_horizon={horizon}, action_dim={expected_dim}; pass {arg}={expected} or leave it None"
            )


class ActionTokenizer(abc.ABC):
    """What every tokenizer offers.

    Attributes:
        name: registry name (``"bin"``, ``"fast"``, ``"oat"``, ``"catok"``, ``"catok-b"``, ...).
        horizon, action_dim: H and D of the chunks it takes.
        fixed_length: True if every chunk becomes exactly ``num_tokens`` ids.
        supports_prefix: True if ``prefix_decode`` is meaningful (ordered tokens: OAT, CATok).
        normalizer: the fitted quantile normalizer (None before ``fit``).
    """

    name: str
    fixed_length: ClassVar[bool]
    supports_prefix: ClassVar[bool] = False
    horizon: int
    action_dim: int
    normalizer: QuantileNormalizer | None

    @classmethod
    def build(cls, horizon: int, action_dim: int, **kwargs: Any) -> ActionTokenizer:
        """An unfitted tokenizer of H x D chunks (what ``make_tokenizer`` calls)."""
        return cls(horizon, action_dim, **kwargs)

    @property
    @abc.abstractmethod
    def vocab_size(self) -> int:
        """Ids lie in [0, vocab_size)."""

    @property
    @abc.abstractmethod
    def num_tokens(self) -> int:
        """Tokens per chunk (fixed length) or an upper bound on them (variable length)."""

    @abc.abstractmethod
    def fit(self, train_chunks: np.ndarray, *, val_chunks: np.ndarray | None = None,
            budget_seconds: float | None = None, steps: int | None = None, seed: int = 0,
            progress: bool = False) -> ActionTokenizer:
        """Fit on raw training chunks (N, H, D): normalizer (+ BPE / network). Returns self."""

    @abc.abstractmethod
    def encode(self, chunks: ArrayLike) -> Tokens:
        """Raw chunks (B, H, D) -> int64 ids (B, K), or a list of B 1-D arrays if variable length.

        An unbatched chunk (H, D) gives (K,) ids.
        """

    @abc.abstractmethod
    def decode_with_validity(self, tokens: Tokens | ArrayLike, *, mode: str = "strict",
                             num_steps: int = 1) -> DecodeOutput:
        """Ids -> (raw actions (B, H, D), valid (B,)); see ``DecodeOutput``."""

    def __call__(self, actions: ArrayLike, *, return_tensors: str | None = None
                 ) -> list[list[int]] | np.ndarray | torch.Tensor:
        """Raw chunks [B, H, D] -> ids, as an action processor returns them (FAST's convention).

        One chunk [H, D] is a batch of one. Returns a list of B lists of ints (variable length for
        FAST); ``return_tensors="np"`` / ``"pt"`` gives an int64 (B, K) array / tensor instead
        (fixed-length tokenizers only).
        """
        return format_ids(self.encode(batch_of_actions(actions)), return_tensors, self.name)

    def decode(self, tokens: Tokens | ArrayLike, time_horizon: int | None = None,
               action_dim: int | None = None, *, mode: str = "strict", num_steps: int = 1) -> np.ndarray:
        """Ids -> raw actions (B, H, D) (or (H, D) for one unbatched sequence).

        Args:
            tokens: a batch (list of id lists, a 2-D int array or tensor) or one 1-D sequence.
            time_horizon, action_dim: optional, as FAST's processor takes them; when given they
                must equal ``horizon`` / ``action_dim`` (ValueError otherwise).
            mode: ``"strict"`` (a FAST sequence must decode to exactly H x D coefficients) or
                ``"relaxed"`` (pad/truncate, as lerobot). Fixed-length tokenizers accept both and
                behave the same.
            num_steps: flow ODE steps (CATok flow decoders only; ignored elsewhere).

        Raises:
            UndecodableTokensError: a sequence does not decode (FAST strict: wrong number of
                coefficients) or decodes to non-finite values. The reference FAST processor
                returns zeros there; use ``decode_with_validity`` for a validity mask instead.
        """
        check_layout(time_horizon, action_dim, self.horizon, self.action_dim)
        out = self.decode_with_validity(tokens, mode=mode, num_steps=num_steps)
        valid = np.atleast_1d(out.valid)
        if not valid.all():
            bad = [int(i) for i in np.flatnonzero(~valid)]
            shown = ", ".join(map(str, bad[:8])) + (", ..." if len(bad) > 8 else "")
            raise UndecodableTokensError(
                f"{len(bad)} of {len(valid)} {self.name} id sequences cannot be decoded (sequence {shown}): "
                f"{self._describe_invalid(tokens, bad, mode)}. decode_with_validity() returns a validity "
                f"mask instead of raising" + ("" if self.fixed_length else "; mode='relaxed' pads/truncates"),
                bad,
            )
        return out.actions

    def _describe_invalid(self, tokens: Tokens | ArrayLike, bad: list[int], mode: str) -> str:
        """Why the sequences ``bad`` of ``tokens`` do not decode (for the error of ``decode``)."""
        return "they decode to non-finite values"

    def prefix_decode(self, tokens: ArrayLike, k: int, *, num_steps: int = 1) -> np.ndarray:
        """Decode from the first ``k`` tokens only (ordered tokenizers)."""
        raise NotImplementedError(f"{self.name} tokens are not ordered; prefix_decode is for oat and catok")

    @abc.abstractmethod
    def save_pretrained(self, path: str | Path) -> Path:
        """Write the tokenizer folder atomically."""

    @classmethod
    @abc.abstractmethod
    def from_pretrained(cls, path: str | Path) -> ActionTokenizer:
        """Rebuild from a folder written by ``save_pretrained`` (bit-exact)."""

    # ---- shared helpers ------------------------------------------------------------------------
    def _require_fitted(self) -> QuantileNormalizer:
        if self.normalizer is None:
            raise RuntimeError(f"this {self.name} tokenizer is not fitted: call fit(train_chunks) first")
        return self.normalizer

    def _normalized_chunks(self, chunks: ArrayLike) -> tuple[np.ndarray, bool]:
        """Raw chunks -> (normalized float32 (B, H, D) in [-1, 1], was_batched), checked."""
        norm = self._require_fitted()
        x, _, batched = check_actions(chunks, self.horizon, self.action_dim)
        return norm.normalize(x).numpy(), batched

    def _raw(self, x_norm: np.ndarray | torch.Tensor) -> np.ndarray:
        """Normalized (B, H, D) -> raw units float32."""
        x = torch.as_tensor(np.asarray(x_norm, dtype=np.float32))
        return self._require_fitted().unnormalize(x).numpy()

    def _fixed_tokens(self, tokens: ArrayLike) -> tuple[torch.Tensor, bool]:
        ids, _, batched = check_tokens(tokens, self.num_tokens, self.vocab_size)
        return ids, batched

    def _decode_input(self, tokens: ArrayLike, mode: str, num_steps: int) -> tuple[torch.Tensor, bool]:
        """The checks of a fixed-length ``decode_with_validity``: mode, num_steps, fitted, ids in
        range; -> (int64 ids (B, K), was_batched)."""
        check_mode(mode)
        check_num_steps(num_steps)
        self._require_fitted()
        return self._fixed_tokens(tokens)

    def _fit_normalizer(self, train_chunks: np.ndarray) -> np.ndarray:
        """Check the training chunks, fit the normalizer on all their rows; -> normalized (N, H, D)."""
        x, _, _ = check_actions(train_chunks, self.horizon, self.action_dim)
        self.normalizer = QuantileNormalizer.fit(x.numpy().reshape(-1, self.action_dim))
        return self.normalizer.normalize(x).numpy()

    @staticmethod
    def _finish(actions: np.ndarray, valid: np.ndarray, batched: bool) -> DecodeOutput:
        valid = valid & np.isfinite(actions).all(axis=(1, 2))
        return DecodeOutput(actions, valid) if batched else DecodeOutput(actions[0], valid[0])

    def _base_config(self) -> dict[str, Any]:
        return {"tokenizer_type": self.name, "horizon": self.horizon, "action_dim": self.action_dim}

    def _held_out_mse(self, val_chunks: np.ndarray) -> float:
        """Normalized-space MSE of encode -> decode on raw chunks (N, H, D) (``fit_info["val_mse"]``)."""
        pred = self._normalized_chunks(self.decode(self.encode(val_chunks)))[0]
        return float(((pred - self._normalized_chunks(val_chunks)[0]) ** 2).mean())

    def _save_folder(self, path: str | Path, config: dict[str, Any],
                     write: Callable[[Path], None] | None = None) -> Path:
        """Write ``config.json`` (``_base_config`` + ``config``), ``normalizer.json`` and what
        ``write(tmp)`` adds, atomically."""
        norm = self._require_fitted()

        def write_all(tmp: Path) -> None:
            (tmp / CONFIG_NAME).write_text(json.dumps({**self._base_config(), **config}, indent=2) + "\n")
            if write is not None:
                write(tmp)
            norm.save(tmp / NORMALIZER_NAME)

        return atomic_write_dir(path, write_all)

    @classmethod
    def _open_folder(cls, path: str | Path, files: tuple[str, ...] = ()
                     ) -> tuple[Path, dict[str, Any], QuantileNormalizer]:
        """A folder written by ``_save_folder`` -> (path, its config, its normalizer), checked to be
        this class's (``tokenizer_type``) and to hold ``files``."""
        path = Path(path)
        cfg = read_config(path)
        expect_type(cfg, cls.name, path)
        require_files(path, (*files, NORMALIZER_NAME))
        return path, cfg, QuantileNormalizer.load(path / NORMALIZER_NAME)

    def __repr__(self) -> str:
        kind = "fixed" if self.fixed_length else "variable, at most"
        fitted = "" if self.normalizer is not None else ", not fitted"
        return (f"{type(self).__name__}(name={self.name!r}, horizon={self.horizon}, "
                f"action_dim={self.action_dim}, vocab_size={self.vocab_size}, "
                f"tokens={kind} {self.num_tokens}{fitted})")


class ConfigSizes:
    """``vocab_size`` and ``num_tokens`` read off ``self.config`` (the learned tokenizers)."""

    @property
    def vocab_size(self) -> int:
        return self.config.vocab_size

    @property
    def num_tokens(self) -> int:
        return self.config.num_tokens


def check_mode(mode: str) -> str:
    if mode not in DECODE_MODES:
        raise ValueError(f"mode must be one of {DECODE_MODES}, got {mode!r}")
    return mode


def check_num_steps(num_steps: int) -> int:
    if not isinstance(num_steps, int) or isinstance(num_steps, bool) or num_steps < 1:
        raise ValueError(f"num_steps must be a positive int, got {num_steps!r}")
    return num_steps


def check_prefix_length(k: int, num_tokens: int) -> int:
    if not isinstance(k, int | np.integer) or isinstance(k, bool) or not 0 <= k <= num_tokens:
        raise ValueError(f"prefix length k must be an int in [0, {num_tokens}], got {k!r}")
    return int(k)


# ---- the folder format ---------------------------------------------------------------------------
def read_config(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"tokenizer folder {str(path)!r} does not exist (or is not a folder)")
    if not (path / CONFIG_NAME).is_file():
        raise FileNotFoundError(f"tokenizer folder {str(path)!r} has no {CONFIG_NAME}")
    try:
        return json.loads((path / CONFIG_NAME).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path / CONFIG_NAME} is not valid JSON: {e}") from e


def expect_type(config: dict[str, Any], name: str, path: str | Path) -> None:
    if config.get("tokenizer_type") != name:
        raise ValueError(f"{Path(path) / CONFIG_NAME} has tokenizer_type={config.get('tokenizer_type')!r}, "
                         f"expected {name!r}")


def save_weights(module: torch.nn.Module, file: Path) -> None:
    """A module's state dict -> one safetensors file."""
    state = {k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}
    save_file(state, str(file), metadata={"format": "pt", "library": "catok"})


def load_weights(module: torch.nn.Module, file: Path, config_file: Path) -> None:
    """Load ``file`` into ``module`` strictly; a corrupt or mismatched file raises ValueError naming both."""
    try:
        module.load_state_dict(load_file(str(file)), strict=True)
    except (SafetensorError, OSError, RuntimeError) as e:
        raise ValueError(f"{file} is corrupted or does not match {config_file}: {e}") from e
