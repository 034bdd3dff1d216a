"""How far a *linear* code gets on each kind of action data: is the token budget or the networks the limit?

For each data set, on the split ``catok train`` makes (``val_fraction`` 0.1, seed 0) and the
normalizer it fits (q01/q99 of the training episodes), every held-out chunk of horizon 20 is coded:

- **continuous**: by its first n principal components (PCA fitted on the training chunks), for
  several n -- how many numbers per chunk a linear code needs to reach VRR@0.02 at all;
- **quantized**: by n = G x d principal components cut into G latents of d numbers, each latent
  coded in S = K / G residual stages by k-means codebooks of C entries fitted on the training
  chunks (one codebook per stage) -- a linear encoder and decoder with the tokenizer's own token
  budget (K tokens of C entries). The ``small-rvq`` preset is G = 4, d = 16, K = 16, C = 4096.

- **scalar-quantized**: the same principal components, each rounded on a uniform grid over its
  training range (``--scalar``: n components x b bits each; ``--scalar-bits``: a total of B bits,
  given greedily to the components where a bit removes the most training error, which is reverse
  water-filling). A grid covers every combination of the components' values, where a nearest-entry
  codebook covers only the combinations it was fitted on. 16 tokens of 4,096 entries are 192 bits.

Nothing is trained by gradient, so the figures do not depend on a time budget or on the machine.
They bound nothing strictly (a nonlinear code can beat a linear one), but where the linear code
with K tokens already reaches VRR@0.02, a tokenizer with the same budget is limited by its networks,
and where it does not, more tokens (or a nonlinear code) are needed.

    PYTHONPATH=src python benchmarks/linear_bound.py --out benchmarks/results/linear_bound

Writes OUT.json and OUT.md.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from catok import metrics  # noqa: E402
from catok.data import load_data  # noqa: E402
from catok.data.episodes import ChunkDataset, split_data  # noqa: E402
from catok.train import fit_normalizer  # noqa: E402

DATA = "synthetic-joint,synthetic-bimanual,synthetic-teleop,synthetic-small,metaworld-mt10"


def kmeans(x: torch.Tensor, k: int, iters: int, gen: torch.Generator) -> torch.Tensor:
    """Lloyd's k-means (k-means++-free: k distinct training points to start); (k, d) centres."""
    k = min(k, len(x))
    centres = x[torch.randperm(len(x), generator=gen)[:k]].clone()
    for _ in range(iters):
        assign = torch.cdist(x, centres).argmin(1)
        sums = torch.zeros_like(centres).index_add_(0, assign, x)
        counts = torch.bincount(assign, minlength=k).to(x.dtype)
        empty = counts == 0
        centres = torch.where(empty[:, None], centres, sums / counts.clamp(min=1)[:, None])
    return centres


def residual_code(train: torch.Tensor, val: torch.Tensor, stages: int, size: int, iters: int,
                  gen: torch.Generator) -> torch.Tensor:
    """Residual k-means of the (N, d) latents: the held-out latents' reconstruction (M, d)."""
    r_tr, r_va = train.clone(), val.clone()
    for _ in range(stages):
        c = kmeans(r_tr, size, iters, gen)
        r_tr = r_tr - c[torch.cdist(r_tr, c).argmin(1)]
        r_va = r_va - c[torch.cdist(r_va, c).argmin(1)]
    return val - r_va


