#!/usr/bin/env bash
# The main job: a fresh virtual environment, then train the default tokenizer (no preset, no K: the
# `small-lin` linear code with K chosen from the data) on the bundled Meta-World MT10 demonstrations (the 180 training episodes of `metaworld-mt10` plus the 1000
# of `metaworld-mt10-extra`) and evaluate it on the 20 held-out episodes of `metaworld-mt10`. The evaluation, with
# the machine, threads, load average, steps, seed and versions, is written to
# benchmarks/results/main_job.json (and .md).
# Usage: bash scripts/main.sh [OUT_DIR]   (about 7 minutes on 2 quiet CPU cores)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-runs/main}"
START=$(date +%s)
LOAD_START=$(cut -d' ' -f1 /proc/loadavg)
python3 -m venv .venv-main
.venv-main/bin/pip install -q --upgrade pip
.venv-main/bin/pip install -q -c constraints.txt -e .
TRAIN_START=$(date +%s)
.venv-main/bin/catok train --data metaworld-mt10 --extra-train metaworld-mt10-extra --out "$OUT" --threads 2
END=$(date +%s)
.venv-main/bin/python - "$OUT" "$START" "$TRAIN_START" "$END" "$LOAD_START" <<'PY'
import json, os, sys
from pathlib import Path

out, start, train_start, end, load_start = sys.argv[1], *map(float, sys.argv[2:])
run = json.load(open(Path(out) / "eval.json"))
log = [json.loads(line) for line in open(Path(out) / "log.jsonl")]
split = json.load(open(Path(out) / "split.json"))
result = {
    "command": "bash scripts/main.sh",
    "preset": run.get("preset", "small-lin"),
    "num_tokens": "auto",
    "sizing": json.load(open(Path(out) / "sizing.json")) if (Path(out) / "sizing.json").is_file() else None,
    "data": "metaworld-mt10",
    "extra_train": run.get("extra_train"),
    "threads": 2,
    "steps": log[-1]["step"],
    "seed": split["seed"],
    "val_episodes": split["val"],
    "minutes_total": (end - start) / 60,
    "minutes_training": (end - train_start) / 60,
    "loadavg_start": load_start,
    "loadavg_end": os.getloadavg()[0],
    "eval": run,
}
path = Path("benchmarks/results/main_job.json")
path.parent.mkdir(parents=True, exist_ok=True)
path.write_text(json.dumps(result, indent=2) + "\n")
s1, s10 = run["steps1"], run["steps10"]
md = [
    "# Main job: `bash scripts/main.sh`",
    "",
    f"The default tokenizer (`small-lin`, K={run['num_tokens']} chosen from the data) on the bundled MT10 data (the training episodes of `metaworld-mt10` plus "
    f"{(result['extra_train'] or {}).get('episodes', 0)} of `metaworld-mt10-extra`), {result['steps']} steps, "
    f"seed {result['seed']}, 2 threads; "
    f"{result['minutes_total']:.1f} min in all ({result['minutes_training']:.1f} min training and evaluation); "
    f"load average {load_start:.2f} at the start, {result['loadavg_end']:.2f} at the end.",
    "",
    f"Held-out: {run['num_chunks']} chunks of {len(split['val'])} episodes; K={run['num_tokens']}, "
    f"|C|={run['vocab_size']}, CR {run['cr']:.1f}.",
    "",
    "| flow steps | MSE | VRR@0.005 | VRR@0.01 | VRR@0.02 | VRR@0.05 |",
    "|---|---|---|---|---|---|",
]
for name, b in (("1", s1), ("10", s10)):
    md.append(f"| {name} | {b['mse']:.5f} | " + " | ".join(f"{b['vrr'][k]:.3f}" for k in ("0.005", "0.01", "0.02", "0.05")) + " |")
m = run["machine"]
md += ["", f"Machine: {m['platform']}, {m['cpu_count']} CPUs, torch {m['torch']}, python {m['python']}, catok {m.get('catok')}."]
path.with_suffix(".md").write_text("\n".join(md) + "\n")
print(f"\nMain job: held-out MSE {s1['mse']:.5f}, VRR@0.02 {s1['vrr']['0.02']:.3f} (1 flow step), "
      f"{s10['vrr']['0.02']:.3f} (10 flow steps); {result['minutes_total']:.1f} min in all. "
      f"Written to {path}")
PY
