"""Write ``tests/golden/tiny_init.json``: token ids and decoded chunks of a seeded, untrained tiny model.

Regenerate only after an intentional change to the model's numerics (a new architecture, a changed
default in the ``tiny`` preset, a different initialisation), never to make a failing test pass
after a refactor that was meant to keep the numbers::

    .venv-test/bin/python tests/golden/make_golden.py

The model is the ``tiny`` preset built after ``torch.manual_seed(0)``, then every parameter is
moved by seeded noise and the codebook replaced by seeded unit vectors (adaLN-Zero starts the
decoder at a constant output, and a fresh codebook of near-zero entries makes ids hinge on tiny
distance gaps). No training is involved, so only changes to the architecture or the numerics
change these values. ``tests/test_numeric.py::test_golden_tiny_model`` compares against the file.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch
import torch.nn.functional as F

from catok import get_preset
from catok.model import CATokModel

GOLDEN_PATH = Path(__file__).with_name("tiny_init.json")
PRESET = "tiny"
BATCH = 6
DECODE_STEPS = (1, 4)


def golden_input(batch: int = BATCH, horizon: int = 20, action_dim: int = 4) -> torch.Tensor:
    """A fixed (B, H, D) batch of smooth trajectories in (-1, 1), computed without any RNG."""
    b = torch.arange(batch, dtype=torch.float64)[:, None, None]
    h = torch.arange(horizon, dtype=torch.float64)[None, :, None]
    d = torch.arange(action_dim, dtype=torch.float64)[None, None, :]
    x = 0.8 * torch.sin(0.15 * (d + 1) * h + 0.7 * b + 0.3 * d) * torch.cos(0.05 * b * h)
    return x.float()


def golden_model() -> CATokModel:
    """The seeded tiny model (eval mode), with non-degenerate weights and codebook."""
    torch.manual_seed(0)
    model = CATokModel(get_preset(PRESET).model).eval()
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for _, p in model.named_parameters():
            p.add_(torch.randn(p.shape, generator=gen) * 0.1)
        book = model.quantizer.codebook
        book.copy_(F.normalize(torch.randn(book.shape, generator=gen), dim=-1))
    return model


@torch.no_grad()
def golden_outputs(model: CATokModel | None = None) -> dict:
    """ids (B, K) and decoded chunks (B, H, D) for each of ``DECODE_STEPS``, as nested lists."""
    model = model or golden_model()
    x = golden_input(BATCH, model.config.horizon, model.config.action_dim)
    ids = model.encode(x)
    out = {"ids": ids.tolist()}
    for steps in DECODE_STEPS:
        out[f"decoded_steps{steps}"] = model.decode(ids, steps).double().tolist()
    return out


@torch.no_grad()
def id_margin(model: CATokModel) -> float:
    """Smallest gap between the nearest and second-nearest code distance over the golden batch."""
    x = golden_input(BATCH, model.config.horizon, model.config.action_dim)
    z = model.quantizer.project(model.encoder(x)).reshape(-1, model.config.quantizer.code_dim)
    dist = torch.cdist(z.double(), model.quantizer.codebook.double())
    two = dist.topk(2, dim=-1, largest=False).values
    return float((two[:, 1] - two[:, 0]).min())


def main() -> None:
    model = golden_model()
    record = {
        "preset": PRESET,
        "config": model.config.to_dict(),
        "torch": torch.__version__,
        "min_id_margin": id_margin(model),
        **golden_outputs(model),
    }
    if not math.isfinite(record["min_id_margin"]) or record["min_id_margin"] < 1e-4:
        raise SystemExit(f"ids too close to a tie to be a stable golden: margin {record['min_id_margin']}")
    GOLDEN_PATH.write_text(json.dumps(record) + "\n")
    print(f"wrote {GOLDEN_PATH} (min id margin {record['min_id_margin']:.3g})")


if __name__ == "__main__":
    main()
