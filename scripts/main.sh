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
