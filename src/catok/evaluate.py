"""Evaluate a CATok tokenizer on held-out chunks: fidelity, compression, codebook, throughput."""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
import torch

from . import metrics
from .breakdown import error_breakdown
from .model import CATokModel
from .search import check_search
from .tokenizer import CATokTokenizer


def evaluate_tokenizer(
    tok: CATokTokenizer,
    chunks: np.ndarray,
    sigmas: Sequence[float] = metrics.SIGMAS,
    decode_steps: Sequence[int] = (1, 10),
    measure_speed: bool = True,
    search: int = 0,
    sweeps: int = 1,
) -> dict:
    """chunks: raw (N, H, D). Returns a JSON-ready dict (``steps{n}`` blocks per decode setting).

    ``search``: 0 for the VQ's nearest codes; M >= 2 encodes by encode-time search over M candidate
    codes per token (``catok.search``, ``sweeps`` passes); its settings and encode time are recorded.
    """
    check_search(search)
    x = tok.normalizer.normalize(torch.as_tensor(chunks, dtype=torch.float32))
    gt_norm = x.numpy()
    t0 = time.perf_counter()
    ids = tok.search_normalized(x, search, sweeps) if search else tok.encode_normalized(x)
    encode_seconds = time.perf_counter() - t0
    report: dict = {
        "num_chunks": int(len(chunks)),
        "horizon": tok.horizon,
        "action_dim": tok.action_dim,
        "num_tokens": tok.num_tokens,
        "vocab_size": tok.vocab_size,
        "cr": metrics.compression_rate(tok.horizon, tok.action_dim, tok.num_tokens),
        "codebook": metrics.codebook_stats(ids.numpy(), tok.vocab_size),
        "encode_search": {"candidates": search, "sweeps": sweeps} if search else None,
        "encode_seconds": encode_seconds,
        # chunks the linear code clipped: beyond its training range (None for the learned bottlenecks)
        "beyond_grid_chunks": tok.beyond_grid_count(x),
    }
    for steps in decode_steps:
        pred_norm = tok.decode_normalized(ids, num_steps=steps)
        block = metrics.reconstruction_metrics(pred_norm.numpy(), gt_norm, sigmas)
        if steps == decode_steps[0]:
            report["error_breakdown"] = error_breakdown(pred_norm.numpy(), gt_norm)
        raw_diff = tok.normalizer.unnormalize(pred_norm).numpy() - np.asarray(chunks, np.float64)
        block["mse_raw"] = float((raw_diff**2).mean())
        block["mae_raw"] = float(np.abs(raw_diff).mean())
        report[f"steps{steps}"] = block
    report["prefix"] = prefix_curve(tok, ids, gt_norm)
    first = report[f"steps{decode_steps[0]}"]
    report.update(
        mse=first["mse"],
        mae=first["mae"],
        vrr=first["vrr"],
        vrr_x_cr=first["vrr"].get("0.02", float("nan")) * report["cr"],
    )
    if measure_speed:
        report["throughput"] = measure_throughput(tok, gt_norm)
    report["machine"] = metrics.machine_info()
    return report


def prefix_curve(tok: CATokTokenizer, ids: torch.Tensor, gt_norm: np.ndarray) -> dict:
    """1-step decoding of the first k tokens (the rest zeroed), k = 1..K: MSE (normalized) and
    VRR@0.02 per k, whether the MSE falls with every token kept, and the coarse tokens (if any)."""
    mse, vrr = [], []
    for k in range(1, tok.num_tokens + 1):
        pred = torch.cat([tok.decode_with_zeroed_tail(p, k) for p in ids.split(tok.batch_size)]).numpy()
        m = metrics.reconstruction_metrics(pred, gt_norm, (0.02,))
        mse.append(m["mse"])
        vrr.append(m["vrr"]["0.02"])
    return {"mse": mse, "vrr@0.02": vrr, "falls_with_every_token": bool(np.all(np.diff(mse) < 0)),
            "coarse_tokens": tok.coarse_tokens}


def measure_throughput(tok: CATokTokenizer, x_norm: np.ndarray, batches: Sequence[int] = (1, 256)) -> dict:
    """Chunks/s of encode and decode (1 and 10 flow steps) at each batch size, raw-unit API included."""
    out: dict = {"threads": torch.get_num_threads()}
    reps = int(np.ceil(max(batches) / len(x_norm)))
    pool = np.concatenate([x_norm] * max(reps, 1))
    raw = tok.normalizer.unnormalize(torch.as_tensor(pool)).numpy()
    for b in batches:
        chunk = raw[:b]
        ids = tok.encode(chunk)
        out[f"encode_batch{b}"] = metrics.throughput(lambda c=chunk: tok.encode(c), b)
        for steps in (1, 10):
            out[f"decode_batch{b}_steps{steps}"] = metrics.throughput(
                lambda i=ids, s=steps: tok.decode(i, num_steps=s), b
            )
    return out


