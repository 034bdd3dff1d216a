"""The model card (``README.md``, Hugging Face style) of a tokenizer folder.

YAML front matter (``library_name: catok``, tags) then: what the tokenizer is (H, D, K, |C|, CR,
architecture), the training data, the held-out metrics when known (MSE, MAE, VRR at each sigma,
CR, codebook use: the report ``catok train`` / ``catok eval --json`` write, ``eval.json``), how to
load the folder, and the command that made it. ``CATokProcessor.save_pretrained`` writes it; a
trainer can call ``write_model_card`` on its own output folder.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from ._io import atomic_write_bytes

logger = logging.getLogger(__name__)

CARD_NAME = "README.md"
EVAL_NAME = "eval.json"
TAGS = ("robotics", "action-tokenizer", "vla", "catok")


def _coder(config) -> str:
    """What turns a chunk into ids, in a few words."""
    if config.quantizer.kind == "linear":
        return "a linear code: principal components of the training chunks on an allocated grid, no encoder"
    if config.quantizer.kind == "rfsq":
        return "MMDiT encoder, residual scalar quantization"
    return "MMDiT encoder, factorized VQ"


def load_metrics(source: str | Path | dict | None) -> dict | None:
    """An evaluation report: a dict as given, or read from a JSON file or a folder's ``eval.json``.

    A folder without ``eval.json`` gives None; a file that is not valid JSON raises ValueError.
    """
    if source is None or isinstance(source, dict):
        return source
    path = Path(source)
    if path.is_dir():
        path = path / EVAL_NAME
        if not path.is_file():
            return None
    try:
        report = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path} is not a readable evaluation report (JSON): {e}") from e
    if not isinstance(report, dict):
        raise ValueError(
            f"{path} holds a {type(report).__name__}, expected an evaluation report (a JSON object)"
        )
    return report


def _fmt(value: Any, digits: int = 5) -> str:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return "n/a" if value is None else str(value)
    return f"{value:.{digits}g}" if isinstance(value, float) else str(value)


def _quantizer_row(config: Any, lincode: Any = None) -> str:
    """The model card's quantizer row for a grid quantizer (residual scalar, or the linear code)."""
    q = config.quantizer
    if q.kind != "linear":
        return (f"residual across the tokens: {q.rvq_groups} latent(s) x {config.num_tokens // q.rvq_groups} "
                "stages of scalar digits")
    text = "the linear code of the chunk (principal components on a grid, fitted on the training chunks)"
    if lincode is not None:
        rows = lincode.component_token_levels
        numbers = sum(n > 1 for row in rows for n in row)
        text += (f": one latent per token, levels allocated from the training chunks ({numbers} principal "
                 f"components in {len(rows)} tokens)")
        if lincode.discrete_dims:
            text += f"; token 0 the pattern of the discrete dims {list(lincode.discrete_dims)}"
    return text


