"""Resolve a data spec from the command line: a bundled name or a path (format from the file)."""

from __future__ import annotations

import difflib
from pathlib import Path

from .episodes import EpisodeData
from .npz import read_npz

BUNDLED_DIR = Path(__file__).parent / "bundled"
BUNDLED = {"metaworld-mt10": BUNDLED_DIR / "metaworld-mt10.npz"}


def load_data(spec: str | Path, check: bool = True) -> EpisodeData:
    """Load episodes from a bundled name (``metaworld-mt10``) or a path to a catok ``.npz`` file.

    Args:
        spec: the name or path.
        check: scan the actions for NaN/inf and raise naming the episode and step.
    """
    spec_str = str(spec)
    if spec_str in BUNDLED:
        data = read_npz(BUNDLED[spec_str])
    else:
        path = Path(spec_str)
        if not path.exists():
            close = difflib.get_close_matches(spec_str, BUNDLED, n=1)
            hint = f" Did you mean the bundled dataset {close[0]!r}?" if close else ""
            raise FileNotFoundError(
                f"data {spec_str!r} is neither a bundled dataset ({', '.join(BUNDLED)}) nor an existing path.{hint}"
            )
        if path.suffix == ".npz":
            data = read_npz(path)
        else:
            raise ValueError(f"{path}: unknown data format (expected a catok .npz file or a bundled name)")
    if check:
        data.check_finite()
    return data
