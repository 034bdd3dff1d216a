"""The benchmark's figures (PNG) and ``results.md``, drawn from the results dict alone."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..baselines import DECODE_MODES
from ..breakdown import breakdown_markdown
from .corruption import CORRUPTIONS
from .fit import training_record


def bench_figures(result: dict, out: Path) -> dict[str, str]:
    """Write the benchmark figures (PNG) into ``out``; -> {title: file name}."""
    from ..plots import _plt

    plt = _plt()
    toks = result["tokenizers"]
    names = list(toks)
    files: dict[str, str] = {}
    colors = {n: plt.get_cmap("tab10")(i % 10) for i, n in enumerate(names)}

    def save(fig, name: str, title: str) -> None:
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        files[title] = name

    # VRR vs sigma (Fig. 6a)
    fig, ax = plt.subplots(figsize=(6, 4))
    for n in names:
        sig = sorted(toks[n]["vrr"], key=float)
        ax.plot([float(s) for s in sig], [toks[n]["vrr"][s] for s in sig], marker="o", color=colors[n],
                label=n)
    ax.set(xscale="log", xlabel="sigma (normalized units)", ylabel="VRR", title="VRR vs sigma",
           ylim=(-0.02, 1.02))
    ax.legend(fontsize=7)
    save(fig, "vrr_sigma.png", "VRR vs sigma (Fig. 6a)")

    # VRR x CR bars (Fig. 6c)
    fig, ax = plt.subplots(figsize=(max(5, 0.8 * len(names)), 3.8))
    ax.bar(names, [toks[n]["vrr_x_cr"] for n in names], color=[colors[n] for n in names])
    for i, n in enumerate(names):
        ax.text(i, toks[n]["vrr_x_cr"], f"{toks[n]['vrr_x_cr']:.2f}", ha="center", va="bottom", fontsize=7)
    ax.set(ylabel="VRR(0.02) x CR", title="VRR x CR (sigma = 0.02)")
    ax.tick_params(axis="x", rotation=30, labelsize=8)
    save(fig, "vrr_x_cr.png", "VRR x CR (Fig. 6c)")

    # tokens per chunk vs VRR(0.02) (Fig. 6b)
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for n in names:
        r = toks[n]
        ax.scatter(r["tokens_per_chunk_mean"], r["vrr"]["0.02"], color=colors[n], s=40)
        ax.annotate(n, (r["tokens_per_chunk_mean"], r["vrr"]["0.02"]), fontsize=7, xytext=(4, 3),
                    textcoords="offset points")
    lengths = [toks[n]["tokens_per_chunk_mean"] for n in names]
    ticks = [t for t in (2, 4, 8, 16, 32, 64, 128, 256, 512) if min(lengths) / 1.5 <= t <= max(lengths) * 1.5]
    ax.set(xscale="log", xlabel="tokens per chunk (mean)", ylabel="VRR(0.02)", title="fidelity vs length")
    ax.minorticks_off()
    ax.set_xticks(ticks, [str(t) for t in ticks])
    save(fig, "tokens_vs_vrr.png", "Tokens per chunk vs VRR (Fig. 6b)")

    # throughput, log-scale bars (Fig. 6d-e)
    fig, axes = plt.subplots(1, 2, figsize=(max(10, 1.4 * len(names)), 4))
    panels = ((axes[0], "encode_chunks_per_s", "encode"), (axes[1], "decode_chunks_per_s", "decode"))
    for ax, key, title in panels:
        keys = sorted({k for n in names for k in toks[n][key] if not k.endswith("_steps1")},
                      key=lambda k: (k.count("_"), len(k), k))  # "_steps1" repeats the 1-step "batch{B}"
        width = 0.8 / max(len(keys), 1)
        for j, k in enumerate(keys):
            xs = [i + j * width for i, n in enumerate(names) if k in toks[n][key]]
            ys = [toks[n][key][k] for n in names if k in toks[n][key]]
            ax.bar(xs, ys, width=width, label=k)
        ax.set_xticks([i + 0.4 - width / 2 for i in range(len(names))], names, rotation=30, fontsize=8)
        ax.set(yscale="log", ylabel="chunks / s",
               title=f"{title} throughput ({result['machine']['torch_threads']} thread(s))")
        ax.legend(fontsize=7)
    save(fig, "throughput.png", "Encode / decode throughput (Fig. 6d-e)")

    # decodability under token errors
    fig, axes = plt.subplots(1, 2, figsize=(max(10, 1.4 * len(names)), 4), sharey=True)
    rows = ("clean", *CORRUPTIONS)
    width = 0.8 / len(rows)
    for ax, mode in zip(axes, DECODE_MODES, strict=True):
        for j, kind in enumerate(rows):
            ax.bar([i + j * width for i in range(len(names))],
                   [toks[n]["decodability_detail"][mode][kind]["valid_fraction"] for n in names],
                   width=width, label=kind)
        ax.set_xticks([i + 0.4 - width / 2 for i in range(len(names))], names, rotation=30, fontsize=8)
        ax.set(ylim=(0, 1.18), ylabel="fraction decoded to a valid [H, D] chunk",
               title=f"decodability ({mode})")
        ax.legend(fontsize=7, loc="upper center", ncol=len(rows))
    save(fig, "decodability.png", "Decodability under token errors")

    # prefix decoding
    pre = [n for n in names if "prefix" in toks[n]]
    if pre:
        fig, ax = plt.subplots(figsize=(6, 4))
        for n in pre:
            pr = toks[n]["prefix"]
            ax.plot(pr["k"], pr["mse"], marker="o", ms=3, color=colors[n], label=n)
        ax.set(yscale="log", xlabel="tokens kept k", ylabel="MSE (normalized)", title="prefix decoding")
        ax.legend(fontsize=7)
        save(fig, "prefix.png", "Prefix decoding: error vs tokens kept")

    # token-budget sweep
    if result.get("sweep"):
        sw = result["sweep"]
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.8))
        ks = [r["num_tokens"] for r in sw]
        axes[0].plot(ks, [r["mse"] for r in sw], marker="o")
        axes[0].set(xscale="log", xlabel="K", ylabel="MSE (normalized)", title="CATok: error vs K")
        axes[1].plot(ks, [r["vrr_x_cr"] for r in sw], marker="o", label="VRR x CR")
        axes[1].plot(ks, [r["vrr"] for r in sw], marker="s", label="VRR(0.02)")
        axes[1].set(xscale="log", xlabel="K", title="CATok: VRR(0.02) and VRR x CR vs K")
        axes[1].legend(fontsize=7)
        for ax in axes:
            ax.minorticks_off()
            ax.set_xticks(ks, [str(k) for k in ks])
        save(fig, "sweep.png", "Token-budget sweep (CATok)")
    return files


def _f(v: Any, fmt: str = ".3f") -> str:
    return "n/a" if v is None else format(v, fmt)


LEARNED = ("catok", "oat")


def fidelity_verdicts(result: dict) -> list[str]:
    """One plain sentence per learned tokenizer that reconstructs worse than FAST on this data."""
    toks = result["tokenizers"]
    fast = toks.get("fast")
    if fast is None:
        return []
    out = []
    for name, r in toks.items():
        if not name.startswith(LEARNED) or r["vrr"]["0.02"] >= fast["vrr"]["0.02"]:
            continue
        out.append(
            f"{name} reconstructs worse than FAST on this data: held-out VRR@0.02 {r['vrr']['0.02']:.3f} "
            f"against FAST's {fast['vrr']['0.02']:.3f} (MSE {r['mse']:.2e} against {fast['mse']:.2e}), with "
            f"{r['tokens_per_chunk_mean']:.1f} tokens per chunk against FAST's "
            f"{fast['tokens_per_chunk_mean']:.1f}. Where precision matters more than sequence length, "
            f"use FAST here, or give {name} more training time or data."
        )
    return out


def _trained_here(result: dict) -> bool:
    """Whether any learned tokenizer (not BIN or FAST) was fitted in this run."""
    return any(r.get("variant") not in ("bin", "fast") and (r.get("fit") or {}).get("fitted_here", True)
               for r in result["tokenizers"].values())


def results_markdown(result: dict) -> str:
    toks, d, sp = result["tokenizers"], result["data"], result["split"]
    v, m = result["versions"], result["machine"]
    lines = [f"# Tokenizer benchmark on `{d['spec']}`", "",
             "Every number below was measured in this run (`catok bench`).", "",
             f"- **Data**: `{d['source']}`: {d['episodes']} episodes, {d['steps']} steps, "
             f"{d['action_dim']}-D actions"
             + (f", {d['tasks']} tasks" if "tasks" in d else "") + ".",
             f"- **Split**: seeded episode split (seed {sp['seed']}, {sp['val_fraction']:.0%} held out"
             + (" within each source" if sp.get("by_source") else "")
             + f", the split `catok train` makes): {sp['train_episodes']} training episodes "
             f"({sp['train_chunks']} chunks), {sp['val_episodes']} held-out episodes ({sp['val_chunks']} "
             f"chunks, {sp['val_chunks_scored']} scored); "
             f"H = {result['horizon']}, stride {sp['stride']}.",
             (f"- **Budgets**: {result['budget_minutes']:g} wall-clock minutes per learned tokenizer "
              f"(OAT, CATok variants)"
              + (f", at most {result['step_cap']} steps" if result["step_cap"] else "")
              + f"; CATok variants use the `{result['preset']}` preset; BIN and FAST fit in seconds."
              if _trained_here(result) else
              "- **Budgets**: no learned tokenizer was trained in this run (each was loaded); BIN and "
              "FAST fit in seconds."),
             f"- **Units**: one q01/q99 normalizer fitted on the training chunks' rows scores every "
             f"tokenizer (target clipped to [-1, 1], prediction not). VRR = fraction of chunks with "
             f"||A_hat - A||_2 / H < sigma; CR = H x D / mean tokens per chunk; CATok decodes with "
             f"{result['decode_steps'][0]} flow step(s) unless stated.",
             f"- **Machine**: {m['platform']}, {m['cpu_count']} CPUs, {m['torch_threads']} torch thread(s)"
             + (f", GPU {m['gpu']}" if "gpu" in m else "")
             + (", load average "
                + (f"{m['load_average_at_start'][0]:.1f} at the start, "
                   if m.get("load_average_at_start") else "")
                + f"{m['load_average_at_end'][0]:.1f} at the end (other processes share the "
                f"machine: timings and the work done in a wall-clock budget depend on it)"
                if m.get("load_average_at_end") else "")
             + f"; python {m['python']}; "
             + ", ".join(f"{k} {val}" for k, val in v.items() if val) + ".", ""]
    loaded = {n: r["fit"]["loaded_from"] for n, r in toks.items() if not r["fit"]["fitted_here"]}
    if loaded:
        listing = "; ".join(f"`{n}` from `{f}`" for n, f in loaded.items())
        lines += [f"Loaded, not trained in this run: {listing}.", ""]
    sig = result["sigmas"]
    lines += ["## Fidelity and compression (Figure 6 a-c)", "",
              "| tokenizer | tokens/chunk mean (max) | CR | MSE | MAE | MSE raw | "
              + " | ".join(f"VRR@{s}" for s in sig) + " | VRR x CR | fit |",
              "|---|---|---|---|---|---|" + "---|" * len(sig) + "---|---|"]
    for n, r in toks.items():
        fit = r["fit"]
        rec = training_record(fit)
        how = "" if rec is None else (f"{rec['seconds']:.0f} s"
                                      + (f", {rec['steps']} steps" if rec.get("steps") else ""))
        if not fit["fitted_here"]:
            how = "loaded" + (f" (trained by an earlier `catok bench`: {how})" if how else "")
        lines.append(f"| {n} | {r['tokens_per_chunk_mean']:.1f} ({r['tokens_per_chunk_max']}) | "
                     f"{r['cr']:.2f} | {r['mse']:.2e} | {r['mae']:.4f} | {r['mse_raw']:.2e} | "
                     + " | ".join(f"{r['vrr'][s]:.3f}" for s in sig) + f" | {r['vrr_x_cr']:.2f} | {how} |")
    verdicts = fidelity_verdicts(result)
    if verdicts:
        lines += [""] + [f"**{v}**" for v in verdicts]
    multi = [(n, s, b) for n, r in toks.items() if len(r["by_decode_steps"]) > 1
             for s, b in r["by_decode_steps"].items()]
    if multi:
        lines += ["", "Flow decoders at each number of decode steps:", "",
                  "| tokenizer | steps | MSE | " + " | ".join(f"VRR@{s}" for s in sig) + " |",
                  "|---|---|---|" + "---|" * len(sig)]
        lines += [f"| {n} | {s} | {b['mse']:.2e} | " + " | ".join(f"{b['vrr'][x]:.3f}" for x in sig) + " |"
                  for n, s, b in multi]
    broken = {n: r["error_breakdown"] for n, r in toks.items() if "error_breakdown" in r}
    if broken:
        lines += ["", "## Where the errors sit", "",
                  "Every held-out chunk falls in one group, judged on its ground truth (normalized units): "
                  "`step`, some dim jumps by at least 0.5 between two consecutive actions (a gripper that "
                  "opens or closes, a switch between saturated sides); `saturated`, no step but an entry at "
                  "the clip bound; `slow` / `middle` / `fast`, the other chunks in thirds by their mean "
                  "change per step (`catok.breakdown`). Headline decode.", ""]
        lines += breakdown_markdown(broken)
    fast_valid = toks.get("fast", {}).get("valid_fraction")
    if fast_valid is not None and fast_valid < 1:
        lines += ["", f"FAST (strict) decodes {fast_valid:.1%} of the *clean* held-out sequences; the rest "
                      f"are the zeros fallback and are scored as such."]
    lines += ["", f"## Throughput (chunks/s, {m['torch_threads']} thread(s); Figure 6 d-e)", "",
              "Raw-unit API (normalization included); decode at 1 flow step unless the column says "
              "10 steps.", "",
              "| tokenizer | " + " | ".join(f"encode {b}" for b in result["throughput_batches"])
              + " | " + " | ".join(f"decode {b}" for b in result["throughput_batches"])
              + " | decode, 10 steps |", "|---|" + "---|" * (2 * len(result["throughput_batches"]) + 1)]
    batches = result["throughput_batches"]
    for n, r in toks.items():
        enc, dec = r["encode_chunks_per_s"], r["decode_chunks_per_s"]
        ten = ", ".join(f"{k.split('_')[0]} {val:,.0f}" for k, val in dec.items() if k.endswith("_steps10"))
        lines.append(f"| {n} | " + " | ".join(f"{enc[f'batch{b}']:,.0f}" for b in batches)
                     + " | " + " | ".join(f"{dec[f'batch{b}']:,.0f}" for b in batches) + f" | {ten or '-'} |")
    lines += ["", "## Decodability under token errors", "",
              "Fraction of corrupted held-out sequences that decode to a valid [H, D] chunk, and the MSE "
              "(normalized, vs the ground-truth chunk) of those that do. `drop_last` removes the last id; "
              "a fixed-length decoder always receives K ids, so there the dropped position is filled with a "
              "random valid id. `replace_one`: one random position gets a random different id. `random`: "
              "all ids random, of the clean sequence's length. Seeded.", "",
              "| tokenizer | mode | clean | drop_last | replace_one | random |", "|---|---|---|---|---|---|"]
    for n, r in toks.items():
        for mode in DECODE_MODES:
            det = r["decodability_detail"][mode]
            cells = [f"{det[k]['valid_fraction']:.3f} (MSE {_f(det[k]['mse_valid'], '.2e')})"
                     for k in ("clean", *CORRUPTIONS)]
            lines.append(f"| {n} | {mode} | " + " | ".join(cells) + " |")
    pre = {n: r["prefix"] for n, r in toks.items() if "prefix" in r}
    if pre:
        lines += ["", "## Prefix decoding (ordered tokenizers)", "",
                  "MSE (normalized) decoding from the first k tokens only (OAT: the rest are its mask token; "
                  "CATok: zero embeddings).", ""]
        for n, pr in pre.items():
            errs = ", ".join(f"k={k}: {e:.2e}" for k, e in zip(pr["k"], pr["mse"], strict=True))
            lines.append(f"- `{n}`: {errs}")
    if result.get("sweep"):
        lines += ["", "## Token-budget sweep (CATok, same budget)", "",
                  "| K | name | CR | MSE | VRR@0.02 | VRR x CR | steps |", "|---|---|---|---|---|---|---|"]
        lines += [f"| {r['num_tokens']} | {r['name']} | {r['cr']:.2f} | {r['mse']:.2e} | {r['vrr']:.3f} | "
                  f"{r['vrr_x_cr']:.2f} | {r['fit_steps']} |" for r in result["sweep"]]
    lines += ["", f"Total run time {result['total_seconds'] / 60:.1f} min.", ""]
    for title, path in result.get("figures", {}).items():
        lines += [f"## {title}", "", f"![{title}]({path})", ""]
    return "\n".join(lines)

