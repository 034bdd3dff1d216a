"""Tokenizers shipped inside the package, loaded by name.

``CATokTokenizer.from_pretrained("metaworld-mt10")`` and ``CATokProcessor.from_pretrained(...)``
look a name up here when it is not an existing folder: ``<this folder>/<name>/`` is a tokenizer
folder (``config.json``, ``model.safetensors``, ``normalizer.json``) written by
``CATokProcessor.save_pretrained`` (so it also carries ``processor_config.json``, the model card
``README.md`` and, when known, ``eval.json``). ``scripts/train_shipped.sh`` makes them.

An existing folder always wins over a shipped name of the same spelling.
"""

from __future__ import annotations

import difflib
from pathlib import Path

PRETRAINED_DIR = Path(__file__).resolve().parent
"""Where shipped tokenizer folders live (tests point it elsewhere)."""

_MARKER = "config.json"


def shipped_names() -> list[str]:
    """Names of the tokenizers shipped in this install, sorted (folders holding a config.json)."""
    root = Path(PRETRAINED_DIR)
    if not root.is_dir():
        return []
    return sorted(p.name for p in root.iterdir() if p.is_dir() and (p / _MARKER).is_file())


def resolve(name_or_path: str | Path) -> Path:
    """An existing folder as given, else the shipped folder of that name.

    Raises:
        FileNotFoundError: neither a folder nor a shipped name; the message suggests the nearest
            shipped name and lists them all.
    """
    path = Path(name_or_path)
    if path.is_dir():
        return path
    names = shipped_names()
    name = str(name_or_path)
    if name in names:
        return Path(PRETRAINED_DIR) / name
    if names:
        close = difflib.get_close_matches(name, names, n=1, cutoff=0.0)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        listing = f"Shipped tokenizers: {', '.join(names)}."
    else:
        hint = ""
        listing = "No tokenizers are shipped in this install (scripts/train_shipped.sh makes them)."
    raise FileNotFoundError(
        f"tokenizer folder {name!r} does not exist (or is not a folder), and it is not the name of a "
        f"shipped tokenizer.{hint} {listing}"
    )
