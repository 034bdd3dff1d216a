"""CATok-internal probes (paper Figure 5b-c; Appendix C, Figure 8).

- t-SNE of the quantized token embeddings coloured by slot (Figure 5b);
- prefix reconstruction: decode from the first n tokens, the rest zero embeddings (Figure 5c);
- donor-swap influence Delta(t): swap token k with another chunk's token k and measure the change
  of the velocity field at each flow time t (Figure 8a); with conditional annealing token k
  (0-indexed) is masked for t >= (k + 1) / K, so Delta must vanish exactly there;
- single-token removal: zero token k and measure the change of the decoded chunk per dim (Figure 8b).

Axes: N chunks, K tokens, T flow times, D action dims, H horizon.
"""

from __future__ import annotations

import numpy as np
import torch

from ..tokenizer import CATokTokenizer


def donor_swap_matrix(tok: CATokTokenizer, x_norm: torch.Tensor, num_times: int = 32, seed: int = 0) -> dict:
    """K x T matrix: mean over chunks of ||v(x_t, t, Q~ with token k from a donor) - v(x_t, t, Q~)||_2.

    x_t = (1 - t) x_0 + t x_1 on the real path (x_0 seeded noise, x_1 the chunk); donors are a
    random permutation of the chunks (a chunk is never its own donor when N > 1).
    """
    model = tok.model.eval()
    k_tokens = tok.num_tokens
    gen = torch.Generator().manual_seed(seed)
    ids = model.encode(x_norm)  # (N, K)
    n = len(ids)
    order = torch.randperm(n, generator=gen)
    perm = torch.empty_like(order)
    perm[order] = order.roll(1)  # a derangement: no chunk is its own donor (when N > 1)
    emb = model.quantizer.lookup(ids)  # (N, K, W)
    donor = model.quantizer.lookup(ids[perm])
    x0 = torch.randn(x_norm.shape, generator=gen)
    times = (torch.arange(num_times, dtype=torch.float32) + 0.5) / num_times
    mat = np.zeros((k_tokens, num_times))
    for j, t_val in enumerate(times):
        t = torch.full((n,), float(t_val))
        x_t = (1 - t_val) * x0 + t_val * x_norm
        base = model.decoder(x_t, t, emb)
        for k in range(k_tokens):
            swapped = emb.clone()
            swapped[:, k] = donor[:, k]
            diff = model.decoder(x_t, t, swapped) - base
            mat[k, j] = float(diff.flatten(1).norm(dim=1).mean())
    # token k (0-indexed) is masked for t >= (k + 1) / K under conditional annealing
    masked = times.numpy()[None, :] >= (np.arange(k_tokens)[:, None] + 1) / k_tokens
    outside = mat[masked]
    return {
        "matrix": mat.tolist(),
        "times": times.tolist(),
        "max_outside_support": float(outside.max()) if outside.size else 0.0,
        "mean_inside_support": float(mat[~masked].mean()) if (~masked).any() else 0.0,
        "triangular": bool(outside.size == 0 or outside.max() == 0.0),
    }


@torch.no_grad()
def removal_matrix(tok: CATokTokenizer, x_norm: torch.Tensor, num_steps: int) -> dict:
    """K x D matrix: mean |decode(all tokens) - decode(token k zeroed)| per action dim (normalized)."""
    model = tok.model.eval()
    ids = model.encode(x_norm)
    full = model.decode(ids, num_steps)
    mat = np.zeros((tok.num_tokens, tok.action_dim))
    for k in range(tok.num_tokens):
        keep = torch.ones_like(ids, dtype=torch.bool)
        keep[:, k] = False
        mat[k] = (model.decode(ids, num_steps, keep=keep) - full).abs().mean(dim=(0, 1)).numpy()
    per_token = mat.mean(1)
    slope = (
        float(np.polyfit(np.linspace(0, 1, len(per_token)), per_token, 1)[0]) if len(per_token) > 1 else 0.0
    )
    return {"matrix": mat.tolist(), "per_token": per_token.tolist(), "slope": slope}


@torch.no_grad()
def prefix_curve(tok: CATokTokenizer, x_norm: torch.Tensor, num_steps: int, example: int = 0) -> dict:
    """Error vs n (first n tokens kept, the rest zero embeddings) and one example's reconstructions."""
    model = tok.model.eval()
    ids = model.encode(x_norm)
    errors, examples = {}, {}
    for n in range(tok.num_tokens + 1):
        keep = torch.zeros_like(ids, dtype=torch.bool)
        keep[:, :n] = True
        rec = model.decode(ids, num_steps, keep=keep)
        errors[str(n)] = float(((rec - x_norm) ** 2).mean())
        examples[str(n)] = rec[example].numpy().round(5).tolist()
    return {
        "error": errors,
        "example": {"target": x_norm[example].numpy().round(5).tolist(), "reconstruction": examples},
    }


@torch.no_grad()
def token_embeddings_tsne(
    tok: CATokTokenizer, x_norm: torch.Tensor, seed: int = 0, max_chunks: int = 400
) -> dict:
    """2-D t-SNE (scikit-learn) of phi(e_c) for every token of up to ``max_chunks`` chunks."""
    from sklearn.manifold import TSNE
    from sklearn.metrics import silhouette_score

    model = tok.model.eval()
    x = x_norm[:max_chunks]
    ids = model.encode(x)
    emb = model.quantizer.lookup(ids).reshape(-1, tok.config.width).numpy()  # (N*K, W)
    slots = np.tile(np.arange(tok.num_tokens), len(x))
    perplexity = float(min(30.0, max(5.0, (len(emb) - 1) / 3.5)))
    xy = TSNE(n_components=2, perplexity=perplexity, init="pca", random_state=seed).fit_transform(emb)
    sil = float(silhouette_score(xy, slots)) if len(set(slots)) > 1 and len(xy) > len(set(slots)) else 0.0
    return {"xy": xy.round(3).tolist(), "slot": slots.tolist(), "silhouette_by_slot": sil}


def catok_probes(tok: CATokTokenizer, x_val: torch.Tensor, num_steps: int, num_times: int, seed: int) -> dict:
    return {
        "donor_swap": donor_swap_matrix(tok, x_val, num_times=num_times, seed=seed),
        "removal": removal_matrix(tok, x_val, num_steps=num_steps),
        "prefix": prefix_curve(tok, x_val, num_steps=num_steps),
    }
