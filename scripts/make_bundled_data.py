"""Regenerate the bundled Meta-World MT10 demonstration datasets.

Writes ``src/catok/data/bundled/metaworld-mt10.npz``: 20 successful scripted-expert episodes for each
of the 10 MT10 tasks, seed 0, no action noise (catok ``.npz`` format version 1).

With ``--extra``, writes ``src/catok/data/bundled/metaworld-mt10-extra.npz`` instead: 100 more
episodes per task (seed 1, so other object and goal positions), actions, episode ends and task names
only (no states). They are training episodes for tokenizers (``catok train --extra-train
metaworld-mt10-extra``, the main job): the held-out episodes stay those of ``metaworld-mt10``.

Usage::

    PYTHONPATH=src python scripts/make_bundled_data.py [--workers 2] [--extra]

The result does not depend on ``--workers``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
BUNDLED_DIR = REPO_ROOT / "src" / "catok" / "data" / "bundled"
OUT_PATH = BUNDLED_DIR / "metaworld-mt10.npz"
EPISODES_PER_TASK = 20
SEED = 0
EXTRA_PATH = BUNDLED_DIR / "metaworld-mt10-extra.npz"
EXTRA_EPISODES_PER_TASK = 100
EXTRA_SEED = 1
EXTRA_KEYS = ("actions", "episode_ends", "task_names", "format_version")  # the states stay out
MAX_BYTES = 1_000_000
EXTRA_MAX_BYTES = 2_000_000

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
    parser.add_argument("--extra", action="store_true", help="write the extra training episodes instead")
    parser.add_argument("--out", type=Path, default=None, help="output file")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")

    per_task, seed, max_bytes = (EXTRA_EPISODES_PER_TASK, EXTRA_SEED, EXTRA_MAX_BYTES) if args.extra else (
        EPISODES_PER_TASK, SEED, MAX_BYTES)
    arrays, summary = generate_metaworld(
        "mt10", per_task, seed=seed, noise_std=0.0, workers=args.workers, progress=True
    )
    if args.extra:
        arrays = {k: v for k, v in arrays.items() if k in EXTRA_KEYS}
    path = save_npz(args.out or (EXTRA_PATH if args.extra else OUT_PATH), arrays)
    size = path.stat().st_size
    print(json.dumps(summary, indent=2))
    print(f"wrote {path} : {size} bytes ({size / 1e6:.3f} MB), {summary['total_steps']} steps")
    short = [t for t, s in summary.items() if isinstance(s, dict) and s["successes"] < per_task]
    if short:
        print(f"WARNING: tasks short of {per_task} episodes: {short}")
    if size >= max_bytes:
        print(f"ERROR: bundled file is not under {max_bytes} bytes")
    return 1 if short or size >= max_bytes else 0


if __name__ == "__main__":
    raise SystemExit(main())
