"""FAST (Pertsch et al. 2025): DCT + scale + round + byte-level BPE, as its public processor does it.

Pipeline per chunk, in normalized units (quantile normalization, q01/q99 -> [-1, 1], clipped):
  x (H, D) -> DCT-II along time (scipy.fft, norm="ortho") -> x scale -> np.around -> minus min_token
  (the smallest rounded coefficient seen in training; values below it are clamped to 0) ->
  flattened row-major over [frequency, dim] (low frequencies first, dims interleaved) -> one
  character chr(v) per coefficient -> byte-level BPE ids (Hugging Face ``tokenizers``).
Decoding inverts each step: ids -> string -> ord(c) + min_token -> reshape (H, D) -> / scale ->
inverse DCT. In ``strict`` mode a string that is not exactly H * D characters long gives the
all-zeros chunk (in normalized units) and valid=False, as the reference processor does; in
``relaxed`` mode the coefficients are zero-padded or truncated to H * D, as lerobot does.

The BPE tokenizer is the one the reference builds with ``ByteLevelBPETokenizer``: a BPE model,
byte-level pre-tokenizer (no prefix space, GPT-2 split regex), byte-level decoder and
post-processor, trained with ``min_frequency=2``, no special tokens, ``max_token_length=10000`` and
the initial alphabet chr(0) .. chr(max_token - min_token). We assemble those same components from
``tokenizers`` directly instead of reaching into the wrapper's private ``_tokenizer``. Consequences
kept on purpose, because the reference has them:
  - characters >= 128 are two or more UTF-8 bytes, so one coefficient can take several tokens;
  - a byte never seen in training is silently dropped on encode (there is no unknown token), which
    makes that chunk undecodable in strict mode;
  - a sequence whose bytes are not valid UTF-8 decodes with U+FFFD replacement characters, and in
    strict mode such a string is still "valid" when its length is H * D (its coefficient is huge).
Raw units in and out: the normalizer wraps the pipeline like openpi/lerobot's Normalize/Unnormalize,
so the zeros fallback is the q01/q99 midpoint in raw units. That fallback is only visible through
``decode_with_validity`` (with valid=False); ``decode`` raises ``UndecodableTokensError`` naming the
sequences and their coefficient counts instead of handing back the made-up chunk.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.fft import dct, idct

from ..interface import ActionTokenizer, DecodeOutput, check_mode, check_num_steps
from ..normalize import QuantileNormalizer
from ..validation import ArrayLike

logger = logging.getLogger(__name__)

BPE_NAME = "bpe_tokenizer.json"
_SURROGATES = (0xD800, 0xDFFF)  # code points chr() makes but UTF-8 (and so `tokenizers`) cannot carry


def _build_bpe():
    """An untrained byte-level BPE tokenizer with the reference's components."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    tok.post_processor = processors.ByteLevel(trim_offsets=False)
    return tok


def _utf8_len(code_point: int) -> int:
    return 1 if code_point < 0x80 else 2 if code_point < 0x800 else 3 if code_point < 0x10000 else 4


