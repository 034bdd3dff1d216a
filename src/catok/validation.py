"""Input checks shared by every tokenizer: bad user input -> ValueError/TypeError naming the value."""

from __future__ import annotations

import numpy as np
import torch

ArrayLike = np.ndarray | torch.Tensor


def as_tensor(x: ArrayLike, name: str) -> tuple[torch.Tensor, bool]:
    """-> (tensor, was_numpy). Lists are accepted as numpy."""
    if isinstance(x, torch.Tensor):
        return x, False
    if isinstance(x, np.ndarray | list | tuple):
        return torch.from_numpy(np.asarray(x)), True
    raise TypeError(f"{name} must be a numpy array or a torch tensor, got {type(x).__name__}")


def check_actions(actions: ArrayLike, horizon: int, action_dim: int) -> tuple[torch.Tensor, bool, bool]:
    """Validate raw action chunks. Returns (float32 tensor (B, H, D), was_numpy, was_batched)."""
    x, was_numpy = as_tensor(actions, "actions")
    if x.dtype == torch.bool or not (x.is_floating_point() or x.dtype in (torch.int32, torch.int64)):
        raise TypeError(f"actions must be floating point, got dtype {x.dtype}")
    batched = x.dim() == 3
    if x.dim() == 2:
        x = x[None]
    if x.dim() != 3:
        raise ValueError(f"actions must have shape [B, H, D] or [H, D], got {tuple(x.shape)}")
    if x.shape[0] == 0:
        raise ValueError("actions is an empty batch (B = 0); expected at least one chunk")
    if x.shape[1] != horizon or x.shape[2] != action_dim:
        raise ValueError(
            f"actions have horizon {x.shape[1]} and action dim {x.shape[2]} (shape {tuple(x.shape)}), "
            f"but this tokenizer expects horizon {horizon} and action dim {action_dim}"
        )
    x = x.float()
    bad = ~torch.isfinite(x)
    if bad.any():
        b, h, d = (int(i) for i in bad.nonzero()[0])
        raise ValueError(
            f"actions contain {int(bad.sum())} NaN/inf value(s); first at chunk {b}, timestep {h}, dim {d} "
            f"(value {float(x[b, h, d])})"
        )
    return x, was_numpy, batched


def check_tokens(tokens: ArrayLike, num_tokens: int, vocab_size: int) -> tuple[torch.Tensor, bool, bool]:
    """Validate fixed-length token ids. Returns (int64 tensor (B, K), was_numpy, was_batched)."""
    ids, was_numpy = as_tensor(tokens, "tokens")
    if ids.is_floating_point() or ids.is_complex() or ids.dtype == torch.bool:
        raise TypeError(f"tokens must be integer ids, got dtype {ids.dtype}")
    batched = ids.dim() == 2
    if ids.dim() == 1:
        ids = ids[None]
    if ids.dim() != 2:
        raise ValueError(f"tokens must have shape [B, K] or [K], got {tuple(ids.shape)}")
    if ids.shape[0] == 0:
        raise ValueError("tokens is an empty batch (B = 0); expected at least one sequence")
    if ids.shape[1] != num_tokens:
        raise ValueError(
            f"expected {num_tokens} tokens per chunk, got {ids.shape[1]} (shape {tuple(ids.shape)})"
        )
    ids = ids.long()
    out = (ids < 0) | (ids >= vocab_size)
    if out.any():
        b, k = (int(i) for i in out.nonzero()[0])
        raise ValueError(
            f"token id {int(ids[b, k])} at sequence {b}, position {k} is outside [0, {vocab_size})"
        )
    return ids, was_numpy, batched