def _summary(tokenizer: Any) -> tuple[str, list[tuple[str, str]]]:
    """(one sentence, rows of the layout table) for a CATokTokenizer or a baseline tokenizer."""
    h, d, k, c = tokenizer.horizon, tokenizer.action_dim, tokenizer.num_tokens, tokenizer.vocab_size
    fixed = getattr(tokenizer, "fixed_length", True)
    name = getattr(tokenizer, "name", "catok")
    tokens = f"{k}" if fixed else f"variable, at most {k}"
    rows = [
        ("horizon H (actions per chunk)", str(h)),
        ("action dims D", str(d)),
        ("tokens per chunk K", tokens),
        ("vocabulary \\|C\\|", str(c)),
    ]
    if fixed:
        rows.append(("compression rate CR = H x D / K", f"{h * d / k:.2f}"))
    config = getattr(tokenizer, "config", None)
    if config is not None and hasattr(config, "quantizer"):  # a CATokTokenizer
        rows += [
            (
                "width, encoder + decoder depth",
                f"{config.width}, "
                + (f"{config.encoder.depth}" if config.quantizer.kind != "linear" else "no encoder")
                + f" + {config.decoder.depth}",
            ),
            (
                ("code dim", str(config.quantizer.code_dim))
                if config.quantizer.kind == "vq"
                else ("FSQ levels", " x ".join(str(n) for n in config.quantizer.fsq_levels))
                if config.quantizer.kind == "rfsq"
                else ("levels", "per token, allocated from the training chunks (lincode.json)")
            ),
            *(
                [("quantizer", _quantizer_row(config, getattr(tokenizer.model, "lincode", None)))]
                if config.quantizer.grid
                else []
            ),
            *(
                [("coarse tokens", f"the first {tokenizer.coarse_tokens} are a code of their own, the rest "
                  f"refine it; a policy can model those alone: `tok.prefix()`")]
                if getattr(tokenizer, "coarse_tokens", None)
                else []
            ),
            (
                "decoder",
                f"{config.decoder.objective}, conditional annealing "
                f"{'on' if config.decoder.conditional_annealing else 'off'}"
                + (", linear read of the tokens" if config.decoder.linear_read else ""),
            ),
        ]
        what = (
            f"A CATok causal action tokenizer: a chunk of H={h} actions with D={d} dims becomes K={k} "
            f"ordered tokens from a codebook of \\|C\\|={c} codes ({_coder(config)}), and a "
            f"flow-matching decoder turns any K tokens back into a chunk."
        )
    else:
        what = (
            f"A `{name}` action tokenizer from the catok package: a chunk of H={h} actions with D={d} dims "
            f"becomes {tokens} tokens from a vocabulary of {c} ids."
        )
    if getattr(tokenizer, "action_transform", None) is not None:  # catok.action_transform
        rows.append(("actions encoded", tokenizer.action_transform.describe()))
    return what, rows


def _metrics_section(metrics: dict | None) -> list[str]:
    if not metrics:
        return [
            "Not recorded: no evaluation report (`eval.json`, as `catok train` or "
            "`catok eval --json` writes it) came with this tokenizer."
        ]
    lines = []
    n, episodes = metrics.get("num_chunks"), metrics.get("episodes", "val")
    where = "held-out" if episodes == "val" else f"`{episodes}`"
    data = metrics.get("data")
    lines.append(
        f"On {_fmt(n)} {where} chunks"
        + (f" of `{data}`" if data else "")
        + " (normalized units, q01/q99 -> [-1, 1]; the full report is `eval.json`)."
    )
    lines.append("")
    blocks = [(k, v) for k, v in metrics.items() if k.startswith("steps") and isinstance(v, dict)]
    if not blocks and "mse" in metrics:
        blocks = [("steps1", metrics)]
    sigmas = list(next((b.get("vrr", {}) for _, b in blocks if b.get("vrr")), {}))
    head = ["decode steps", "MSE", "MAE", "MSE (raw units)"] + [f"VRR@{s}" for s in sigmas]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "---|" * len(head))
    for key, b in blocks:
        vrr = b.get("vrr", {})
        row = [key.removeprefix("steps"), _fmt(b.get("mse")), _fmt(b.get("mae")), _fmt(b.get("mse_raw"))]
        lines.append("| " + " | ".join(row + [_fmt(vrr.get(s), 3) for s in sigmas]) + " |")
    lines.append("")
    extra = []
    if "cr" in metrics:
        extra.append(f"CR = {_fmt(metrics['cr'], 4)}")
    if "vrr_x_cr" in metrics:
        extra.append(f"VRR@0.02 x CR = {_fmt(metrics['vrr_x_cr'], 4)}")
    book = metrics.get("codebook")
    if isinstance(book, dict) and "codes_used" in book:
        extra.append(f"codes used {book['codes_used']} (perplexity {_fmt(book.get('perplexity'), 4)})")
    if extra:
        lines.append("; ".join(extra) + ".")
        lines.append("")
    lines.append(
        "VRR@sigma is the fraction of chunks whose error `||A_pred - A_gt||_2 / H` is below sigma; "
        "CR = H x D / K."
    )
    return lines


