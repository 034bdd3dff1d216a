#!/usr/bin/env bash
# The test suite: a fresh virtual environment with every optional extra, then pytest.
# Usage: bash scripts/test.sh [PYTEST_ARGS...]
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv-test
.venv-test/bin/pip install -q --upgrade pip
.venv-test/bin/pip install -q -c constraints.txt -e ".[all]"
.venv-test/bin/python -m pytest "$@"
