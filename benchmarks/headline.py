"""The README's results table: collected from committed result files, written to one JSON file.

    python benchmarks/headline.py            # rewrite benchmarks/results/headline.json and the README table
    python benchmarks/headline.py --check    # exit 1 if either differs from what the files give

Every figure comes from a file named in ``RECONSTRUCTION`` or ``CLOSED_LOOP`` below; to show a new
run, point its row at the new file (or add a row, e.g. ``"catok-auto"``) and run the script. A row
whose file is ``None`` has not been measured: it is written as ``null`` and shown as "not measured".

Files read:

- reconstruction: a ``catok bench`` ``results.json`` (the row names the tokenizer inside it), the
  main job's ``main_job.json`` (its ``eval``) or a ``catok eval --json`` report. Held-out chunks,
  1 flow step unless the column says 10.
- closed loop: a ``benchmarks/policy_seeds.py`` JSON (the row names its label). ``latency_ms`` is
  the mean over the seeds' runs of each run's median end-to-end time per chunk at batch 1
  (generation and decoding), read from the run folders the seeds file names: the round-robin
  figure on the same data states (``policy_compare.py --latency-only``, run alone) where a run has
  one, else its final evaluation's. The runs were timed on different machines, so latencies
  compare roughly, not to the millisecond.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = "benchmarks/results"

# DATA -> TOKENIZER -> (result file, tokenizer name inside it or None) ; None: not measured.
RECONSTRUCTION: dict[str, dict[str, tuple[str, str | None] | None]] = {
    "metaworld-mt10": {
        "default": (f"{RESULTS}/main_job.json", None),  # `bash scripts/main.sh`: the default + extra data
        "small": (f"{RESULTS}/main_job_small.json", None),  # the main job when it trained `small` (3961119)
        "small-2h": (f"{RESULTS}/bench_mt10_zero_start/results.json", "catok16-2h"),  # metaworld-mt10-2h
        "fast": (f"{RESULTS}/default/metaworld-mt10/results.json", "fast"),
    },
    "metaworld-mt50": {
        "default": (f"{RESULTS}/default/mt50/results.json", "catok"),
        "small": (f"{RESULTS}/bench_mt50_zero_start/results.json", "catok"),
        "fast": (f"{RESULTS}/default/mt50/results.json", "fast"),
    },
    **{
        f"synthetic-{kind}": {
            "default": (f"{RESULTS}/default/{kind}/results.json", "catok"),  # benchmarks/suite.py
            "fast": (f"{RESULTS}/default/{kind}/results.json", "fast"),
        }
        for kind in ("joint", "teleop", "small", "bimanual")
    },
}

# TASKS -> TOKENIZER -> (policy_seeds.py JSON, row label inside it) ; None: not measured.
CLOSED_LOOP: dict[str, dict[str, tuple[str, str] | None]] = {
    "mt10": {
        "default": (f"{RESULTS}/policy_mt10_default_c8_prefix_seeds.json", "default8"),  # its first 8 tokens
        "k8-v256": (f"{RESULTS}/policy_mt10_seeds.json", "catok8v256"),
        "oat": (f"{RESULTS}/policy_mt10_seeds.json", "oat"),
        "bin": (f"{RESULTS}/policy_mt10_seeds.json", "bin"),
        "fast": (f"{RESULTS}/policy_mt10_seeds.json", "fast"),
        "fast-relaxed": (f"{RESULTS}/policy_mt10_seeds.json", "fast relaxed"),
    },
    "mt50-hard": {
        "default": (f"{RESULTS}/policy_mt50hard_default_c8_prefix_seeds.json", "default8"),  # on the tasks' data
        "k8-v256": (f"{RESULTS}/policy_mt50hard_seeds.json", "catok8v256"),
        "oat": (f"{RESULTS}/policy_mt50hard_seeds.json", "oat"),
        "bin": (f"{RESULTS}/policy_mt50hard_seeds.json", "bin"),
        "fast": (f"{RESULTS}/policy_mt50hard_seeds.json", "fast"),
        "fast-relaxed": (f"{RESULTS}/policy_mt50hard_seeds.json", "fast relaxed"),
    },
}

# The row that the default command (`bash scripts/main.sh`, `catok train --data X`) trains.
DEFAULT_TOKENIZER = "default"

# How a row is shown in the README (its key otherwise).
SHOWN = {"default": "`small-lin`, K from the data", "fast": "FAST", "fast-relaxed": "FAST, relaxed",
         "oat": "OAT", "bin": "BIN"}

# How a closed-loop row is shown where it differs: a policy models the default's coarse tokens.
SHOWN_CLOSED_LOOP = {"default": "`small-lin`, K from the data, its first 8 tokens"}

JSON_PATH = ROOT / RESULTS / "headline.json"
README_PATH = ROOT / "README.md"
START = "<!-- headline table: written by benchmarks/headline.py, do not edit -->"
END = "<!-- end of headline table -->"


def _load(path: str) -> dict:
    file = ROOT / path
    if not file.is_file():
        raise SystemExit(f"headline: result file {path} does not exist (named in benchmarks/headline.py)")
    return json.loads(file.read_text())


def _sig(x: float | None, digits: int = 3) -> float | None:
    return None if x is None else float(f"{x:.{digits}g}")


def _round(x: float | None, places: int = 3) -> float | None:
    return None if x is None else round(float(x), places)


def reconstruction_entry(path: str, name: str | None) -> dict:
    """One reconstruction row from a bench result, the main job's file or an eval report."""
    res = _load(path)
    if "tokenizers" in res:
        if name not in res["tokenizers"]:
            have = sorted(res["tokenizers"])
            raise SystemExit(f"headline: {path} has no tokenizer {name!r} (it has {have})")
        tok = res["tokenizers"][name]
        steps10 = tok.get("by_decode_steps", {}).get("10")
        tokens = tok["tokens_per_chunk_mean"]
    else:
        tok = res.get("eval", res)
        steps10 = tok.get("steps10")
        tokens = tok["num_tokens"]
    return {
        "vrr@0.02": _round(tok["vrr"]["0.02"]),
        "vrr@0.05": _round(tok["vrr"]["0.05"]),
        "vrr@0.02_10steps": _round(steps10["vrr"]["0.02"]) if steps10 else None,
        "mse": _sig(tok["mse"], 2),
        "tokens_per_chunk": _round(tokens, 1),
        "file": path,
    }


