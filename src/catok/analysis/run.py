"""``catok analyze``: every probe on a CATok tokenizer folder, the paper's claims checked on them,
``analysis.json``, the figures and ``report.md``."""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np
import torch

from ..data.spec import display_source
from ..tokenizer import CATokTokenizer
from .entropy import entropy_probe
from .probes import catok_probes, token_embeddings_tsne

logger = logging.getLogger(__name__)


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
    from ..data.episodes import ChunkDataset, split_data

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

    from .._io import atomic_write_json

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

    def entropy_of(t) -> dict:
        return entropy_probe(t.encode, t.vocab_size, train_sub, val_sub, seeds, entropy_steps, reverse=True,
                             batch=entropy_batch)

    result["entropy"] = entropy_of(tok)
    steps.update()
    result.update(catok_probes(tok, x_val, num_steps, num_times, seed=seeds[0]))
    steps.update(3)
    result["tsne"] = token_embeddings_tsne(tok, x_val, seed=seeds[0])
    steps.update()
    for spec in compare:
        name, _, folder = spec.partition("=")
        other = _load_or_fit(name, folder, tok, train_chunks, val_chunks, budget_minutes)
        entry: dict = {"entropy": entropy_of(other)}
        if isinstance(other, CATokTokenizer):
            xv = other.normalizer.normalize(torch.from_numpy(val_sub))
            entry.update(catok_probes(other, xv, num_steps, num_times, seed=seeds[0]))
        elif other.supports_prefix:
            ids, target = other.encode(val_sub), other.normalizer.normalize(torch.from_numpy(val_sub))
            errs = {}
            for n in range(other.num_tokens + 1):
                rec = other.normalizer.normalize(torch.from_numpy(other.prefix_decode(ids, n)))
                errs[str(n)] = float(((rec - target) ** 2).mean())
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

    from .. import plots
    from .._io import atomic_write_json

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
    from ..baselines import load_tokenizer, make_tokenizer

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
