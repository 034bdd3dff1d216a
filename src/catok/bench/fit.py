"""Which tokenizers (``--tokenizers`` entries) and how each is fitted or loaded."""

from __future__ import annotations

import dataclasses
import json
import logging
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..baselines import ActionTokenizer, load_tokenizer, make_tokenizer, tokenizer_class
from ..presets import get_preset
from ..sizing import DEFAULT_PRESET, VOCAB_SIZES

logger = logging.getLogger(__name__)

FIT_INFO_NAME = "bench_fit.json"  # written next to a tokenizer saved by --save-tokenizers
_K_NAME = re.compile(r"catok-k(\d+)")


@dataclass(frozen=True)
class TokenizerSpec:
    """One entry of ``--tokenizers``.

    Attributes:
        name: the key of its results (``"fast"``, ``"catok-k8"``, ``"catok-2h"``).
        kind: registry name it is built from (``"catok"`` for ``catok-k8``); None when loaded.
        folder: a tokenizer folder to load instead of fitting (``name=FOLDER``).
        num_tokens: K of a ``catok-kN`` entry (the preset's K otherwise).
    """

    name: str
    kind: str | None
    folder: str | None = None
    num_tokens: int | None = None

    @property
    def learned(self) -> bool:
        return self.kind not in ("bin", "fast")


def parse_tokenizers(text: str | Sequence[str], sweep_k: Sequence[int] = (),
                     base_k: int | None = None) -> list[TokenizerSpec]:
    """``"bin,fast,catok-k8,catok-2h=runs/x"`` (+ ``sweep_k``) -> specs, in order.

    Entries are registry names (fitted here), ``catok-kN`` (CATok with K = N tokens) or
    ``name=FOLDER`` (loaded). ``sweep_k`` adds ``catok-kN`` for each N, except N = ``base_k`` when
    ``catok`` itself is listed (that run is the sweep's K = base_k point).
    """
    entries = [e.strip() for e in (text.split(",") if isinstance(text, str) else text) if e.strip()]
    if not entries:
        raise ValueError("no tokenizers given; expected e.g. 'bin,fast,oat,catok'")
    specs: list[TokenizerSpec] = []
    for entry in entries:
        name, sep, folder = entry.partition("=")
        name, folder = name.strip(), folder.strip()
        if sep:
            if not name or not folder:
                raise ValueError(f"tokenizer entry {entry!r}: write NAME=FOLDER, e.g. "
                                 f"catok=runs/core_curve/run")
            specs.append(TokenizerSpec(name, None, folder))
        elif m := _K_NAME.fullmatch(name):
            k = int(m.group(1))
            if k < 1:
                raise ValueError(f"tokenizer entry {entry!r}: K must be a positive int")
            specs.append(TokenizerSpec(name, "catok", None, k))
        else:
            tokenizer_class(name)  # raises "unknown tokenizer ... Did you mean ..."
            specs.append(TokenizerSpec(name, name))
    names = [s.name for s in specs]
    for k in sweep_k:
        k = int(k)
        if k < 1:
            raise ValueError(f"--sweep-k values must be positive ints, got {k}")
        if f"catok-k{k}" in names or (k == base_k and "catok" in names):
            continue
        specs.append(TokenizerSpec(f"catok-k{k}", "catok", None, k))
        names.append(f"catok-k{k}")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"tokenizer names must be unique, got {dup} more than once")
    return specs


