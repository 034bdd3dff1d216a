"""One table from the held-out evaluations of several trained tokenizer folders.

Each FOLDER is what `catok train` wrote (config.json, eval.json, log.jsonl); the table sets their
held-out scores side by side, with the variant (CATok or a Table 3 ablation), K, |C|, the steps and
training time from the log, and writes OUT.json and OUT.md. It trains and scores nothing itself, so
the folders' own runs must share a split for the rows to be paired (the script checks that).

Usage:
    python benchmarks/eval_table.py --folders A=runs/a,B=runs/b --out benchmarks/results/NAME \
        [--title "..."] [--note "how the folders were trained"]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from catok.config import CATokConfig  # noqa: E402
from catok.tokenizer import variant_of  # noqa: E402


def row(label: str, folder: Path) -> dict:
    for name in ("eval.json", "config.json"):
        if not (folder / name).is_file():
            raise SystemExit(
                f"{label}={folder}: no {name} there; expected a folder written by `catok train` (without "
                f"--no-eval), or one given an eval.json by "
                f"`catok eval --episodes val --json {folder}/eval.json`"
            )
    report = json.loads((folder / "eval.json").read_text())
    config = CATokConfig.from_dict(json.loads((folder / "config.json").read_text()))
    out = {
        "label": label,
        "folder": str(folder),
        "variant": variant_of(config),
        "num_tokens": config.num_tokens,
        "vocab_size": report["vocab_size"],
        "tail_dropout": config.decoder.tail_dropout_prob,
        "val_episodes": report["split"]["val"],
        "num_chunks": report["num_chunks"],
        "steps1": report["steps1"],
        "steps10": report["steps10"],
        "cr": report["cr"],
        "codes_used": report["codebook"]["codes_used"],
        "machine": report.get("machine"),
    }
    log = folder / "log.jsonl"
    if log.is_file():
        last = json.loads(log.read_text().strip().splitlines()[-1])
        out.update(steps=last["step"], train_seconds=last.get("elapsed_s"))
    return out


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--folders", required=True, help="LABEL=FOLDER, comma separated")
    p.add_argument("--out", required=True, help="OUT: writes OUT.json and OUT.md")
    p.add_argument("--title", default="Held-out evaluations")
    p.add_argument("--note", default="")
    args = p.parse_args()
    rows = []
    for item in args.folders.split(","):
        label, sep, folder = item.partition("=")
        if not sep or not folder:
            raise SystemExit(f"--folders takes LABEL=FOLDER items, got {item!r}")
        rows.append(row(label, Path(folder)))
    splits = {tuple(r["val_episodes"]) for r in rows}
    if len(splits) != 1:
        raise SystemExit("the folders were scored on different held-out episodes: the rows are not paired")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {"command": "python benchmarks/eval_table.py " + " ".join(sys.argv[1:]), "note": args.note,
              "rows": rows}
    out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    lines = [f"# {args.title}", "", args.note, "",
             f"Held-out: {rows[0]['num_chunks']} chunks of {len(rows[0]['val_episodes'])} episodes, the same "
             "for every row. VRR in normalized units.", "",
             "| tokenizer | variant | K | \\|C\\| | steps | train min | VRR@0.02, 1 flow step | 10 steps | "
             "MSE, 1 step | 10 steps | VRR@0.005 | VRR x CR | codes used |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        s1, s10 = r["steps1"], r["steps10"]
        minutes = f"{r['train_seconds'] / 60:.1f}" if r.get("train_seconds") else "–"
        vrr1, vrr10 = s1["vrr"]["0.02"], s10["vrr"]["0.02"]
        cells = [r["label"], r["variant"], r["num_tokens"], r["vocab_size"], r.get("steps", "–"), minutes,
                 f"{vrr1:.3f}", f"{vrr10:.3f}", f"{s1['mse']:.5f}", f"{s10['mse']:.5f}",
                 f"{s1['vrr']['0.005']:.3f}", f"{vrr1 * r['cr']:.2f}", r["codes_used"]]
        lines.append("| " + " | ".join(map(str, cells)) + " |")
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
