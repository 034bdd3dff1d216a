"""What limits CATok on data unlike Meta-World: the VQ bottleneck against a continuous one, per kind.

For each data kind, the `small` preset's encoder and MMDiT decoder are trained as a one-pass
autoencoder (the decoder of ablation D: no flow, so nothing but the encoder, the bottleneck and
the decoder is measured) with the project's training loop (`catok.training.run_loop`), on the
episode split `catok train` makes, in one of these modes:

- ``vq``: the factorized VQ of the preset (|C| = 4096, code dim 16, EMA codebook, restarts);
- ``cont``: the same projections psi, l2-normalization and phi with the nearest-code step left
  out (a continuous bottleneck, a diagnostic: it cannot make tokens);
- ``vq+CHANGE``: the VQ with a change (``VQ_CHANGES``: no commitment loss, a 10x lower
  dead-code threshold, codebook EMA 0.9, no second assignment, code dim 4 or 8 without
  l2-normalization, |C| = 512, query embeddings initialized at scale 1, psi(q) standardized per
  dim over the batch before the l2-norm (``center``)); changes combine: ``vq+linq+center``;
- ``vq+NET`` or ``cont+NET``: a change of the networks (``NET_CHANGES``): ``linq``, the encoder's
  queries start from a linear read of the chunk (``EncoderConfig.linear_queries``, which the
  `small` preset now has on); ``constq``, the paper's constant queries (the preset before; the
  runs in bottleneck.md and bottleneck_vq.md were made with it, so ``vq+constq`` reproduces them).

Each mode may carry a learning rate (``vq@1e-3``). Every run records held-out MSE and VRR@0.02, the
MSE per action dim, and for ``vq`` the bottleneck's state: distinct codes per token position on the
held-out chunks, the mean distance between the positions' mean vectors (0 when every position
carries the same code: the K tokens then hold the information of one), and the mean distance of
psi(q) to its code.

    PYTHONPATH=src python benchmarks/bottleneck.py --steps 600 \
        --data metaworld-mt10,synthetic-joint,synthetic-teleop --modes vq,vq@1e-3,cont

Beside the trained runs, a linear yardstick needs no training: the held-out error of the best
linear code with n real numbers per chunk (PCA of the training chunks, n = K and 2K and 4K), to
tell how much independent detail a chunk of each kind carries.

Writes OUT.json (every run, with machine, threads, load average at start and end, steps, seeds and
versions) and OUT.md. Runs go two at a time on one thread each (``--jobs``); runs already in
OUT.json with the same steps, seed and preset are kept, not run again.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


# Changes of the VQ for ``vq+NAME`` modes: (quantizer fields, loss fields, query init scale).
VQ_CHANGES: dict[str, tuple[dict, dict, float | None]] = {
    "beta0": ({}, {"beta": 0.0}, None),
    "thresh_low": ({"dead_code_threshold": 0.003, "dead_code_reset_count": 0.0035}, {}, None),
    "ema09": ({"ema_decay": 0.9}, {}, None),
    "no_reassign": ({"reassign_after_update": False}, {}, None),
    "cd4_nol2": ({"code_dim": 4, "l2_normalize": False}, {}, None),
    "cd8_nol2": ({"code_dim": 8, "l2_normalize": False}, {}, None),
    "cb512": ({"codebook_size": 512}, {}, None),
    "queries1": ({}, {}, 1.0),
    "center": ({"center": True}, {}, None),
}


NET_CHANGES = ("linq", "constq")


def parse_mode(mode: str, default_lr: float) -> tuple[str, str | None, float]:
    """``vq``, ``cont``, ``vq+CHANGE[+CHANGE..]`` or ``cont+NET``, optionally ``@LR`` ->
    (kind, changes joined by "+", lr)."""
    spec, _, lr = mode.partition("@")
    kind, _, change = spec.partition("+")
    allowed = (*VQ_CHANGES, *NET_CHANGES) if kind == "vq" else NET_CHANGES
    if kind not in ("vq", "cont") or (change and any(c not in allowed for c in change.split("+"))):
        raise SystemExit(f"unknown mode {mode!r}: expected vq, cont, vq+CHANGE (CHANGE one of "
                         f"{', '.join(VQ_CHANGES)}) or vq/cont+NET (NET one of {', '.join(NET_CHANGES)}), "
                         "optionally @LR (vq@1e-3)")
    return kind, change or None, float(lr) if lr else default_lr


def run_one(args) -> dict:
    import torch

    torch.set_num_threads(args.threads)
    from catok import get_preset
    from catok.data import load_data
    from catok.data.episodes import ChunkDataset, split_data
    from catok.metrics import chunk_errors, machine_info
    from catok.model import CATokModel
    from catok.presets import ablation_config
    from catok.quantizer import VQOutput
    from catok.train import fit_normalizer, param_groups
    from catok.training import LoopConfig, run_loop

    preset = get_preset(args.preset)
    kind, change, lr = parse_mode(args.mode, preset.train.lr)
    data = load_data(args.data)
    cfg = ablation_config(preset.model.replace(action_dim=data.action_dim), "d")
    changes = change.split("+") if change else []
    query_scale = None
    for c in changes:
        if c in VQ_CHANGES:
            q_fields, loss_fields, scale = VQ_CHANGES[c]
            cfg = cfg.replace(quantizer=dataclasses.replace(cfg.quantizer, **q_fields),
                              loss=dataclasses.replace(cfg.loss, **loss_fields))
            query_scale = scale if scale is not None else query_scale
    if "linq" in changes or "constq" in changes:
        cfg = cfg.replace(encoder=dataclasses.replace(cfg.encoder, linear_queries="linq" in changes))
    split = split_data(data, 0.1, args.seed)
    norm = fit_normalizer(data, split.train, args.seed)
    train_ds = ChunkDataset(data, split.train, cfg.horizon)
    val_ds = ChunkDataset(data, split.val, cfg.horizon)
    pick = np.linspace(0, len(val_ds) - 1, min(512, len(val_ds))).astype(np.int64)
    x_val = norm.normalize(torch.from_numpy(val_ds.chunks(pick)))

    torch.manual_seed(args.seed)
    model = CATokModel(cfg)
    if query_scale is not None:
        with torch.no_grad():
            model.encoder.queries.normal_(0.0, query_scale)
    q = model.quantizer
    if kind == "cont":
        def continuous(latent):
            projected = q.project(latent)
            ids = torch.zeros(projected.shape[:-1], dtype=torch.long, device=projected.device)
            return VQOutput(q.proj_out(projected), ids, projected.new_zeros(()), projected)

        q.forward = continuous
    steps = args.steps
    loop = LoopConfig(steps=steps, lr=lr, warmup_steps=min(preset.train.warmup_steps, steps // 5),
                      log_every=10**9, save_every=10**9, seed=args.seed)

    def batch_fn(step, rng):
        return norm.normalize(torch.from_numpy(train_ds.sample(rng, preset.train.batch_size)))

    def loss_fn(m, x1):
        out = m(x1)
        return out.loss, out.metrics

    load0 = os.getloadavg()
    start = time.perf_counter()
    run_loop(model, param_groups(model, preset.train.weight_decay), batch_fn, loss_fn, loop, None,
             write_model=lambda folder: None, progress=False)
    seconds = time.perf_counter() - start
    model.eval()

    def reconstruct(x):
        """-> (one-pass reconstruction, psi(q), code ids or None for ``cont``)."""
        projected = q.project(model.encoder(x))  # (N, K, D')
        if kind == "cont":
            return model._direct(q.proj_out(projected)), projected, None
        ids = q.nearest(projected.reshape(-1, projected.shape[-1])).view(projected.shape[:2])
        return model._direct(q.lookup(ids)), projected, ids

    with torch.no_grad():
        rec, projected, ids = reconstruct(x_val)
        # The training error on 512 training chunks: is the network underfit, or does it not generalize?
        x_fit = norm.normalize(torch.from_numpy(train_ds.sample(np.random.default_rng(args.seed + 1), 512)))
        rec_fit = reconstruct(x_fit)[0]
    err = (rec - x_val).numpy()
    out = {
        "data": args.data,
        "spec": args.mode,
        "mode": kind,
        "change": change,
        "lr": lr,
        "seed": args.seed,
        "steps": steps,
        "seconds": seconds,
        "threads": args.threads,
        "loadavg_start": load0,
        "loadavg_end": os.getloadavg(),
        "val_episodes": [int(e) for e in split.val],
        "val_chunks": len(pick),
        "mse": float((err**2).mean()),
        "vrr_0.02": float((chunk_errors(rec.numpy(), x_val.numpy()) < 0.02).mean()),
        "mse_per_dim": [float(v) for v in (err**2).mean(axis=(0, 1))],
        "train_mse": float(((rec_fit - x_fit) ** 2).mean()),
        "var_per_dim": [float(v) for v in x_val.var(dim=(0, 1)).numpy()],
        "machine": machine_info(),
    }
    if kind == "vq":
        means = projected.mean(0)  # (K, D')
        out.update(
            codes_per_position=[int(len(torch.unique(ids[:, k]))) for k in range(ids.shape[1])],
            codes_total=int(len(torch.unique(ids))),
            position_separation=float(torch.cdist(means, means).mean()),
            quantization_distance=float((projected - q.codebook[ids]).norm(dim=-1).mean()),
        )
    return out


def linear_code(data_name: str, seed: int, horizon: int, sizes: tuple[int, ...]) -> dict:
    """Held-out MSE and VRR@0.02 of PCA codes with n real numbers per chunk (normalized units)."""
    import torch

    from catok.data import load_data
    from catok.data.episodes import ChunkDataset, split_data
    from catok.metrics import chunk_errors
    from catok.train import fit_normalizer

    data = load_data(data_name)
    split = split_data(data, 0.1, seed)
    norm = fit_normalizer(data, split.train, seed)
    flat = {}
    for part, eps in (("train", split.train), ("val", split.val)):
        ds = ChunkDataset(data, eps, horizon)
        chunks = torch.from_numpy(ds.chunks(np.arange(len(ds))))
        flat[part] = norm.normalize(chunks).numpy().astype(np.float64)
    xt, xv = (flat[k].reshape(len(flat[k]), -1) for k in ("train", "val"))
    mean = xt.mean(0)
    _, _, vt = np.linalg.svd(xt - mean, full_matrices=False)
    out = {}
    for n in sizes:
        basis = vt[:n]
        rec = ((xv - mean) @ basis.T @ basis + mean).reshape(flat["val"].shape)
        out[str(n)] = {"mse": float(((rec - flat["val"]) ** 2).mean()),
                       "vrr_0.02": float((chunk_errors(rec, flat["val"]) < 0.02).mean())}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--data", default="metaworld-mt10,synthetic-joint,synthetic-bimanual,synthetic-teleop,synthetic-small"
    )
    ap.add_argument("--modes", default="vq,vq@1e-3,cont")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--preset", default="small")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=str(RESULTS / "bottleneck"))
    ap.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--mode", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(run_one(args)))
        return

    datas, modes = args.data.split(","), args.modes.split(",")
    for m in modes:
        parse_mode(m, 0.0)
    out = Path(args.out)
    runs = []
    if out.with_suffix(".json").is_file():
        old = json.loads(out.with_suffix(".json").read_text())
        if (old["steps"], old["seed"], old["preset"]) == (args.steps, args.seed, args.preset):
            runs = [r for r in old["runs"] if r["data"] in datas and r["spec"] in modes]
    done = {(r["data"], r["spec"]) for r in runs}
    jobs = [(d, m) for d in datas for m in modes if (d, m) not in done]
    load_start = os.getloadavg()
    running = []
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    while jobs or running:
        while jobs and len(running) < args.jobs:
            d, m = jobs.pop(0)
            cmd = [sys.executable, __file__, "--one", "--data", d, "--mode", m, "--seed", str(args.seed),
                   "--steps", str(args.steps), "--preset", args.preset, "--threads", str(args.threads)]
            running.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env))
        time.sleep(1)
        for p in [p for p in running if p.poll() is not None]:
            running.remove(p)
            if p.returncode:
                raise SystemExit(f"a run failed: {' '.join(p.args)}")
            r = json.loads(p.stdout.read().strip().splitlines()[-1])
            runs.append(r)
            print(f"{r['data']} {r['spec']}: MSE {r['mse']:.4f} VRR@0.02 {r['vrr_0.02']:.3f}", flush=True)
    from catok import get_preset

    model = get_preset(args.preset).model
    k = model.num_tokens
    linear = {d: linear_code(d, args.seed, model.horizon, (k, 2 * k, 4 * k)) for d in datas}
    result = {"command": " ".join(sys.argv), "steps": args.steps, "seed": args.seed, "preset": args.preset,
              "loadavg_start": load_start, "loadavg_end": os.getloadavg(), "runs": runs,
              "linear_code": linear}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    out.with_suffix(".md").write_text(format_md(result, datas, modes) + "\n")


def format_md(result: dict, datas: list[str], modes: list[str]) -> str:
    runs = result["runs"]
    m0 = runs[0]["machine"]
    lines = [
        "# The bottleneck on each data kind (one-pass autoencoder, `benchmarks/bottleneck.py`)",
        "",
        f"`{result['preset']}` encoder and MMDiT decoder trained without flow (ablation D's decoder), "
        f"{result['steps']} steps, seed {result['seed']}, {runs[0]['threads']} thread per run, two runs "
        f"side by side; 1-minute load average {min(r['loadavg_start'][0] for r in runs):.2f} to "
        f"{max(r['loadavg_start'][0] for r in runs):.2f} at the runs' starts, "
        f"{min(r['loadavg_end'][0] for r in runs):.2f} to {max(r['loadavg_end'][0] for r in runs):.2f} "
        "at their ends. Held-out episodes (the split `catok train` makes). "
        "`cont` is a diagnostic continuous bottleneck (no nearest-code step). Position separation: the "
        "mean distance between the token positions' mean psi(q) on the unit sphere (0: every position "
        "carries the same code). Worst dim: the action dim with the largest MSE, and its share of the MSE. "
        "Train MSE: on 512 training chunks (underfitting when it is not below the held-out MSE).",
        "",
        "| data | mode | lr | MSE | train MSE | VRR@0.02 | worst dim (share) | codes per position (mean) | "
        "codes in all | position separation | distance to code |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for d in datas:
        for mode in modes:
            for r in runs:
                if r["data"] != d or r["spec"] != mode:
                    continue
                per = np.array(r["mse_per_dim"])
                w = int(per.argmax())
                vq = r["mode"] == "vq"
                name = r["spec"].partition("@")[0]
                lines.append(
                    f"| {d} | {name} | {r['lr']:g} | {r['mse']:.4f} | "
                    + (f"{r['train_mse']:.4f}" if "train_mse" in r else "-")
                    + f" | {r['vrr_0.02']:.3f} | "
                    f"{w} ({per[w] / per.sum():.0%}) | "
                    + (f"{np.mean(r['codes_per_position']):.0f} | {r['codes_total']} | "
                       f"{r['position_separation']:.3f} | {r['quantization_distance']:.3f} |" if vq
                       else "- | - | - | - |")
                )
    sizes = list(next(iter(result["linear_code"].values())))
    lines += ["", "The linear yardstick: held-out MSE / VRR@0.02 of the best linear code (PCA of the "
              "training chunks) with n real numbers per chunk.", "",
              "| data | " + " | ".join(f"n = {n}" for n in sizes) + " |", "|---|" + "---|" * len(sizes)]
    for d in datas:
        lc = result["linear_code"][d]
        cells = [f"{lc[n]['mse']:.4f} / {lc[n]['vrr_0.02']:.3f}" for n in sizes]
        lines.append(f"| {d} | " + " | ".join(cells) + " |")
    lines += ["", f"Machine: {m0['platform']}, {m0['cpu_count']} CPUs, torch {m0['torch']}, "
              f"python {m0['python']}."]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
