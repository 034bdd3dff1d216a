"""Causality probes (paper Section 4.3, Figure 5; Appendix C, Figure 8).

- next-token entropy of a small action-only autoregressive transformer, forward and reversed,
  with the slope of H_k over the relative position and its 95% CI over seeds (Figure 5a);
- t-SNE of the quantized token embeddings coloured by slot (Figure 5b);
- prefix reconstruction: decode from the first n tokens, the rest zero embeddings (Figure 5c);
- donor-swap influence Delta(t): swap token k with another chunk's token k and measure the change
  of the velocity field at each flow time t (Figure 8a); with conditional annealing token k
  (0-indexed) is masked for t >= (k + 1) / K, so Delta must vanish exactly there;
- single-token removal: zero token k and measure the change of the decoded chunk per dim (Figure 8b).

Axes: N chunks, K tokens, T flow times, D action dims, H horizon.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .data.spec import display_source
from .tokenizer import CATokTokenizer

logger = logging.getLogger(__name__)


# ---- next-token entropy --------------------------------------------------------------------------
class TinyGPT(nn.Module):
    """Action-only causal transformer over token ids (+ BOS, + PAD for variable length)."""

    def __init__(self, vocab: int, max_len: int, width: int = 64, depth: int = 2, heads: int = 4) -> None:
        super().__init__()
        self.embed = nn.Embedding(vocab, width)
        self.pos = nn.Parameter(torch.randn(1, max_len, width) * 0.02)
        layer = nn.TransformerEncoderLayer(
            width, heads, 4 * width, dropout=0.0, batch_first=True, norm_first=True
        )
        self.blocks = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(width)
        self.head = nn.Linear(width, vocab)

    def forward(self, ids: torch.Tensor) -> torch.Tensor:
        """(B, L) -> logits (B, L, vocab)."""
        n = ids.shape[1]
        mask = torch.triu(torch.full((n, n), float("-inf")), diagonal=1)
        h = self.blocks(self.embed(ids) + self.pos[:, :n], mask=mask, is_causal=True)
        return self.head(self.norm(h))


def pad_sequences(
    seqs: Sequence[np.ndarray] | np.ndarray, pad: int, length: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Variable-length ids -> (N, L) padded array and (N, L) bool mask of real tokens.

    ``length`` fixes L (longer sequences are cut); by default L is the longest sequence.
    """
    if isinstance(seqs, np.ndarray) and seqs.ndim == 2 and (length is None or length == seqs.shape[1]):
        return seqs.astype(np.int64), np.ones(seqs.shape, bool)
    length = length or max(len(s) for s in seqs)
    out = np.full((len(seqs), length), pad, np.int64)
    mask = np.zeros((len(seqs), length), bool)
    for i, s in enumerate(seqs):
        s = np.asarray(s)[:length]
        out[i, : len(s)] = s
        mask[i, : len(s)] = True
    return out, mask


