"""Why the quantizer l2-normalizes its factorized codes: the VQ-VAE variant (ablation D) of the
`tiny` preset overfitting six smooth chunks, with and without ``QuantizerConfig.l2_normalize``.

Usage: PYTHONPATH=src python benchmarks/l2_codes_ablation.py   (~1 minute on one core)
Prints MSE and the number of distinct token sequences after 100..400 steps for both settings.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from catok import get_preset
from catok.model import CATokModel
from catok.presets import ablation_config


def main() -> None:
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    t = np.linspace(0, 1, 20)[:, None]
    chunks = np.stack([np.sin(2 * np.pi * (f * t + p)) * 0.8 for f, p in rng.uniform(0.3, 1.5, (6, 2))])
    x = torch.tensor(
        np.repeat(chunks[..., :1], 4, axis=-1) * np.array([1.0, -0.5, 0.3, 0.9]), dtype=torch.float32
    )
    for l2 in (True, False):
        cfg = ablation_config(get_preset("tiny").model, "d")
        cfg = cfg.replace(quantizer=dataclasses.replace(cfg.quantizer, l2_normalize=l2))
        torch.manual_seed(0)
        model = CATokModel(cfg)
        opt = torch.optim.AdamW(model.parameters(), 3e-3)
        for step in range(1, 401):
            out = model.loss(x[torch.randint(0, 6, (32,))])
            opt.zero_grad()
            out.loss.backward()
            opt.step()
            if step % 100 == 0:
                model.eval()
                with torch.no_grad():
                    ids = model.encode(x)
                    mse = float(((model.decode(ids) - x) ** 2).mean())
                model.train()
                distinct = len({tuple(r) for r in ids.tolist()})
                print(f"l2_normalize={l2!s:5s} step {step}: MSE {mse:.4f}, distinct sequences {distinct}/6")


if __name__ == "__main__":
    main()