def grid(z: np.ndarray, lo: np.ndarray, hi: np.ndarray, bits: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """(N, n) values -> the midpoints of their cells on 2^bits uniform cells over [lo, hi] per
    column (clipped to the range); a column with 0 bits becomes its training mean."""
    cells = np.exp2(bits.astype(np.float64))
    step = (hi - lo) / cells
    q = np.clip(np.floor((z - lo) / np.where(step > 0, step, 1.0)), 0, cells - 1)
    return np.where(bits > 0, lo + (q + 0.5) * step, mean)


def allocate(zt: np.ndarray, total: int, max_bits: int = 16) -> np.ndarray:
    """Greedy bit allocation over the columns of the training values: each round gives 1 to 4
    bits to the column whose training squared error falls most per bit."""
    n = zt.shape[1]
    lo, hi, mean = zt.min(0), zt.max(0), zt.mean(0)
    err = np.stack([((grid(zt, lo, hi, np.full(n, b), mean) - zt) ** 2).mean(0)
                    for b in range(max_bits + 1)], 1)  # (n, max_bits + 1)
    bits, left = np.zeros(n, dtype=np.int64), total
    while left > 0:
        best, arg = 0.0, None
        for i in range(n):
            for j in range(1, min(4, max_bits - bits[i], left) + 1):
                gain = (err[i, bits[i]] - err[i, bits[i] + j]) / j
                if gain > best:
                    best, arg = gain, (i, j)
        if arg is None:
            break
        bits[arg[0]] += arg[1]
        left -= arg[1]
    return bits


def spec_bits(spec: str) -> np.ndarray:
    """'32x6' (32 components of 6 bits) or '8x10+8x6+16x4' (in the order of the components'
    variance) -> the bits per component."""
    try:
        parts = [tuple(int(v) for v in part.split("x")) for part in spec.split("+")]
        if any(len(p) != 2 or p[0] < 1 or p[1] < 1 for p in parts):
            raise ValueError
    except ValueError:
        raise SystemExit(f"--scalar wants NxB or NxB+NxB+..., got {spec!r}") from None
    return np.concatenate([np.full(n, b) for n, b in parts])


def scalar_title(spec: str) -> str:
    bits = spec_bits(spec)
    if "+" not in spec:
        return f"PCA {len(bits)} on a grid, {bits[0]} bits each"
    return f"PCA {len(bits)} on a grid, {spec.replace('+', ' + ')} bits ({int(bits.sum())} in all)"


def score(rec: np.ndarray, gt: np.ndarray) -> dict:
    out = metrics.reconstruction_metrics(rec, gt)
    return {"mse": float(out["mse"]), "vrr": {k: float(v) for k, v in out["vrr"].items()}}


def one(name: str, ns: list[int], codes: list[tuple[int, int]], tokens: int, size: int, iters: int,
        seed: int, scalar: list[str] = (), scalar_bits: list[int] = ()) -> dict:
    data = load_data(name)
    split = split_data(data, 0.1, seed)
    norm = fit_normalizer(data, split.train, seed)
    tr = norm.normalize(torch.as_tensor(ChunkDataset(data, split.train, 20).chunks())).double()
    va = norm.normalize(torch.as_tensor(ChunkDataset(data, split.val, 20).chunks())).double()
    h, d = tr.shape[1:]
    xt, xv = tr.reshape(len(tr), -1), va.reshape(len(va), -1)
    mu = xt.mean(0)
    basis = torch.linalg.svd(xt - mu, full_matrices=False).Vh  # (H*D, H*D), rows by variance
    row = {"data": name, "action_dim": int(d), "train_chunks": len(tr), "val_chunks": len(va),
           "continuous": {}, "quantized": {}, "scalar": {}, "scalar_bits": {}}
    for n in ns:
        p = basis[:n]
        rec = ((xv - mu) @ p.T @ p + mu).reshape(va.shape)
        row["continuous"][str(n)] = score(rec.float().numpy(), va.float().numpy())
    zt_all, zv_all = ((xt - mu) @ basis.T).numpy(), ((xv - mu) @ basis.T).numpy()

    def decode(zq: np.ndarray) -> np.ndarray:
        full = np.zeros_like(zv_all)
        full[:, : zq.shape[1]] = zq
        return ((torch.as_tensor(full) @ basis + mu).reshape(va.shape)).float().numpy()

    lo, hi, mean = zt_all.min(0), zt_all.max(0), zt_all.mean(0)
    for spec in scalar:
        bits = spec_bits(spec)
        n = len(bits)
        zq = grid(zv_all[:, :n], lo[:n], hi[:n], bits, mean[:n])
        row["scalar"][spec] = score(decode(zq), va.float().numpy())
    for total in scalar_bits:
        bits = allocate(zt_all, total)
        zq = grid(zv_all, lo, hi, bits, mean)
        counts = {str(b): int((bits == b).sum()) for b in range(int(bits.max()), 0, -1) if (bits == b).any()}
        row["scalar_bits"][str(total)] = {**score(decode(zq), va.float().numpy()),
                                          "components": int((bits > 0).sum()), "max_bits": int(bits.max()),
                                          "bit_counts": counts}
    gen = torch.Generator().manual_seed(seed)
    for groups, width in codes:
        p = basis[: groups * width]
        zt, zv = ((xt - mu) @ p.T).float(), ((xv - mu) @ p.T).float()
        parts = [residual_code(zt[:, g * width:(g + 1) * width], zv[:, g * width:(g + 1) * width],
                               tokens // groups, size, iters, gen) for g in range(groups)]
        rec = (torch.cat(parts, 1).double() @ p + mu).reshape(va.shape)
        row["quantized"][f"{groups}x{width}"] = score(rec.float().numpy(), va.float().numpy())
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=DATA)
    ap.add_argument("--components", default="16,32,48,64,96,128")
    ap.add_argument("--codes", default="1x64,4x16", help="G x d latents for the quantized code")
    ap.add_argument("--scalar", default="16x12,32x6,64x3",
                    help="n x b: the first n components on a grid of 2^b cells each ('' for none)")
    ap.add_argument("--scalar-bits", default="192,384",
                    help="B: B bits given greedily over the components ('' for none)")
    ap.add_argument("--tokens", type=int, default=16)
    ap.add_argument("--codebook-size", type=int, default=4096)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "linear_bound"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    ns = [int(n) for n in args.components.split(",")]
    codes = [tuple(int(v) for v in c.split("x")) for c in args.codes.split(",") if c]
    scalar = [c for c in args.scalar.split(",") if c]
    for spec in scalar:
        spec_bits(spec)  # refuse a bad spec before any work
    scalar_bits = [int(b) for b in args.scalar_bits.split(",") if b]
    for g, _ in codes:
        if args.tokens % g:
            raise SystemExit(f"--tokens {args.tokens} is not divisible by the {g} latents of --codes")
    load0, t0 = os.getloadavg()[0], time.perf_counter()
    rows = [one(name, ns, codes, args.tokens, args.codebook_size, args.iters, args.seed, scalar, scalar_bits)
            for name in args.data.split(",")]
    result = {
        "what": "linear codes of held-out chunks: PCA with n numbers, PCA + residual k-means with "
                f"{args.tokens} tokens of {args.codebook_size} entries, and PCA on a uniform grid "
                "(n x b bits, or a total of bits allocated greedily)",
        "scalar": args.scalar, "scalar_bits": args.scalar_bits,
        "command": shlex.join(["python", "benchmarks/linear_bound.py", *sys.argv[1:]]),
        "tokens": args.tokens, "codebook_size": args.codebook_size, "kmeans_iters": args.iters,
        "seed": args.seed, "threads": args.threads, "load_average_start": load0,
        "load_average_end": os.getloadavg()[0], "seconds": time.perf_counter() - t0,
        "machine": metrics.machine_info(),
        "rows": rows,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    title = f"# Linear codes of the held-out chunks ({args.tokens} tokens of {args.codebook_size} entries)"
    lines = [title, "",
             f"`{result['command']}` (seed {args.seed}, {args.threads} threads, load average "
             f"{load0:.2f} -> {result['load_average_end']:.2f}, {result['seconds']:.0f} s). "
             "VRR@0.02 / MSE on the held-out episodes of the split `catok train` makes.", "",
             "| data | D | " + " | ".join(
                 [f"PCA {n}" for n in ns] + [f"PCA + RVQ {g}x{w}" for g, w in codes]
                 + [scalar_title(spec) for spec in scalar]
                 + [f"PCA, {t} bits allocated" for t in scalar_bits]) + " |",
             "|---|---|" + "---|" * (len(ns) + len(codes) + len(scalar) + len(scalar_bits))]
    def cell(m: dict) -> str:
        return f"{m['vrr']['0.02']:.3f} / {m['mse']:.1e}"

    for r in rows:
        cells = [cell(r["continuous"][str(n)]) for n in ns]
        cells += [cell(r["quantized"][f"{g}x{w}"]) for g, w in codes]
        cells += [cell(r["scalar"][spec]) for spec in scalar]
        cells += [cell(r["scalar_bits"][str(t)]) + f" ({r['scalar_bits'][str(t)]['components']} components)"
                  for t in scalar_bits]
        lines.append(f"| {r['data']} | {r['action_dim']} | " + " | ".join(cells) + " |")
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
