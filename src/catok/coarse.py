"""The first k tokens of a CATok tokenizer as a tokenizer of its own (``CATokTokenizer.prefix``).

Beyond the paper (docs/recipe.md, "Coarse tokens first"). The default's linear code refines
successively (``QuantizerConfig.coarse_tokens``): its first tokens are a code of their own, the
rest add detail. A policy that models only those first tokens has fewer and more predictable ids
to generate per chunk; the same tokenizer folder, whole, still gives the precise chunk. This
view encodes to the first k ids and decodes them as ``prefix_decode`` does (the tokens after
them read as their grid's middle: the coarse cell).

Its folder is the tokenizer's folder plus ``prefix.json`` (``{"tokens": k}``):
``catok.baselines.load_tokenizer`` loads it as this view, ``CATokTokenizer.from_pretrained`` as
the whole tokenizer.

Axes: B batch, H horizon, D action dims, K the whole tokenizer's tokens, k the view's.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from ._io import atomic_write_dir
from .interface import ActionTokenizer, DecodeOutput, check_mode, check_num_steps, check_prefix_length
from .validation import ArrayLike

PREFIX_NAME = "prefix.json"


class PrefixTokenizer(ActionTokenizer):
    """The first ``k`` of a fitted ``CATokTokenizer``'s K tokens; ``base`` is the whole tokenizer."""

    fixed_length = True
    supports_prefix = True

    def __init__(self, base, k: int) -> None:
        if base.normalizer is None:
            raise RuntimeError("the tokenizer is not fitted: fit it before taking its prefix")
        if isinstance(k, bool) or not isinstance(k, int | np.integer) or not 1 <= k <= base.num_tokens:
            raise ValueError(f"a prefix of a {base.num_tokens}-token tokenizer has k in [1, "
                             f"{base.num_tokens}] tokens, got {k!r}")
        if getattr(base, "action_transform", None) is not None:
            raise ValueError("the prefix view decodes without the state: take it of a tokenizer without an "
                             "action transform")
        self.base, self.k = base, int(k)
        self.name = base.name
        self.horizon, self.action_dim, self.normalizer = base.horizon, base.action_dim, base.normalizer

    @property
    def vocab_size(self) -> int:
        return self.base.vocab_size

    @property
    def num_tokens(self) -> int:
        return self.k

    def fit(self, train_chunks, *, val_chunks=None, budget_seconds=None, steps=None, seed=0, progress=False):
        raise NotImplementedError("fit the whole tokenizer, then take its prefix (CATokTokenizer.prefix)")

    def encode(self, chunks: ArrayLike):
        ids = self.base.encode(chunks)
        return ids[..., : self.k]

    def _whole(self, tokens: ArrayLike) -> tuple[torch.Tensor, bool]:
        """k ids (B, k) or (k,) -> (B, K) with the tokens after them 0 (prefix_decode ignores them)."""
        ids, batched = self._fixed_tokens(tokens)
        pad = ids.new_zeros(ids.shape[0], self.base.num_tokens - self.k)
        return torch.cat([ids, pad], dim=1), batched

    def decode_with_validity(self, tokens: ArrayLike, *, mode: str = "strict", num_steps: int = 1
                             ) -> DecodeOutput:
        check_mode(mode)
        check_num_steps(num_steps)
        ids, batched = self._whole(tokens)
        x = self.base.prefix_decode(ids, self.k, num_steps=num_steps)
        return self._finish(x, np.ones(x.shape[0], bool), batched)

    def prefix_decode(self, tokens: ArrayLike, k: int, *, num_steps: int = 1) -> np.ndarray:
        k = check_prefix_length(k, self.k)
        ids, batched = self._whole(tokens)
        x = self.base.prefix_decode(ids, k, num_steps=num_steps)
        return x if batched else x[0]

    def save_pretrained(self, path: str | Path) -> Path:
        """The whole tokenizer's folder plus ``prefix.json``, written atomically."""

        def write(tmp: Path) -> None:
            self.base._write_files(tmp)
            (tmp / PREFIX_NAME).write_text(json.dumps({"tokens": self.k}) + "\n")

        return atomic_write_dir(path, write)

    @classmethod
    def from_pretrained(cls, path: str | Path) -> PrefixTokenizer:
        from .tokenizer import CATokTokenizer

        path = Path(path)
        try:
            k = json.loads((path / PREFIX_NAME).read_text())["tokens"]
        except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
            raise ValueError(f"{path / PREFIX_NAME} does not name the prefix's tokens: {e}") from e
        return cls(CATokTokenizer.from_pretrained(path), k)

    def __repr__(self) -> str:
        return f"PrefixTokenizer(first {self.k} of {self.base!r})"
