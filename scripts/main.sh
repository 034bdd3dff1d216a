#!/usr/bin/env bash
# The main job: a fresh virtual environment, then train the CPU-sized CATok (`small` preset) on the
# bundled Meta-World MT10 demonstrations and print its evaluation on held-out episodes.
# Usage: bash scripts/main.sh [OUT_DIR]   (about 10 minutes on 2 CPU cores)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-runs/main}"
python3 -m venv .venv-main
.venv-main/bin/pip install -q --upgrade pip
.venv-main/bin/pip install -q -c constraints.txt -e .
.venv-main/bin/catok train --data metaworld-mt10 --preset small --out "$OUT" --threads 2
# How far this 10-minute tokenizer is from the 2-hour learning-curve benchmark.
.venv-main/bin/python - "$OUT/eval.json" benchmarks/results/core.json <<'PY'
import json, sys
run = json.load(open(sys.argv[1]))
try:
    core = json.load(open(sys.argv[2]))
except FileNotFoundError:
    sys.exit(0)
print(f"\nThis run (preset small, held-out episodes): MSE {run['mse']:.5f}, VRR@0.02 {run['vrr']['0.02']:.3f} (1 flow step)")
for point in core["curve"]:
    print(f"benchmarks/results/core.json at {point['minutes']:.0f} min of training: MSE {point['mse']:.5f}, "
          f"VRR@0.02 {point['vrr']['0.02']:.3f}")
PY
