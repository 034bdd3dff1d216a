"""Tokenizer metrics as the paper defines them (Appendix B) and throughput measurement.

VRR = fraction of chunks with ||A_pred - A_gt||_2 / H < sigma, the l2 norm over the whole [H, D]
chunk, in normalized units. CR = N_raw / N_token = H * D / tokens per chunk.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np
import torch

SIGMAS: tuple[float, ...] = (0.005, 0.01, 0.02, 0.05)


def sigma_key(sigma: float) -> str:
    return f"{sigma:g}"


def chunk_errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(B, H, D) x2 -> (B,) ||pred - gt||_2 / H per chunk."""
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    return np.sqrt(((pred - gt) ** 2).sum(axis=(1, 2))) / gt.shape[1]


def vrr(pred: np.ndarray, gt: np.ndarray, sigmas: Sequence[float] = SIGMAS) -> dict[str, float]:
    err = chunk_errors(pred, gt)
    return {sigma_key(s): float((err < s).mean()) for s in sigmas}


def reconstruction_metrics(pred: np.ndarray, gt: np.ndarray, sigmas: Sequence[float] = SIGMAS) -> dict:
    """MSE, MAE and VRR between predicted and ground-truth chunks (both normalized units)."""
    diff = np.asarray(pred, np.float64) - np.asarray(gt, np.float64)
    return {"mse": float((diff**2).mean()), "mae": float(np.abs(diff).mean()), "vrr": vrr(pred, gt, sigmas)}


def compression_rate(horizon: int, action_dim: int, tokens_per_chunk: float) -> float:
    return horizon * action_dim / tokens_per_chunk


def codebook_stats(indices: np.ndarray, codebook_size: int) -> dict[str, float]:
    counts = np.bincount(np.asarray(indices).reshape(-1), minlength=codebook_size).astype(np.float64)
    p = counts / counts.sum()
    nz = p[p > 0]
    return {
        "codes_used": int((counts > 0).sum()),
        "usage": float((counts > 0).mean()),
        "perplexity": float(np.exp(-(nz * np.log(nz)).sum())),
    }


def throughput(
    fn: Callable[[], object], batch: int, min_seconds: float = 0.5, max_repeats: int = 200
) -> float:
    """Items/s of ``fn`` (which processes ``batch`` items), after one warm-up call."""
    fn()
    n, start = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        elapsed = time.perf_counter() - start
        if elapsed >= min_seconds or n >= max_repeats:
            return batch * n / elapsed


def machine_info() -> dict:
    import os
    import platform

    info = {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
    }
    try:
        import catok

        info["catok"] = catok.__version__
    except ImportError:  # pragma: no cover
        pass
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    return info
