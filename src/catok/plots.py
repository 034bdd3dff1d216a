"""Figures (PNG, matplotlib with the Agg backend): analysis and benchmark plots."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as e:  # pragma: no cover
        raise ImportError("plots need matplotlib: pip install 'catok[plots]'") from e
    return plt


def analysis_figures(result: dict, out: Path) -> dict[str, str]:
    """Write the causality-analysis figures into ``out``; -> {title: file name}."""
    plt = _plt()
    files: dict[str, str] = {}

    # Figure 5a: next-token entropy, forward and reversed
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=False)
    entries = [("catok", result["entropy"])] + [(k, v["entropy"]) for k, v in result["compare"].items()]
    for name, e in entries:
        for ax, key in zip(axes, ("forward", "reverse"), strict=True):
            y = np.asarray(e[key])
            ax.plot(
                np.linspace(0, 1, len(y)),
                y,
                marker="o",
                ms=3,
                label=f"{name} (slope {e[f'{key}_slope']['slope']:.2f})",
            )
    for ax, title in zip(axes, ("forward order", "reversed order"), strict=True):
        ax.set(
            title=f"next-token entropy, {title}", xlabel="relative position k / (L-1)", ylabel="H_k (nats)"
        )
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "entropy.png", dpi=120)
    plt.close(fig)
    files["Next-token entropy (Fig. 5a)"] = "entropy.png"

    # Figure 5b: t-SNE by slot
    ts = result["tsne"]
    xy, slot = np.asarray(ts["xy"]), np.asarray(ts["slot"])
    fig, ax = plt.subplots(figsize=(5.5, 4.8))
    sc = ax.scatter(xy[:, 0], xy[:, 1], c=slot, cmap="viridis", s=4)
    fig.colorbar(sc, ax=ax, label="token slot k")
    ax.set(
        title=f"t-SNE of token embeddings (silhouette by slot {ts['silhouette_by_slot']:.2f})",
        xticks=[],
        yticks=[],
    )
    fig.tight_layout()
    fig.savefig(out / "tsne.png", dpi=120)
    plt.close(fig)
    files["Token-space geometry (Fig. 5b)"] = "tsne.png"

    # Figure 5c: prefix reconstruction
    pr = result["prefix"]
    k = result["num_tokens"]
    target = np.asarray(pr["example"]["target"])  # (H, D)
    d = target.shape[1]
    ns = sorted({1, 2, 4, 8, k} & set(range(1, k + 1)))
    fig, axes = plt.subplots(2, d + 1, figsize=(3.2 * (d + 1), 6))
    errs = [
        (name, v["prefix"]["error"])
        for name, v in [("catok", result)] + list(result["compare"].items())
        if "prefix" in v
    ]
    for name, e in errs:
        axes[0, 0].plot([int(n) for n in e], list(e.values()), marker="o", ms=3, label=name)
    axes[0, 0].set(title="error vs tokens kept", xlabel="n", ylabel="MSE (normalized)", yscale="log")
    axes[0, 0].legend(fontsize=7)
    axes[1, 0].axis("off")
    cmap = plt.get_cmap("plasma")
    prev = np.zeros_like(target)
    for i, n in enumerate(ns):
        rec = np.asarray(pr["example"]["reconstruction"][str(n)])
        for j in range(d):
            axes[0, j + 1].plot(rec[:, j], color=cmap(i / max(len(ns) - 1, 1)), label=f"n={n}")
            axes[1, j + 1].plot(rec[:, j] - prev[:, j], color=cmap(i / max(len(ns) - 1, 1)))
        prev = rec
    for j in range(d):
        axes[0, j + 1].plot(target[:, j], "k--", label="target")
        axes[0, j + 1].set(title=f"dim {j}: prefix reconstructions", xlabel="t")
        axes[1, j + 1].set(title=f"dim {j}: increment of each prefix", xlabel="t")
    axes[0, 1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "prefix.png", dpi=110)
    plt.close(fig)
    files["Prefix reconstruction (Fig. 5c)"] = "prefix.png"

    # Figure 8a/8b: donor swap and removal (this tokenizer and CATok-family comparisons)
    family = [("catok", result)] + [(n, v) for n, v in result["compare"].items() if "donor_swap" in v]
    fig, axes = plt.subplots(2, len(family), figsize=(5 * len(family), 8), squeeze=False)
    for c, (name, v) in enumerate(family):
        ds = v["donor_swap"]
        mat = np.asarray(ds["matrix"])
        kk, tt = mat.shape
        im = axes[0, c].imshow(
            mat, aspect="auto", origin="upper", cmap="magma", extent=(0, 1, kk - 0.5, -0.5)
        )
        axes[0, c].plot((np.arange(kk) + 1) / kk, np.arange(kk), "c--", lw=1, label="t = (k+1)/K")
        axes[0, c].set(title=f"{name}: donor-swap influence Delta(t)", xlabel="flow time t", ylabel="token k")
        axes[0, c].legend(fontsize=7, loc="lower left")
        fig.colorbar(im, ax=axes[0, c])
        rm = np.asarray(v["removal"]["matrix"])
        im = axes[1, c].imshow(rm, aspect="auto", cmap="viridis")
        axes[1, c].set(title=f"{name}: single-token removal |change|", xlabel="action dim", ylabel="token k")
        fig.colorbar(im, ax=axes[1, c])
    fig.tight_layout()
    fig.savefig(out / "influence.png", dpi=110)
    plt.close(fig)
    files["Donor-swap influence and token removal (Fig. 8)"] = "influence.png"
    return files


def camera_frames(data, out: Path, per_episode: int = 4) -> Path:
    """One row per task of ``data.images``: frames spread over its first episode -> ``out`` (PNG)."""
    if data.images is None:
        raise ValueError(f"{data.source} has no images")
    plt = _plt()
    names = (
        [str(t) for t in data.task_names] if data.task_names is not None else ["episode"] * data.num_episodes
    )
    firsts = {}
    for e, t in enumerate(names):
        firsts.setdefault(t, e)
    starts = np.concatenate([[0], data.episode_ends[:-1]])
    fig, axes = plt.subplots(
        len(firsts), per_episode, figsize=(1.4 * per_episode, 1.4 * len(firsts)), squeeze=False
    )
    for row, (task, e) in enumerate(firsts.items()):
        rows = np.linspace(starts[e], data.episode_ends[e] - 1, per_episode).astype(int)
        for col, r in enumerate(rows):
            ax = axes[row, col]
            ax.imshow(np.asarray(data.images[r]))
            ax.set_xticks([])
            ax.set_yticks([])
            if col == 0:
                ax.set_ylabel(task.removesuffix("-v3"), fontsize=7)
            if row == 0:
                ax.set_title(f"{100 * col // max(per_episode - 1, 1)}% of episode", fontsize=7)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
