"""Write ``tests/golden/shipped_ids.json``: the ids each shipped tokenizer gives fixed bundled chunks.

The same processor folder must give these ids bit for bit under every supported torch /
transformers pair (torch 2.13 + transformers 5 in the main environment, torch 2.10 + transformers
4.57 in LeRobot's); ``tests/test_processor.py::test_shipped_ids_match_the_golden_file`` checks it
in both. Regenerate only when a shipped tokenizer is retrained::

    PYTHONPATH=src python tests/golden/make_shipped_ids.py
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

GOLDEN_PATH = Path(__file__).with_name("shipped_ids.json")
STRIDE, COUNT = 131, 24  # chunks 0, 131, 262, ... of the bundled MT10 episodes, every chunk start


def golden_chunks() -> np.ndarray:
    """(COUNT, 20, 4) raw chunks of the bundled data."""
    from catok.data import load_data
    from catok.data.episodes import ChunkDataset

    ds = ChunkDataset(load_data("metaworld-mt10"), None, 20)
    return ds.chunks(np.arange(COUNT) * STRIDE)


def shipped_ids() -> dict[str, list[list[int]]]:
    from catok import CATokProcessor
    from catok.pretrained import shipped_names

    chunks = golden_chunks()
    return {name: CATokProcessor.from_pretrained(name)(chunks) for name in sorted(shipped_names())}


if __name__ == "__main__":
    GOLDEN_PATH.write_text(json.dumps({"stride": STRIDE, "count": COUNT, "ids": shipped_ids()}) + "\n")
    print(f"wrote {GOLDEN_PATH}")