def next_token_entropy(
    train_ids: np.ndarray,
    train_mask: np.ndarray,
    test_ids: np.ndarray,
    test_mask: np.ndarray,
    vocab_size: int,
    seed: int,
    steps: int = 400,
    batch: int = 256,
    lr: float = 3e-3,
) -> dict[str, list[float]]:
    """Train a TinyGPT on (N, L) ids; per-position entropy and NLL of the next token on held-out ids.

    Position k's distribution is predicted from tokens < k (position 0 from BOS alone).
    """
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    bos, pad = vocab_size, vocab_size + 1
    length = train_ids.shape[1]
    model = TinyGPT(vocab_size + 2, length)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)

    def inputs(ids: np.ndarray, mask: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = np.where(mask, ids, pad)
        inp = np.concatenate([np.full((len(x), 1), bos), x[:, :-1]], axis=1)
        return torch.from_numpy(inp), torch.from_numpy(x), torch.from_numpy(mask)

    model.train()
    for _ in range(steps):
        idx = rng.integers(0, len(train_ids), size=min(batch, len(train_ids)))
        inp, tgt, m = inputs(train_ids[idx], train_mask[idx])
        logits = model(inp)[..., :vocab_size]  # never predict BOS/PAD
        loss = F.cross_entropy(logits[m], tgt[m])
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    model.eval()
    ent_sum, nll_sum, count = np.zeros(length), np.zeros(length), np.zeros(length)
    with torch.no_grad():
        for lo in range(0, len(test_ids), 1024):
            inp, tgt, m = inputs(test_ids[lo : lo + 1024], test_mask[lo : lo + 1024])
            logp = F.log_softmax(model(inp)[..., :vocab_size], dim=-1)  # (B, L, V)
            ent = -(logp.exp() * logp).sum(-1)  # (B, L)
            nll = -logp.gather(-1, tgt.clamp_max(vocab_size - 1)[..., None])[..., 0]
            mf = m.float()
            ent_sum += (ent * mf).sum(0).numpy()
            nll_sum += (nll * mf).sum(0).numpy()
            count += mf.sum(0).numpy()
    keep = count > 0
    return {"entropy": (ent_sum[keep] / count[keep]).tolist(), "nll": (nll_sum[keep] / count[keep]).tolist()}


def slope_ci(curves: Sequence[Sequence[float]]) -> dict[str, float]:
    """Least-squares slope of each curve over the relative position k / (L - 1) in [0, 1], then the
    mean and a 95% t-interval over the curves (seeds)."""
    slopes = []
    for c in curves:
        y = np.asarray(c, float)
        x = np.linspace(0, 1, len(y)) if len(y) > 1 else np.zeros(1)
        slopes.append(float(np.polyfit(x, y, 1)[0]) if len(y) > 1 else 0.0)
    n = len(slopes)
    mean = float(np.mean(slopes))
    if n > 1:
        from scipy.stats import t as student

        half = float(student.ppf(0.975, n - 1) * np.std(slopes, ddof=1) / math.sqrt(n))
    else:
        half = float("nan")
    return {"slope": mean, "ci95": [mean - half, mean + half], "per_seed": slopes}


# ---- CATok-internal probes -----------------------------------------------------------------------
@torch.no_grad()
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


# ---- the whole analysis --------------------------------------------------------------------------
def _split_chunks(
    data,
    horizon: int,
    saved: dict | None,
    val_fraction: float = 0.1,
    seed: int = 0,
    stride: int = 1,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """(train chunks, held-out chunks, the split's record).

    The tokenizer's own split (its ``split.json``) is used when its held-out ids fit ``data``.
    Training ids past the end of ``data`` (a tokenizer trained on ``data`` plus added episodes)
    are dropped, and the record counts them. When a held-out id does not fit (or nothing is left
    to train on) the seeded ``split_data`` takes over."""
    from .data.episodes import ChunkDataset, split_data

    n = data.num_episodes
    all_train = np.asarray(saved["train"] if saved else [], np.int64)
    val_eps = np.asarray(saved["val"] if saved else [], np.int64)
    train_eps = all_train[all_train < n]
    if val_eps.size and val_eps.max() < n and train_eps.size:
        record = {
            "from": "split.json",
            "seed": saved.get("seed"),
            "val_fraction": saved.get("val_fraction"),
            "train": train_eps.tolist(),
            "val": val_eps.tolist(),
            "train_ids_past_data": int(len(all_train) - len(train_eps)),
        }
    else:
        split = split_data(data, val_fraction, seed)
        train_eps, val_eps = split.train, split.val
        record = {"from": "split_data", **split.to_dict()}
    return (
        ChunkDataset(data, train_eps, horizon, stride).chunks(),
        ChunkDataset(data, val_eps, horizon, stride).chunks(),
        record,
    )


def _subsample(x: np.ndarray, n: int) -> np.ndarray:
    return x if len(x) <= n else x[np.linspace(0, len(x) - 1, n).astype(np.int64)]


def entropy_probe(
    encode,
    vocab_size: int,
    train_chunks: np.ndarray,
    test_chunks: np.ndarray,
    seeds: Sequence[int],
    steps: int,
    reverse: bool,
    batch: int = 128,
) -> dict:
    """Forward (and reversed) next-token entropy curves of one tokenizer, with slopes and CIs."""

    def ids_of(chunks, length=None):
        toks = encode(chunks)
        return pad_sequences(toks if isinstance(toks, np.ndarray) else list(toks), pad=0, length=length)

    tr, trm = ids_of(train_chunks)
    te, tem = ids_of(test_chunks, length=tr.shape[1])  # held-out positions beyond training's are cut
    out: dict = {}
    for direction in ("forward", "reverse") if reverse else ("forward",):
        if direction == "reverse":  # reverse each sequence's real tokens (padding stays at the end)
            tr, te = _reverse(tr, trm), _reverse(te, tem)
        runs = [
            next_token_entropy(tr, trm, te, tem, vocab_size, seed=s, steps=steps, batch=batch) for s in seeds
        ]
        ent = np.mean([r["entropy"] for r in runs], axis=0)
        out[direction] = ent.tolist()
        out[f"{direction}_nll"] = np.mean([r["nll"] for r in runs], axis=0).tolist()
        out[f"{direction}_slope"] = slope_ci([r["entropy"] for r in runs])
        out[f"{direction}_per_seed"] = [r["entropy"] for r in runs]
    out["tokens_per_chunk_max"] = int(tr.shape[1])
    return out


def _reverse(ids: np.ndarray, mask: np.ndarray) -> np.ndarray:
    out = ids.copy()
    for i in range(len(ids)):
        n = int(mask[i].sum())
        out[i, :n] = ids[i, :n][::-1]
    return out


def catok_probes(tok: CATokTokenizer, x_val: torch.Tensor, num_steps: int, num_times: int, seed: int) -> dict:
    return {
        "donor_swap": donor_swap_matrix(tok, x_val, num_times=num_times, seed=seed),
        "removal": removal_matrix(tok, x_val, num_steps=num_steps),
        "prefix": prefix_curve(tok, x_val, num_steps=num_steps),
    }


def analyze(
    tokenizer_dir: str,
    data,
    out_dir: str,
    compare: Sequence[str] = (),
    seeds: Sequence[int] = (0, 1, 2),
    entropy_steps: int = 300,
    entropy_batch: int = 128,
    max_chunks: int = 512,
    num_steps: int = 10,
    num_times: int = 32,
    budget_minutes: float = 2.0,
    progress: bool = True,
) -> dict:
    """Run every probe on a CATok tokenizer folder (and the entropy probe on ``compare``).

    ``compare`` entries are registry names fitted here on the same training episodes (``bin``,
    ``fast`` fit in seconds; ``oat``/``catok-b``/... train for ``budget_minutes``) or
    ``name=FOLDER`` for a tokenizer trained elsewhere. CATok-family folders also get the
    donor-swap, removal and prefix probes.
    """
    import json
    from pathlib import Path

    from tqdm.auto import tqdm

    from ._io import atomic_write_json

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tok = CATokTokenizer.from_pretrained(tokenizer_dir)
    if data.action_dim != tok.action_dim:
        raise ValueError(
            f"{data.source} has {data.action_dim}-D actions but the tokenizer expects {tok.action_dim}"
        )
    split_path = Path(tokenizer_dir) / "split.json"
    split = json.loads(split_path.read_text()) if split_path.is_file() else None
    train_chunks, val_chunks, split_record = _split_chunks(data, tok.horizon, split)
    train_sub, val_sub = _subsample(train_chunks, 8192), _subsample(val_chunks, max_chunks)
    x_val = tok.normalizer.normalize(torch.from_numpy(val_sub))
    result: dict = {
        "tokenizer": str(tokenizer_dir),
        "data": display_source(data.source),
        "seeds": list(seeds),
        "num_tokens": tok.num_tokens,
        "num_steps": num_steps,
        "val_chunks": len(val_sub),
        "split": split_record,
        "annealing": tok.config.decoder.conditional_annealing,
        "compare": {},
    }
    steps = tqdm(total=5 + len(compare), desc="analyze", disable=not progress)
    ent = entropy_probe(
        tok.encode,
        tok.vocab_size,
        train_sub,
        val_sub,
        seeds,
        entropy_steps,
        reverse=True,
        batch=entropy_batch,
    )
    result["entropy"] = ent
    steps.update()
    result.update(catok_probes(tok, x_val, num_steps, num_times, seed=seeds[0]))
    steps.update(3)
    result["tsne"] = token_embeddings_tsne(tok, x_val, seed=seeds[0])
    steps.update()
    for spec in compare:
        name, _, folder = spec.partition("=")
        other = _load_or_fit(name, folder, tok, train_chunks, val_chunks, budget_minutes)
        entry: dict = {
            "entropy": entropy_probe(
                other.encode,
                other.vocab_size,
                train_sub,
                val_sub,
                seeds,
                entropy_steps,
                reverse=True,
                batch=entropy_batch,
            )
        }
        inner = getattr(other, "tokenizer", other)
        if isinstance(inner, CATokTokenizer):
            xv = inner.normalizer.normalize(torch.from_numpy(val_sub))
            entry.update(catok_probes(inner, xv, num_steps, num_times, seed=seeds[0]))
        elif getattr(other, "supports_prefix", False):
            xv = val_sub
            errs = {}
            ids = other.encode(xv)
            for n in range(other.num_tokens + 1):
                rec = other.prefix_decode(ids, n)
                errs[str(n)] = float(
                    (
                        (
                            other.normalizer.normalize(torch.from_numpy(rec))
                            - other.normalizer.normalize(torch.from_numpy(xv))
                        )
                        ** 2
                    ).mean()
                )
            entry["prefix"] = {"error": errs}
        result["compare"][name] = entry
        steps.update()
    steps.close()
    atomic_write_json(out / "analysis.json", result)
    return render(out)


def render(out_dir) -> dict:
    """(Re)compute the claims and redraw the figures and report.md from ``analysis.json``."""
    import json
    from pathlib import Path

    from . import plots
    from ._io import atomic_write_json

    out = Path(out_dir)
    result = json.loads((out / "analysis.json").read_text())
    result["claims"] = claims(result)
    atomic_write_json(out / "analysis.json", result)
    figures = plots.analysis_figures(result, out)
    (out / "report.md").write_text(report_markdown(result, figures))
    return result


def _load_or_fit(
    name: str, folder: str, tok: CATokTokenizer, train_chunks, val_chunks, budget_minutes: float
):
    from .baselines import load_tokenizer, make_tokenizer

    if folder:
        return load_tokenizer(folder)
    other = make_tokenizer(name, horizon=tok.horizon, action_dim=tok.action_dim)
    logger.info("fitting %s on %d training chunks", name, len(train_chunks))
    return other.fit(train_chunks, val_chunks=val_chunks, budget_seconds=budget_minutes * 60)


def claims(result: dict) -> list[dict]:
    """Per claim of the paper: what was measured and whether this data supports it."""
    out = []
    fwd, rev = result["entropy"]["forward_slope"], result["entropy"]["reverse_slope"]
    out.append(
        {
            "claim": "CATok next-token entropy decreases along the sequence (Fig. 5a)",
            "measured": f"forward slope {fwd['slope']:.3f} nats, 95% CI "
            f"[{fwd['ci95'][0]:.3f}, {fwd['ci95'][1]:.3f}]",
            "supported": bool(fwd["ci95"][1] < 0),
        }
    )
    out.append(
        {
            "claim": "reversed, it increases (Fig. 5a)",
            "measured": f"reverse slope {rev['slope']:.3f}, 95% CI "
            f"[{rev['ci95'][0]:.3f}, {rev['ci95'][1]:.3f}]",
            "supported": bool(rev["ci95"][0] > 0),
        }
    )
    for name in ("fast", "bin"):
        if name in result["compare"]:
            other = result["compare"][name]["entropy"]["forward_slope"]
            out.append(
                {
                    "claim": f"CATok's entropy falls more steeply than {name.upper()}'s (Fig. 5a)",
                    "measured": f"{name} slope {other['slope']:.3f} vs CATok {fwd['slope']:.3f}",
                    "supported": bool(fwd["slope"] < other["slope"]),
                }
            )
    errs = [result["prefix"]["error"][str(n)] for n in range(result["num_tokens"] + 1)]
    mono = float(np.mean(np.diff(errs) <= 1e-9))
    out.append(
        {
            "claim": "more tokens, lower error: coarse-to-fine prefixes (Fig. 5c)",
            "measured": f"MSE {errs[0]:.4f} (0 tokens) -> {errs[len(errs) // 2]:.4f} (K/2) -> "
            f"{errs[-1]:.4f} (K); "
            f"{mono:.0%} of steps non-increasing",
            "supported": bool(errs[-1] < errs[0] and mono >= 0.8),
        }
    )
    ds = result["donor_swap"]
    out.append(
        {
            "claim": "token k acts only before t = k/K: triangular support of Delta(t) (Fig. 8a)",
            "measured": f"max outside the support {ds['max_outside_support']:.3g}, mean inside "
            f"{ds['mean_inside_support']:.3g}",
            "supported": bool(ds["triangular"] and ds["mean_inside_support"] > 0),
        }
    )
    rm = result["removal"]
    out.append(
        {
            "claim": "early tokens carry more of the chunk than late ones (Fig. 8b)",
            "measured": f"mean removal effect per token, slope over position {rm['slope']:.4f} "
            f"(first {rm['per_token'][0]:.4f}, last {rm['per_token'][-1]:.4f})",
            "supported": bool(rm["slope"] < 0),
        }
    )
    return out


def report_markdown(result: dict, figures: dict[str, str]) -> str:
    sp = result.get("split")
    held_out = ""
    if sp is not None:
        how = f"seeded split, seed {sp['seed']}"
        if sp["from"] == "split.json":
            how = "the tokenizer's `split.json`"
            if sp.get("train_ids_past_data"):
                how += f"; {sp['train_ids_past_data']} of its training episodes lie past this data"
        held_out = f" of {len(sp['val'])} held-out episodes ({how})"
    lines = [
        f"# Causality analysis of `{result['tokenizer']}`",
        "",
        f"Data: {result['data']}; {result['val_chunks']} held-out chunks{held_out}; "
        f"K = {result['num_tokens']}; "
        f"conditional annealing: {result['annealing']}; decoding with {result['num_steps']} flow steps; "
        f"entropy seeds {result['seeds']}.",
        "",
        "| claim | measured | supported here |",
        "|---|---|---|",
    ]
    for c in result["claims"]:
        lines.append(f"| {c['claim']} | {c['measured']} | {'yes' if c['supported'] else 'no'} |")
    if result["compare"]:
        lines += [
            "",
            "| tokenizer | forward entropy slope (95% CI) | reverse slope (95% CI) |",
            "|---|---|---|",
        ]
        rows = [("catok (this)", result["entropy"])] + [
            (k, v["entropy"]) for k, v in result["compare"].items()
        ]
        for name, e in rows:
            f, r = e["forward_slope"], e["reverse_slope"]
            lines.append(
                f"| {name} | {f['slope']:.3f} [{f['ci95'][0]:.3f}, {f['ci95'][1]:.3f}] | "
                f"{r['slope']:.3f} [{r['ci95'][0]:.3f}, {r['ci95'][1]:.3f}] |"
            )
        for name, v in result["compare"].items():
            if "donor_swap" in v:
                ds = v["donor_swap"]
                lines.append(
                    f"\n`{name}`: donor-swap max outside the annealing support "
                    f"{ds['max_outside_support']:.3g} "
                    f"(triangular: {ds['triangular']}); removal slope {v['removal']['slope']:.4f}."
                )
    lines += [
        "",
        "Slopes are least-squares fits of H_k over the relative position k/(L-1) in [0, 1] (nats), "
        "the interval a 95% t-interval over the seeds of the autoregressive probe.",
        "",
    ]
    for title, path in figures.items():
        lines += [f"## {title}", "", f"![{title}]({path})", ""]
    return "\n".join(lines)
