"""The bundled datasets' names and files, and their display names in reports."""

from __future__ import annotations

from pathlib import Path

BUNDLED_DIR = Path(__file__).parent / "bundled"
# metaworld-mt10-extra: 1000 more MT10 episodes (seed 1, actions only), for --extra-train.
BUNDLED = {"metaworld-mt10": BUNDLED_DIR / "metaworld-mt10.npz",
           "metaworld-mt10-extra": BUNDLED_DIR / "metaworld-mt10-extra.npz"}


def display_source(source: str) -> str:
    """A bundled dataset's name instead of its install path (for reports); other sources unchanged."""
    for name, path in BUNDLED.items():
        if str(source) == str(path):
            return name
    return str(source)