def _run_latency(folder: str, spec: str | None, success: float) -> float | None:
    """The median end-to-end ms per chunk of the policy in ``folder`` that is this row's seed: its
    round-robin figure on the same states (``policy_compare.py --latency-only``, run alone) where the
    run has one, else the one its final evaluation measured."""
    run = _load(f"{folder}/results.json")
    interleaved = run.get("latency_interleaved", {})
    entries = [(label, t["final"]) for label, t in run["tokenizers"].items()
               if t.get("spec") == spec and t.get("final")]
    entries += [(v.get("latency_key"), v) for v in run.get("variants", {}).values()]
    for label, final in entries:
        if abs(final["success"]["mean"] - success) < 1e-9 and isinstance(final.get("latency_ms"), dict):
            if label in interleaved:
                return interleaved[label]["total"]
            return final["latency_ms"]["total"]
    return None


def closed_loop_entry(path: str, label: str) -> dict:
    """One closed-loop row from a ``policy_seeds.py`` file and the seed runs it names."""
    res = _load(path)
    if label not in res["rows"]:
        raise SystemExit(f"headline: {path} has no row {label!r} (it has {sorted(res['rows'])})")
    row = res["rows"][label]
    latencies = [_run_latency(s["folder"], row["spec"], s["success"]) for s in row["seeds"].values()]
    measured = [x for x in latencies if x is not None]
    return {
        "success_mean": _round(row["mean"]),
        "seeds": len(row["seeds"]),
        "latency_ms": _round(sum(measured) / len(measured), 1) if len(measured) == len(latencies) else None,
        "file": path,
    }


def collect() -> dict:
    """The headline as the named files give it."""
    if not any(DEFAULT_TOKENIZER in rows for rows in RECONSTRUCTION.values()):
        raise SystemExit(f"headline: DEFAULT_TOKENIZER {DEFAULT_TOKENIZER!r} names no reconstruction row")
    return {
        "reconstruction": {
            data: {tok: None if src is None else reconstruction_entry(*src) for tok, src in rows.items()}
            for data, rows in RECONSTRUCTION.items()
        },
        "closed_loop": {
            tasks: {tok: None if src is None else closed_loop_entry(*src) for tok, src in rows.items()}
            for tasks, rows in CLOSED_LOOP.items()
        },
        "default_tokenizer": DEFAULT_TOKENIZER,
    }