def format_report(report: dict) -> str:
    """A human-readable table of an ``evaluate_tokenizer`` report."""
    lines = [
        f"chunks: {report['num_chunks']}  H={report['horizon']} D={report['action_dim']} "
        f"K={report['num_tokens']} |C|={report['vocab_size']}  CR={report['cr']:.2f}",
        f"codebook: {report['codebook']['codes_used']} codes used, "
        f"perplexity {report['codebook']['perplexity']:.1f}",
    ]
    if report.get("encode_search"):
        es = report["encode_search"]
        lines.append(
            f"encoder: search over {es['candidates']} candidate codes per token, {es['sweeps']} sweep(s), "
            f"{report['encode_seconds']:.1f} s for all chunks"
        )
    sig = list(report["vrr"])
    lines.append("decode   " + "  ".join(["MSE(norm)", "MAE(norm)", "MSE(raw)"] + [f"VRR@{s}" for s in sig]))
    for key in [k for k in report if k.startswith("steps")]:
        b = report[key]
        vals = [f"{b['mse']:.5f}", f"{b['mae']:.5f}", f"{b['mse_raw']:.5f}"] + [
            f"{b['vrr'][s]:.3f}" for s in sig
        ]
        lines.append(f"{key:8s} " + "  ".join(f"{v:>9s}" for v in vals))
    lines.append(
        f"VRR x CR (sigma=0.02, {next(k for k in report if k.startswith('steps'))}): {report['vrr_x_cr']:.2f}"
    )
    pc = report.get("prefix")
    if pc:
        c = pc.get("coarse_tokens")
        shown = sorted({1, 2, 4, 8, 16, c or 1, len(pc["mse"])} & set(range(1, len(pc["mse"]) + 1)))
        lines.append("prefix (1 step) MSE: " + ", ".join(f"k={k} {pc['mse'][k - 1]:.2e}" for k in shown)
                     + ("; falls with every token" if pc["falls_with_every_token"] else
                        "; does not fall with every token") + (f"; the first {c} are a code of their own" if c else ""))
    eb = report.get("error_breakdown")
    if eb and eb["vrr"] < 1:
        parts = [
            f"{g} {r['share_of_misses']:.0%} (VRR {r['vrr']:.2f}, {r['share']:.0%} of chunks)"
            for g, r in sorted(eb["groups"].items(), key=lambda kv: -kv[1]["share_of_misses"])
        ]
        lines.append(f"misses of VRR@{metrics.sigma_key(eb['sigma'])} by chunk group: " + ", ".join(parts))
    if "throughput" in report:
        t = report["throughput"]
        lines.append(
            f"throughput (chunks/s, {t['threads']} threads): "
            + ", ".join(f"{k} {v:,.0f}" for k, v in t.items() if k != "threads")
        )
    return "\n".join(lines)


def validation_metrics(
    model: CATokModel, x_val: torch.Tensor, decode_steps: tuple[int, ...] = (1, 10)
) -> dict:
    """Held-out loss (fixed seed), MSE/VRR (normalized units) and codebook usage."""
    model.eval()
    with torch.no_grad():
        state = torch.get_rng_state()
        torch.manual_seed(12345)
        val_loss = float(model.loss(x_val).loss)
        torch.set_rng_state(state)
        ids = model.encode(x_val)
        out: dict = {
            "val_loss": val_loss,
            **{
                f"val_{k}": v
                for k, v in metrics.codebook_stats(ids.cpu().numpy(), model.config.vocab_size).items()
            },
        }
        for steps in decode_steps:
            rec = metrics.reconstruction_metrics(model.decode(ids, steps).cpu().numpy(), x_val.cpu().numpy())
            out[f"val_mse_steps{steps}"] = rec["mse"]
            out[f"val_vrr_steps{steps}"] = rec["vrr"]
        out["live_codes"] = int(
            (model.quantizer.ema_count >= model.config.quantizer.dead_code_threshold).sum()
        )
    model.train()
    return out


def _fit_mse(model: CATokModel, x: torch.Tensor) -> float:
    model.eval()
    with torch.no_grad():
        pred = model.decode(model.encode(x), 1)
    model.train()
    return float(((pred - x) ** 2).mean())