class FASTTokenizer(ActionTokenizer):
    """FAST action tokenizer (variable length).

    Args:
        horizon, action_dim: H and D.
        scale: DCT coefficients are multiplied by it before rounding (10 in the reference).
        vocab_size: requested BPE vocabulary size (1024 in the reference). The trained vocabulary
            (``vocab_size`` after ``fit``) can differ: the trainer stops early when no pair occurs
            ``min_frequency`` times, and the initial alphabet is always kept whole.
        min_frequency: BPE merge threshold (2 in the reference).
    """

    name = "fast"
    fixed_length = False

    def __init__(self, horizon: int, action_dim: int, scale: float = 10.0, vocab_size: int = 1024,
                 min_frequency: int = 2) -> None:
        if not (isinstance(scale, int | float) and math.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be a positive number, got {scale!r}")
        if not isinstance(vocab_size, int) or vocab_size < 2:
            raise ValueError(f"vocab_size must be an int >= 2, got {vocab_size!r}")
        self.horizon, self.action_dim = int(horizon), int(action_dim)
        self.scale = float(scale)
        self.requested_vocab_size = vocab_size
        self.min_frequency = int(min_frequency)
        self.min_token: int | None = None
        self.max_token: int | None = None
        self.normalizer: QuantileNormalizer | None = None
        self._bpe = None

    # ---- sizes ---------------------------------------------------------------------------------
    @property
    def vocab_size(self) -> int:
        return self.requested_vocab_size if self._bpe is None else int(self._bpe.get_vocab_size())

    @property
    def num_tokens(self) -> int:
        """Upper bound on tokens per chunk: H * D coefficients x the UTF-8 bytes of the largest one.

        Orthonormal DCT of a column in [-1, 1]^H has |c| <= sqrt(H), so offset values stay below
        round(sqrt(H) * scale) - min_token; each BPE token covers at least one byte.
        """
        hd = self.horizon * self.action_dim
        if self.min_token is None:
            return hd
        top = max(self.max_token, round(math.sqrt(self.horizon) * self.scale)) - self.min_token
        return hd * _utf8_len(top)

    # ---- the DCT stage ---------------------------------------------------------------------------
    def _coefficients(self, x_norm: np.ndarray) -> np.ndarray:
        """(B, H, D) normalized -> (B, H*D) int64 rounded, scaled DCT coefficients, row-major [freq, dim]."""
        coef = dct(x_norm.astype(np.float64), axis=1, norm="ortho")  # (B, H, D) frequencies on axis 1
        return np.around(coef * self.scale).astype(np.int64).reshape(x_norm.shape[0], -1)

    def _strings(self, values: np.ndarray) -> list[str]:
        """(B, H*D) offset values >= 0 -> one string per chunk."""
        bad = ((values >= _SURROGATES[0]) & (values <= _SURROGATES[1])) | (values > 0x10FFFF)
        if bad.any():
            b, i = (int(j) for j in np.argwhere(bad)[0])
            raise ValueError(
                f"chunk {b}: DCT coefficient {i} maps to code point {int(values[b, i])}, which UTF-8 cannot "
                f"carry (surrogate range); scale={self.scale} is too large for these actions"
            )
        return ["".join(map(chr, row)) for row in values.tolist()]

    # ---- fit / encode / decode -----------------------------------------------------------------
    def fit(self, train_chunks: np.ndarray, *, val_chunks: np.ndarray | None = None,
            budget_seconds: float | None = None, steps: int | None = None, seed: int = 0,
            progress: bool = False) -> FASTTokenizer:
        """Fit the normalizer, find min_token/max_token and train the BPE on the training chunks."""
        from tokenizers import trainers

        coef = self._coefficients(self._fit_normalizer(train_chunks))  # (N, H*D)
        min_token, max_token = int(coef.min()), int(coef.max())
        span = max_token - min_token
        if span > self.requested_vocab_size:
            raise ValueError(
                f"vocab_size {self.requested_vocab_size} is too small for the {span} distinct "
                f"coefficient values at scale {self.scale} (the reference asserts the same); raise "
                f"vocab_size or lower the scale"
            )
        if span + 100 > self.requested_vocab_size:
            logger.warning("FAST: initial alphabet (%d) is almost as large as the vocab (%d); consider a "
                           "larger vocab_size", span, self.requested_vocab_size)
        strings = self._strings(coef - min_token)
        bpe = _build_bpe()
        trainer = trainers.BpeTrainer(
            vocab_size=self.requested_vocab_size, min_frequency=self.min_frequency, show_progress=progress,
            special_tokens=[], initial_alphabet=[chr(i) for i in range(span + 1)], max_token_length=10000,
        )
        bpe.train_from_iterator(strings, trainer=trainer)
        self._bpe, self.min_token, self.max_token = bpe, min_token, max_token
        return self

    def _require_bpe(self):
        self._require_fitted()
        if self._bpe is None:
            raise RuntimeError("this fast tokenizer is not fitted: call fit(train_chunks) first")
        return self._bpe

    def encode(self, chunks: ArrayLike) -> list[np.ndarray] | np.ndarray:
        """Raw chunks (B, H, D) -> list of B int64 id arrays (variable length); (H, D) -> one array."""
        bpe = self._require_bpe()
        x, batched = self._normalized_chunks(chunks)
        values = np.maximum(self._coefficients(x) - self.min_token, 0)  # (B, H*D), as the reference clamps
        ids = [np.asarray(e.ids, dtype=np.int64) for e in bpe.encode_batch(self._strings(values))]
        return ids if batched else ids[0]

    def decode_coefficients(self, tokens, *, mode: str = "strict"
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ids -> (scaled integer coefficients (B, H, D), valid (B,), decoded lengths (B,)); no IDCT."""
        check_mode(mode)
        bpe = self._require_bpe()
        seqs, _ = check_variable_tokens(tokens, self.vocab_size)
        return self._coefficients_from_ids(bpe, seqs, mode)

    def _coefficients_from_ids(self, bpe, seqs: list[np.ndarray], mode: str):
        texts = bpe.decode_batch([s.tolist() for s in seqs], skip_special_tokens=False)
        hd = self.horizon * self.action_dim
        coef = np.zeros((len(seqs), hd), np.int64)
        valid = np.zeros(len(seqs), bool)
        lengths = np.zeros(len(seqs), np.int64)
        for b, text in enumerate(texts):
            codes = np.frombuffer(text.encode("utf-32-le"), dtype=np.uint32)  # ord() of every character
            values = codes.astype(np.int64) + self.min_token
            lengths[b] = len(values)
            if len(values) == hd:
                coef[b], valid[b] = values, True
            elif mode == "relaxed":  # lerobot: truncate on the right, or pad with zero coefficients
                n = min(len(values), hd)
                coef[b, :n], valid[b] = values[:n], True
            # strict: a length mismatch leaves the all-zeros coefficients, as the reference does
        return coef.reshape(-1, self.horizon, self.action_dim), valid, lengths

    def decode_with_validity(self, tokens, *, mode: str = "strict", num_steps: int = 1) -> DecodeOutput:
        check_mode(mode)
        check_num_steps(num_steps)
        bpe = self._require_bpe()
        seqs, batched = check_variable_tokens(tokens, self.vocab_size)
        coef, valid, _ = self._coefficients_from_ids(bpe, seqs, mode)
        x_norm = idct(coef / self.scale, axis=1, norm="ortho")  # (B, H, D)
        return self._finish(self._raw(x_norm), valid, batched)

    def _describe_invalid(self, tokens, bad: list[int], mode: str) -> str:
        seqs, _ = check_variable_tokens(tokens, self.vocab_size)
        picked = [seqs[i] for i in bad[:4]]
        _, _, lengths = self._coefficients_from_ids(self._require_bpe(), picked, mode)
        found = ", ".join(f"sequence {i} gives {n}" for i, n in zip(bad, lengths.tolist(), strict=False))
        return (f"FAST needs exactly H x D = {self.horizon * self.action_dim} DCT coefficients per chunk; "
                f"{found}" + (", ..." if len(bad) > 4 else ""))

    # ---- persistence ---------------------------------------------------------------------------
    def save_pretrained(self, path: str | Path) -> Path:
        bpe = self._require_bpe()
        cfg = {"scale": self.scale, "vocab_size": self.requested_vocab_size,
               "min_frequency": self.min_frequency, "min_token": self.min_token, "max_token": self.max_token}
        return self._save_folder(path, cfg, lambda tmp: (tmp / BPE_NAME).write_text(bpe.to_str()))

    @classmethod
    def from_pretrained(cls, path: str | Path) -> FASTTokenizer:
        from tokenizers import Tokenizer

        path, cfg, norm = cls._open_folder(path, (BPE_NAME,))
        tok = cls(cfg["horizon"], cfg["action_dim"], cfg["scale"], cfg["vocab_size"], cfg["min_frequency"])
        tok.normalizer = norm
        tok.min_token, tok.max_token = int(cfg["min_token"]), int(cfg["max_token"])
        try:
            tok._bpe = Tokenizer.from_str((path / BPE_NAME).read_text())
        except Exception as e:  # tokenizers raises its own Exception type on malformed JSON
            raise ValueError(f"{path / BPE_NAME} is not a valid tokenizers file: {e}") from e
        return tok


def check_variable_tokens(tokens: Any, vocab_size: int) -> tuple[list[np.ndarray], bool]:
    """Variable-length ids -> (list of int64 1-D arrays, was_batched).

    A batch is a list/tuple of sequences or a 2-D integer array; one sequence is a 1-D integer
    array or a list of ints. Each id must lie in [0, vocab_size).
    """
    if isinstance(tokens, torch.Tensor):
        tokens = tokens.detach().cpu().numpy()
    if isinstance(tokens, np.ndarray):
        if tokens.ndim == 1:
            seqs, batched = [tokens], False
        elif tokens.ndim == 2:
            seqs, batched = list(tokens), True
        else:
            raise ValueError(f"tokens must be one sequence or a batch of sequences, got shape {tokens.shape}")
    elif isinstance(tokens, list | tuple):
        if len(tokens) and all(isinstance(t, int | np.integer) and not isinstance(t, bool) for t in tokens):
            seqs, batched = [np.asarray(tokens)], False
        else:
            seqs, batched = list(tokens), True
    else:
        raise TypeError(f"tokens must be a list of id sequences or an int array, got {type(tokens).__name__}")
    if not seqs:
        raise ValueError("tokens is an empty batch (B = 0); expected at least one sequence")
    out = []
    for b, seq in enumerate(seqs):
        if isinstance(seq, torch.Tensor):
            seq = seq.detach().cpu().numpy()
        arr = np.asarray(seq)
        if arr.size == 0:
            out.append(np.zeros(0, np.int64))
            continue
        if arr.ndim != 1:
            raise ValueError(f"token sequence {b} must be 1-D, got shape {arr.shape}")
        if arr.dtype == bool or not np.issubdtype(arr.dtype, np.integer):
            raise TypeError(f"token sequence {b} must hold integer ids, got dtype {arr.dtype}")
        arr = arr.astype(np.int64)
        bad = np.flatnonzero((arr < 0) | (arr >= vocab_size))
        if bad.size:
            raise ValueError(
                f"token id {int(arr[bad[0]])} at sequence {b}, position {int(bad[0])} is outside "
                f"[0, {vocab_size})"
            )
        out.append(arr)
    return out, batched
