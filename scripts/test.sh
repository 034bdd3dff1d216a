#!/usr/bin/env bash
# The test suite, in two environments:
#  1. .venv-test: the package with every optional extra (torch 2.13, transformers 5), then pytest;
#  2. .venv-lerobot: LeRobot's pins (lerobot 0.4.4, torch 2.10, transformers 4.57) and the package,
#     then the tests that need LeRobot and the processor / shipped-tokenizer tests, so the same
#     folders are checked on both stacks (tests/golden/shipped_ids.json: the same ids in both).
# Usage: bash scripts/test.sh [PYTEST_ARGS...]
#   Options (-x, -k EXPR, ...) go to both runs. Test paths given pick what runs: the LeRobot run
#   keeps those among its own files (and is skipped when none is). CATOK_LEROBOT=0 skips it;
#   CATOK_LEROBOT=only runs it alone.
set -euo pipefail
cd "$(dirname "$0")/.."

LEROBOT_TESTS=(tests/test_lerobot.py tests/test_processor.py tests/test_shipped.py)
mode="${CATOK_LEROBOT:-1}"

if [ "$mode" != only ]; then
    python3 -m venv .venv-test
    .venv-test/bin/pip install -q --upgrade pip
    .venv-test/bin/pip install -q -c constraints.txt -e ".[all]"
    .venv-test/bin/python -m pytest "$@"
fi
[ "$mode" = 0 ] && exit 0

# Split the arguments into test paths (they exist, less any ::node suffix) and everything else.
opts=()
paths=()
for a in "$@"; do
    if [ -e "${a%%::*}" ]; then paths+=("$a"); else opts+=("$a"); fi
done
selected=()
if [ ${#paths[@]} -eq 0 ]; then
    selected=("${LEROBOT_TESTS[@]}")
else
    for p in "${paths[@]}"; do
        target="$(realpath "${p%%::*}")"
        for t in "${LEROBOT_TESTS[@]}"; do
            file="$(realpath "$t")"
            if [ "$file" = "$target" ]; then
                selected+=("$p")
            elif [ -d "$target" ] && [[ "$file" == "$target"/* ]]; then
                selected+=("$t")
            fi
        done
    done
fi
if [ ${#selected[@]} -eq 0 ]; then
    echo "LeRobot environment: none of the paths given is among ${LEROBOT_TESTS[*]}; skipped"
    exit 0
fi

python3 -m venv .venv-lerobot
.venv-lerobot/bin/pip install -q --upgrade pip
.venv-lerobot/bin/pip install -q "lerobot[transformers-dep]==0.4.4" torch==2.10.0
.venv-lerobot/bin/pip install -q -e ".[baselines,test]" torch==2.10.0
echo "LeRobot environment: $(.venv-lerobot/bin/python -c 'import lerobot, torch, transformers;
print(f"lerobot {lerobot.__version__}, torch {torch.__version__}, transformers {transformers.__version__}")')"
status=0
.venv-lerobot/bin/python -m pytest "${selected[@]}" ${opts[@]+"${opts[@]}"} || status=$?
if [ "$status" -eq 5 ]; then  # every selected test deselected by the options given: nothing failed
    echo "LeRobot environment: no test selected by the options given"
    status=0
fi
exit "$status"
