"""The registry of every tokenizer by name: BIN, FAST, OAT, CATok and its Table-3 ablations.

``make_tokenizer(name, H, D)`` gives an unfitted one (``fit`` it), ``load_tokenizer(folder)`` any
saved one, dispatching on the folder's ``config.json`` (``catok.interface``).
"""

from __future__ import annotations

import difflib
import importlib
from pathlib import Path
from typing import Any

from ..interface import CONFIG_NAME, ActionTokenizer, read_config

# name -> (module relative to this package, class, kwargs of its ``build``, description). Modules are
# imported on first use, so the optional dependencies of one baseline (tokenizers,
# vector-quantize-pytorch) are needed only when that baseline is used.
_REGISTRY: dict[str, tuple[str, str, dict[str, Any], str]] = {
    "bin": (".bin", "BinTokenizer", {}, "OpenVLA-style binning: 256 uniform bins per dim, H x D tokens"),
    "fast": (".fast", "FASTTokenizer", {}, "FAST: DCT + scale + round + byte-level BPE (variable length)"),
    "oat": (".oat", "OATTokenizer", {}, "OAT: register-token transformer + FSQ [8,5,5,5] + nested dropout"),
    "catok": ("..tokenizer", "CATokTokenizer", {"variant": "catok"}, "CATok (conditional annealing)"),
    "catok-b": ("..tokenizer", "CATokTokenizer", {"variant": "catok-b"},
                "CATok ablation B: no conditional annealing"),
    "catok-c": ("..tokenizer", "CATokTokenizer", {"variant": "catok-c"},
                "CATok ablation C: VQ-VAE + MMDiT decoder + random token masking"),
    "catok-d": ("..tokenizer", "CATokTokenizer", {"variant": "catok-d"},
                "CATok ablation D: VQ-VAE + MMDiT decoder"),
}

TOKENIZERS: dict[str, str] = {name: entry[3] for name, entry in _REGISTRY.items()}


def _unknown(name: str) -> ValueError:
    close = difflib.get_close_matches(str(name), _REGISTRY, n=1, cutoff=0.0)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    return ValueError(f"unknown tokenizer {name!r}.{hint} Available: {', '.join(_REGISTRY)}")


def tokenizer_class(name: str) -> type[ActionTokenizer]:
    if name not in _REGISTRY:
        raise _unknown(name)
    module, cls_name, _, _ = _REGISTRY[name]
    return getattr(importlib.import_module(module, __package__), cls_name)


def make_tokenizer(name: str, horizon: int, action_dim: int, **kwargs: Any) -> ActionTokenizer:
    """An unfitted tokenizer by registry name, e.g. ``make_tokenizer("fast", 20, 4, scale=10)``."""
    return tokenizer_class(name).build(horizon, action_dim, **{**_REGISTRY[name][2], **kwargs})


def load_tokenizer(path: str | Path) -> ActionTokenizer:
    """Load any tokenizer folder (or a shipped name, ``catok.pretrained``), dispatching on
    ``tokenizer_type`` in its config.json."""
    from ..pretrained import resolve

    path = resolve(path)
    config = read_config(path)
    name = config.get("tokenizer_type")
    if name is None and config.get("model_type") == "catok":
        name = "catok"  # a CATokTokenizer folder (its variant is read off the config)
    if name is None:
        raise ValueError(
            f"{path / CONFIG_NAME} names no tokenizer_type (expected one of {list(_REGISTRY)})"
        )
    from ..coarse import PREFIX_NAME, PrefixTokenizer

    if name == "catok" and (path / PREFIX_NAME).is_file():
        return PrefixTokenizer.from_pretrained(path)  # the first tokens of a CATok folder
    return tokenizer_class(name).from_pretrained(path)