def model_card(
    tokenizer: Any,
    metrics: dict | None = None,
    data: str | None = None,
    command: str | None = None,
    name: str | None = None,
) -> str:
    """The card's markdown text (see the module docstring)."""
    what, rows = _summary(tokenizer)
    if data is None and metrics:
        data = metrics.get("data")
    name = name or "CATok tokenizer"
    front = ["---", "library_name: catok", "pipeline_tag: robotics", "tags:"] + [f"- {t}" for t in TAGS]
    out = [*front, "---", "", f"# {name}", "", what, "", "| | |", "|---|---|"]
    out += [f"| {k} | {v} |" for k, v in rows]
    out += ["", "## Training data", ""]
    out.append(f"`{data}`" if data else "Not recorded.")
    out += [
        "",
        "The per-dim normalization statistics fitted on it (q01/q99) are in `normalizer.json`; the "
        "tokenizer normalizes raw actions itself, so pass actions in raw units.",
        "",
    ]
    levels = getattr(getattr(tokenizer, "normalizer", None), "levels", ())
    if levels:
        out += [
            "Discrete action dims (decoding snaps each to its nearest value seen in training): "
            + "; ".join(f"dim {dim}: {', '.join(f'{v:g}' for v in values)}" for dim, values in levels) + ".",
            "",
        ]
    from .sizing import card_lines

    out += card_lines(getattr(tokenizer, "sizing", None))
    out += ["## Held-out metrics", "", *_metrics_section(metrics), ""]
    out += [
        "## How to load",
        "",
        "```python",
        "from transformers import AutoProcessor",
        "",
        'proc = AutoProcessor.from_pretrained("path/to/this/folder", trust_remote_code=True)',
        "ids = proc(actions)            # [B, H, D] raw units -> list of B lists of ids",
        f"chunks = proc.decode(ids, time_horizon={tokenizer.horizon}, action_dim={tokenizer.action_dim})"
        "  # (B, H, D)",
        "```",
        "",
        "`trust_remote_code` runs `processing_catok.py`, which only imports the installed `catok` package "
        "(`pip install catok`). Without remote code: `catok.processor.CATokProcessor.from_pretrained(folder)`"
        + (
            ", or the tokenizer alone: `catok.CATokTokenizer.from_pretrained(folder)`."
            if getattr(tokenizer, "config", None) is not None and hasattr(tokenizer.config, "quantizer")
            else ", or the tokenizer alone: `catok.baselines.load_tokenizer(folder)`."
        ),
        "",
        "## How it was made",
        "",
    ]
    out += ["```", command, "```"] if command else ["Not recorded."]
    return "\n".join(out) + "\n"


def write_model_card(
    folder: str | Path,
    tokenizer: Any,
    metrics: str | Path | dict | None = None,
    data: str | None = None,
    command: str | None = None,
    name: str | None = None,
) -> Path:
    """Write ``folder/README.md``; ``metrics`` defaults to ``folder/eval.json`` when that exists.

    Args:
        folder: an existing tokenizer folder.
        tokenizer: the tokenizer in it (``CATokTokenizer`` or a baseline ``ActionTokenizer``).
        metrics: an evaluation report (dict, a JSON file or a folder holding ``eval.json``).
        data: what it was trained on (default: the report's ``data`` entry).
        command: the command line that made it.
        name: the card's title (default: the folder's name).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"cannot write a model card: {str(folder)!r} is not a folder")
    report = load_metrics(metrics if metrics is not None else folder)
    text = model_card(tokenizer, report, data, command, name or folder.name)
    path = folder / CARD_NAME
    atomic_write_bytes(path, text.encode())
    logger.info("model card written to %s", path)
    return path
