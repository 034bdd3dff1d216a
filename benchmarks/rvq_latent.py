"""Is the residual quantizer what limits a `kind="rvq"` tokenizer, or the networks around it?

For each trained tokenizer folder (its ``split.json`` names the held-out episodes) and its data,
on the held-out chunks with 1 flow step:

- the norm each residual stage leaves, relative to the latent's (``||r_s|| / ||z||``, mean);
- held-out MSE and VRR@0.02 decoded from the ids (the tokenizer as it is used), and decoded from
  the unquantized latents (every token's partial sum replaced by its latent ``z_g``): the gap is
  what the quantization costs, the rest is the encoder and decoder;
- how many distinct codes each token position uses.

    PYTHONPATH=src python benchmarks/rvq_latent.py \\
        --runs benchmarks/results/recipe_rvq.runs/work/synthetic-joint__rvq__s0:synthetic-joint \\
        --out benchmarks/results/rvq_latent

The folders are those ``benchmarks/recipe.py`` leaves in ``OUT.runs/work/`` (not committed: rerun
the recipe command first). Writes OUT.json and OUT.md.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from catok import flow, metrics  # noqa: E402
from catok.data import load_data  # noqa: E402
from catok.data.episodes import ChunkDataset  # noqa: E402
from catok.quantizer import ResidualVQ  # noqa: E402
from catok.tokenizer import CATokTokenizer  # noqa: E402


def diagnose(folder: Path, data_name: str) -> dict:
    tok = CATokTokenizer.from_pretrained(folder)
    model = tok.model.eval()
    q = model.quantizer
    if not isinstance(q, ResidualVQ):
        raise SystemExit(f"{folder}: quantizer kind {tok.config.quantizer.kind!r}, expected 'rvq'")
    data = load_data(data_name)
    val = np.asarray(json.loads((folder / "split.json").read_text())["val"], np.int64)
    x = tok.normalizer.normalize(torch.as_tensor(ChunkDataset(data, val, tok.horizon, 1).chunks(),
                                                 dtype=torch.float32))
    with torch.no_grad():
        z = q.latent(model.encoder(x))  # (N, G, D')
        ids, inputs = q.stages(z)  # (N, K), (N, K, D')
        last = inputs[:, -q.groups:] - q.codebook[ids[:, -q.groups:]]  # what the last stage leaves
        norm = z.norm(dim=-1)  # (N, G)
        left = torch.cat([inputs.view(len(x), q.num_stages, q.groups, -1), last[:, None]], dim=1)
        rel = (left.norm(dim=-1) / norm[:, None]).mean(dim=(0, 2))  # (S + 1,)
        coded = model.decode(ids, 1)
        tokens = q.proj_out(z.repeat(1, q.num_stages, 1))  # every partial sum replaced by z_g
        plain = flow.euler(lambda xx, t: model.decoder(xx, t, tokens), torch.zeros_like(x), 1)
        if tok.config.decode_clamp:
            plain = plain.clamp(-1.0, 1.0)
    rec = {name: metrics.reconstruction_metrics(p.numpy(), x.numpy()) for name, p in
           (("ids", coded), ("latent", plain))}
    return {
        "folder": str(folder.relative_to(ROOT)) if folder.is_relative_to(ROOT) else str(folder),
        "data": data_name, "num_chunks": int(len(x)), "groups": q.groups, "stages": q.num_stages,
        "code_dim": tok.config.quantizer.code_dim, "latent_norm": float(norm.mean()),
        "residual_left_per_stage": [float(v) for v in rel],
        "mse_ids": rec["ids"]["mse"], "vrr_ids": rec["ids"]["vrr"]["0.02"],
        "mse_latent": rec["latent"]["mse"], "vrr_latent": rec["latent"]["vrr"]["0.02"],
        "codes_per_position": [int(torch.unique(ids[:, k]).numel()) for k in range(ids.shape[1])],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", required=True, help="FOLDER:DATA,FOLDER:DATA,...")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "rvq_latent"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    load0 = os.getloadavg()
    rows = []
    for item in args.runs.split(","):
        folder, sep, data_name = item.rpartition(":")
        if not sep or not folder:
            raise SystemExit(f"--runs: expected FOLDER:DATA, got {item!r}")
        rows.append(diagnose(Path(folder).resolve(), data_name))
    report = {"command": "python benchmarks/rvq_latent.py " + " ".join(sys.argv[1:]), "threads": args.threads,
              "loadavg_start": load0, "loadavg_end": os.getloadavg(), "machine": metrics.machine_info(),
              "runs": rows}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
    lines = ["# What limits a residual-quantized tokenizer: the quantization or the networks", "",
             "Held-out chunks of each run's split.json, 1 flow step. `left after stage s`: mean "
             "||r_s|| / ||z||. `latent`: decoded from the unquantized latents instead of the ids.", "",
             "| run | data | latents x stages | left after stage 1 / K/2G / last | MSE ids | MSE latent | "
             "VRR@0.02 ids | VRR@0.02 latent |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        s = r["residual_left_per_stage"]
        lines.append(f"| {Path(r['folder']).name} | {r['data']} | {r['groups']} x {r['stages']} | "
                     f"{s[1]:.3f} / {s[len(s) // 2]:.4f} / {s[-1]:.4f} | {r['mse_ids']:.4f} | "
                     f"{r['mse_latent']:.4f} | {r['vrr_ids']:.3f} | {r['vrr_latent']:.3f} |")
    m = report["machine"]
    lines += ["", f"Load average {load0[0]:.2f} at the start, {report['loadavg_end'][0]:.2f} at the end; "
              f"{m['platform']}, torch {m['torch']}, catok {m.get('catok')}."]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
