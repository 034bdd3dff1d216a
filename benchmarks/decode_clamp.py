"""What clamping decoded chunks to [-1, 1] (``CATokConfig.decode_clamp``) changes, on held-out data.

Every tokenizer is scored on the held-out episodes of its own ``split.json`` twice, on the same ids:
with the clamp and without it. The normalizer clips every chunk to [-1, 1], so the clamp can only
move a decoded value toward its ground truth; this measures by how much.

    python benchmarks/decode_clamp.py --tokenizers metaworld-mt10,metaworld-mt10-2h,metaworld-mt10-k8-2h \
        --out benchmarks/results/decode_clamp

Writes OUT.json (every tokenizer, 1 and 10 flow steps, machine and versions) and OUT.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from catok import metrics  # noqa: E402
from catok.data import load_data  # noqa: E402
from catok.data.episodes import ChunkDataset  # noqa: E402
from catok.pretrained import resolve  # noqa: E402
from catok.tokenizer import CATokTokenizer  # noqa: E402


def score(name: str, data_name: str, steps: tuple[int, ...]) -> dict:
    tok = CATokTokenizer.from_pretrained(name)
    folder = resolve(name)
    val = np.asarray(json.loads((folder / "split.json").read_text())["val"], np.int64)
    data = load_data(data_name)
    if val.max() >= data.num_episodes:
        raise SystemExit(f"{name}: its held-out ids run past the {data.num_episodes} episodes of {data_name}")
    chunks = ChunkDataset(data, val, tok.horizon, 1).chunks()
    x = tok.normalizer.normalize(torch.as_tensor(chunks, dtype=torch.float32))
    ids = tok.encode_normalized(x)
    saved = tok.model.config
    out = {"saved_decode_clamp": saved.decode_clamp, "num_chunks": int(len(chunks)), "val_episodes": len(val)}
    try:
        for n in steps:
            block = {}
            for clamp in (False, True):
                tok.model.config = saved.replace(decode_clamp=clamp)
                pred = tok.decode_normalized(ids, num_steps=n).numpy()
                rec = metrics.reconstruction_metrics(pred, x.numpy())
                if not clamp:
                    rec["share_outside"] = float((np.abs(pred) > 1).mean())
                block["clamp" if clamp else "no_clamp"] = rec
            out[f"steps{n}"] = block
    finally:
        tok.model.config = saved
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument(
        "--tokenizers", default="metaworld-mt10,metaworld-mt10-2h,metaworld-mt10-k8,metaworld-mt10-k8-2h"
    )
    p.add_argument("--data", default="metaworld-mt10")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "decode_clamp"))
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    steps = (1, 10)
    results = {name: score(name, args.data, steps) for name in args.tokenizers.split(",")}
    report = {
        "command": "python benchmarks/decode_clamp.py " + " ".join(sys.argv[1:]),
        "data": args.data,
        "threads": args.threads,
        "machine": metrics.machine_info(),
        "tokenizers": results,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
    lines = [
        "# Clamping decoded chunks to [-1, 1]: held-out MT10, the same ids with and without",
        "",
        "Each tokenizer on the held-out episodes of its own split.json. `saved` is what its config.json "
        "asks for (folders written before the option existed load with the clamp off).",
        "",
        "| tokenizer | saved | flow steps | values outside [-1, 1] | MSE without → with | "
        "VRR@0.02 without → with | VRR@0.005 without → with |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        for n in steps:
            a, b = r[f"steps{n}"]["no_clamp"], r[f"steps{n}"]["clamp"]
            lines.append(
                f"| {name} | {'on' if r['saved_decode_clamp'] else 'off'} | {n} | {a['share_outside']:.1%} | "
                f"{a['mse']:.5f} → {b['mse']:.5f} | {a['vrr']['0.02']:.3f} → {b['vrr']['0.02']:.3f} | "
                f"{a['vrr']['0.005']:.3f} → {b['vrr']['0.005']:.3f} |"
            )
    m = report["machine"]
    lines += ["", f"Machine: {m['platform']}, torch {m['torch']}, python {m['python']}, "
              f"catok {m.get('catok')}."]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
