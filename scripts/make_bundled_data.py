"""Regenerate the bundled Meta-World MT10 demonstration dataset.

Writes ``src/catok/data/bundled/metaworld-mt10.npz``: 20 successful scripted-expert episodes for each
of the 10 MT10 tasks, seed 0, no action noise (catok ``.npz`` format version 1).

Usage::

    PYTHONPATH=src python scripts/make_bundled_data.py [--workers 2]

The result does not depend on ``--workers``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
OUT_PATH = REPO_ROOT / "src" / "catok" / "data" / "bundled" / "metaworld-mt10.npz"
EPISODES_PER_TASK = 20
SEED = 0
MAX_BYTES = 1_000_000

try:
    from catok.data.metaworld import generate_metaworld, save_npz
except ImportError:  # running from a checkout without PYTHONPATH=src
    sys.path.insert(0, str(REPO_ROOT / "src"))
    from catok.data.metaworld import generate_metaworld, save_npz


def main(argv: list[str] | None = None) -> int:
    """Generate and write the bundled dataset.

    Args:
        argv: Command-line arguments (defaults to ``sys.argv[1:]``).

    Returns:
        Process exit status (1 if the file is not under 1 MB or some task fell short).
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=1, help="worker processes (result is identical)")
    parser.add_argument("--out", type=Path, default=OUT_PATH, help="output file")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")

    arrays, summary = generate_metaworld(
        "mt10", EPISODES_PER_TASK, seed=SEED, noise_std=0.0, workers=args.workers, progress=True
    )
    path = save_npz(args.out, arrays)
    size = path.stat().st_size
    print(json.dumps(summary, indent=2))
    print(f"wrote {path} : {size} bytes ({size / 1e6:.3f} MB), {summary['total_steps']} steps")
    short = [t for t, s in summary.items() if isinstance(s, dict) and s["successes"] < EPISODES_PER_TASK]
    if short:
        print(f"WARNING: tasks short of {EPISODES_PER_TASK} episodes: {short}")
    if size >= MAX_BYTES:
        print(f"ERROR: bundled file is not under {MAX_BYTES} bytes")
    return 1 if short or size >= MAX_BYTES else 0


if __name__ == "__main__":
    raise SystemExit(main())