def _json_file(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.is_file() else None


def build_and_fit(spec: TokenizerSpec, horizon: int, action_dim: int, train_chunks: np.ndarray, *,
                  budget_seconds: float | None, steps: int | None, seed: int, preset: str | None,
                  tokenizer_kwargs: dict[str, dict] | None = None, progress: bool = False,
                  sizing: tuple[np.ndarray, np.ndarray] | None = None,
                  codebook_size: int | str | None = None) -> tuple[ActionTokenizer, dict]:
    """Load (``name=FOLDER``) or build and fit one tokenizer; -> (tokenizer, fit record).

    ``preset`` None: CATok entries use the default preset, and those that name no K (``catok``,
    ``catok-b`` ...) have it chosen from the training chunks (``catok.sizing``), on the whole
    episodes ``sizing`` gives (``split.sizing_chunks``) where it is not None. ``codebook_size``: |C|
    of the CATok entries, or ``"auto"``: chosen with K where K is (``catok.sizing.VOCAB_SIZES``)."""
    if spec.folder is not None:
        tok = load_tokenizer(spec.folder)
        if (tok.horizon, tok.action_dim) != (horizon, action_dim):
            raise ValueError(f"{spec.folder} holds a tokenizer for H={tok.horizon}, D={tok.action_dim}; "
                             f"this benchmark uses H={horizon}, D={action_dim}")
        return tok, {"loaded_from": str(spec.folder), "fitted_here": False,
                     "fit": _json_file(Path(spec.folder) / FIT_INFO_NAME)}
    assert spec.kind is not None
    kwargs = dict((tokenizer_kwargs or {}).get(spec.name, (tokenizer_kwargs or {}).get(spec.kind, {})))
    fit_kwargs = {}
    if spec.kind.startswith("catok"):
        p = get_preset(preset or DEFAULT_PRESET)
        if preset is None and spec.num_tokens is None:
            fit_kwargs["num_tokens"] = "auto"
            if sizing is not None:
                fit_kwargs["sizing_chunks"] = sizing
        model = kwargs.pop("model_config", p.model)
        if spec.num_tokens is not None:
            model = model.with_num_tokens(spec.num_tokens)
        if codebook_size in (None, "auto") and fit_kwargs.get("num_tokens") == "auto":  # the default
            fit_kwargs["vocab_sizes"] = VOCAB_SIZES
        elif codebook_size not in (None, "auto"):
            if not str(codebook_size).isdigit() or int(codebook_size) < 2:
                raise ValueError(f"codebook_size must be an integer >= 2 or 'auto', got {codebook_size!r}")
            model = model.replace(quantizer=dataclasses.replace(model.quantizer, codebook_size=int(codebook_size)))
        kwargs.update(model_config=model, train_config=kwargs.get("train_config", p.train))
    tok = make_tokenizer(spec.kind, horizon, action_dim, **kwargs)
    logger.info("fitting %s on %d training chunks%s", spec.name, len(train_chunks),
                f" (budget {budget_seconds:.0f} s)" if spec.learned and budget_seconds else "")
    start = time.perf_counter()
    tok.fit(train_chunks, budget_seconds=budget_seconds if spec.learned else None,
            steps=steps if spec.learned else None, seed=seed, progress=progress, **fit_kwargs)
    info = getattr(tok, "fit_info", {}) if spec.learned else {}
    record = {"fitted_here": True, "seconds": time.perf_counter() - start,
              "steps": info.get("steps"), "train_loss": info.get("train_loss"),
              "budget_seconds": budget_seconds if spec.learned else None,
              "step_cap": steps if spec.learned else None}
    if spec.kind.startswith("catok"):
        record["preset"] = preset or f"{DEFAULT_PRESET}, K auto"
        if getattr(tok, "sizing", None) is not None:
            record["sizing"] = tok.sizing
    return tok, record


def describe(tok: ActionTokenizer) -> dict:
    out: dict = {"class": type(tok).__name__, "variant": tok.name, "fixed_length": tok.fixed_length,
                 "vocab_size": int(tok.vocab_size), "num_tokens_max": int(tok.num_tokens)}
    cfg, model = getattr(tok, "config", None), getattr(tok, "model", None)
    if hasattr(cfg, "width"):  # the learned tokenizers: OAT and CATok
        out["width"] = cfg.width
        if model is not None:
            out["parameters"] = int(sum(p.numel() for p in model.parameters()))
    if tok.name == "fast":
        out.update(scale=tok.scale, requested_vocab_size=tok.requested_vocab_size)
    return out


def training_record(fit: dict) -> dict | None:
    """How a tokenizer was trained: this run's fit record, or the one saved next to a loaded folder
    by ``--save-tokenizers`` (None when unknown, e.g. a folder from ``catok train``)."""
    return fit if fit.get("fitted_here") else fit.get("fit")

