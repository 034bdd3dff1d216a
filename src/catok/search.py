"""Encode-time search: token ids chosen by what the decoder makes of them (beyond the paper).

The VQ encodes a chunk by the nearest codebook entry of each token's latent. That entry is the
closest in latent space, not necessarily the one whose decoding lies closest to the chunk. Since a
chunk is encoded once (a dataset is tokenized before a policy trains on it) while its ids are
decoded by whatever the policy emits, the encoder can afford to look further:

1. for every token position, take the ``candidates`` nearest entries of its latent (the nearest
   one, the plain VQ's choice, is always among them);
2. for each position in turn (a coordinate sweep, positions 1..K), decode the chunk with each
   candidate in that position and the current ids elsewhere, and keep the candidate whose 1-step
   decoding has the least squared error to the chunk;
3. repeat for ``sweeps`` sweeps.

The kept ids never reconstruct worse than the plain VQ's (the current id is always a candidate),
decoding is unchanged, and the ids stay valid codebook ids, so every downstream path (the
processor, a policy, anytime decoding) takes them as they are. A sweep costs ``K * candidates``
decodes per chunk. The order of the ids is not re-learned: a search can pick, for an early token,
a code the annealed decoder reads differently from its nearest, which is why the prefix error is
reported beside the full one (``benchmarks/encode_search.py``).
"""

from __future__ import annotations

import torch

from .model import CATokModel
from .quantizer import FactorizedVQ


def check_search(search: object) -> int:
    """``search`` as given to an encoder: 0 (off) or M >= 2 candidates per token; else ValueError."""
    if not isinstance(search, int) or isinstance(search, bool) or search < 0 or search == 1:
        raise ValueError(f"search must be 0 (off) or an int >= 2 (candidates per token), got {search!r}")
    return search


def candidate_ids(model: CATokModel, x: torch.Tensor, candidates: int) -> torch.Tensor:
    """Normalized chunks (B, H, D) -> (B, K, candidates) ids, nearest entry first."""
    quantizer = model.quantizer
    if not isinstance(quantizer, FactorizedVQ):
        raise ValueError(
            f"encode-time search needs the VQ codebook; this tokenizer's quantizer is "
            f"{model.config.quantizer.kind!r}"
        )
    if not 1 <= candidates <= quantizer.codebook_size:
        raise ValueError(f"candidates must be in [1, {quantizer.codebook_size}], got {candidates!r}")
    z = quantizer.project(model.encoder(x))  # (B, K, D')
    top = quantizer.scores(z.reshape(-1, z.shape[-1])).topk(candidates, dim=-1).indices  # nearest first
    return top.view(*z.shape[:2], candidates)


@torch.no_grad()
def search_ids(
    model: CATokModel, x: torch.Tensor, candidates: int = 4, sweeps: int = 1, num_steps: int = 1
) -> torch.Tensor:
    """Normalized chunks (B, H, D) -> (B, K) int64 ids chosen by decoded error (see the module)."""
    if not isinstance(sweeps, int) or isinstance(sweeps, bool) or sweeps < 1:
        raise ValueError(f"sweeps must be a positive int, got {sweeps!r}")
    cand = candidate_ids(model, x, candidates)  # (B, K, M)
    ids = cand[..., 0].clone()  # the plain VQ's ids
    if candidates == 1:
        return ids
    b, k, m = cand.shape
    rows = torch.arange(b, device=x.device)
    for _ in range(sweeps):
        for pos in range(k):
            trial = ids[:, None, :].expand(b, m, k).clone()  # (B, M, K)
            trial[:, :, pos] = cand[:, pos, :]
            rec = model.decode(trial.reshape(b * m, k), num_steps).view(b, m, *x.shape[1:])
            err = (rec - x[:, None]).pow(2).sum(dim=(2, 3))  # (B, M)
            current = (cand[:, pos, :] == ids[:, pos, None]).float().argmax(dim=1)  # (B,)
            best = err.argmin(dim=1)
            # a candidate replaces the current id only when it decodes strictly closer
            better = err[rows, best] < err[rows, current]
            ids[:, pos] = torch.where(better, cand[rows, pos, best], ids[:, pos])
    return ids
