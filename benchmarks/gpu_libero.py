"""GPU figures of the paper-sized `libero` preset: training throughput and 1-step decode latency.

Measures, on the first CUDA device (or says plainly that there is none):

- training throughput of the `libero` preset (batch 512, width 256, 4 + 4 layers over the full
  H x D grid) in steps/s and chunks/s, over ``--steps`` steps after ``--warmup`` steps, on random
  normalized chunks (throughput does not depend on the data);
- decode latency with 1 flow step at batch 1 and 256 (median of ``--repeats`` timed calls, each
  synchronized), for a randomly initialized model (latency does not depend on the weights).

    python benchmarks/gpu_libero.py --out benchmarks/results/gpu_libero.json

Without a GPU it writes the file with ``"gpu": null`` and the reason, and exits 0.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import torch

from catok import get_preset
from catok.metrics import machine_info
from catok.model import CATokModel
from catok.train import param_groups

RESULTS = Path(__file__).resolve().parent / "results"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--out", default=str(RESULTS / "gpu_libero.json"))
    args = ap.parse_args()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    result: dict = {"preset": "libero", "machine": machine_info(), "loadavg_start": os.getloadavg()}
    if not torch.cuda.is_available():
        result.update(gpu=None, reason="no CUDA device on this machine; rerun this script where one is")
        out.write_text(json.dumps(result, indent=2) + "\n")
        print(result["reason"])
        return
    dev = torch.device("cuda")
    preset = get_preset("libero")
    cfg, tcfg = preset.model, preset.train
    torch.manual_seed(0)
    model = CATokModel(cfg).to(dev).train()
    opt = torch.optim.AdamW(param_groups(model, tcfg.weight_decay), lr=tcfg.lr, betas=tcfg.betas)
    x = torch.rand(tcfg.batch_size, cfg.horizon, cfg.action_dim, device=dev) * 2 - 1

    def step() -> None:
        loss = model.loss(x).loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), tcfg.grad_clip)
        opt.step()

    for _ in range(args.warmup):
        step()
    torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(args.steps):
        step()
    torch.cuda.synchronize()
    dt = time.perf_counter() - t0
    result["train"] = {"steps_per_s": args.steps / dt, "chunks_per_s": args.steps * tcfg.batch_size / dt,
                       "batch_size": tcfg.batch_size, "steps_timed": args.steps}
    model.eval()
    latency = {}
    with torch.inference_mode():
        for batch in (1, 256):
            ids = torch.randint(0, cfg.vocab_size, (batch, cfg.num_tokens), device=dev)
            for _ in range(5):
                model.decode(ids, 1)
            times = []
            for _ in range(args.repeats):
                torch.cuda.synchronize()
                t = time.perf_counter()
                model.decode(ids, 1)
                torch.cuda.synchronize()
                times.append(time.perf_counter() - t)
            latency[f"batch{batch}_ms"] = 1000 * statistics.median(times)
    result["decode_1step_latency"] = latency
    result["gpu"] = torch.cuda.get_device_name(0)
    result["loadavg_end"] = os.getloadavg()
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: result[k] for k in ("gpu", "train", "decode_1step_latency")}, indent=2))


if __name__ == "__main__":
    main()