def _fmt(x: float | None, kind: str = "vrr") -> str:
    if x is None:
        return "–"
    if kind == "mse":
        return f"{x:.1e}"
    if kind == "tokens":
        return f"{x:.1f}".removesuffix(".0")
    if kind == "ms":
        return f"{x:.1f}"
    return f"{x:.3f}"


def _link(path: str) -> str:
    shown = path.removeprefix(RESULTS + "/").removesuffix("/results.json").removesuffix(".json")
    return f"[{shown}]({path})"


def _name(tok: str, default: str, shown: dict | None = None) -> str:
    text = (shown or {}).get(tok) or SHOWN.get(tok, f"`{tok}`")
    return f"{text} (default)" if tok == default else text


def render(headline: dict) -> str:
    """The README's results table (Markdown) from the headline JSON."""
    default = headline["default_tokenizer"]
    lines = [
        "Reconstruction of held-out chunks (1 flow step unless stated; MSE in normalized units):",
        "",
        "| data | tokenizer | tokens/chunk | VRR@0.02 | VRR@0.05 | VRR@0.02, 10 steps | MSE | file |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for data, rows in headline["reconstruction"].items():
        for i, (tok, e) in enumerate(rows.items()):
            cell = data if i == 0 else ""
            if e is None:
                lines.append(f"| {cell} | {_name(tok, default)} | not measured | | | | | |")
                continue
            lines.append(
                f"| {cell} | {_name(tok, default)} | {_fmt(e['tokens_per_chunk'], 'tokens')} | "
                f"{_fmt(e['vrr@0.02'])} | {_fmt(e['vrr@0.05'])} | {_fmt(e['vrr@0.02_10steps'])} | "
                f"{_fmt(e['mse'], 'mse')} | {_link(e['file'])} |"
            )
    lines += [
        "",
        "Closed loop (a tiny Llama trained from scratch on each tokenizer's ids, mean success over seeds;",
        "latency per chunk at batch 1 on the same states where measured, mean of the seeds' runs):",
        "",
        "| tasks | tokenizer | success | seeds | latency ms | file |",
        "|---|---|---|---|---|---|",
    ]
    for tasks, rows in headline["closed_loop"].items():
        for i, (tok, e) in enumerate(rows.items()):
            cell = tasks if i == 0 else ""
            if e is None:
                lines.append(f"| {cell} | {_name(tok, default, SHOWN_CLOSED_LOOP)} | not measured | | | |")
                continue
            lines.append(
                f"| {cell} | {_name(tok, default, SHOWN_CLOSED_LOOP)} | {_fmt(e['success_mean'])} | {e['seeds']} | "
                f"{_fmt(e['latency_ms'], 'ms') if e['latency_ms'] is not None else 'not measured'} | "
                f"{_link(e['file'])} |"
            )
    return "\n".join(lines)


def readme_table(text: str, readme: Path) -> str:
    if text.count(START) != 1 or text.count(END) != 1 or text.index(START) > text.index(END):
        raise SystemExit(f"headline: {readme} must hold {START!r} and then {END!r}, once each")
    return text[text.index(START) + len(START) : text.index(END)].strip("\n")


def replace_table(text: str, table: str) -> str:
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{START}\n{table}\n{END}{tail}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="fail if the JSON or the README table is stale")
    p.add_argument("--readme", type=Path, default=README_PATH)
    p.add_argument("--json", type=Path, default=JSON_PATH)
    args = p.parse_args(argv)
    headline = collect()
    text = args.readme.read_text()
    table = render(headline)
    if args.check:
        problems = []
        stored = json.loads(args.json.read_text()) if args.json.is_file() else None
        if stored != headline:
            problems.append(f"{args.json} differs from what the result files give")
        if stored is not None and readme_table(text, args.readme) != render(stored):
            problems.append(f"the table in {args.readme} differs from {args.json}")
        for problem in problems:
            print(f"headline --check: {problem}; run `python benchmarks/headline.py`", file=sys.stderr)
        return 1 if problems else 0
    readme_table(text, args.readme)  # the markers must be there
    args.json.write_text(json.dumps(headline, indent=2) + "\n")
    args.readme.write_text(replace_table(text, table))
    print(f"wrote {args.json} and the table in {args.readme}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
