#!/usr/bin/env bash
# Train, evaluate and ship a pretrained tokenizer inside the package, loadable by name afterwards:
#   CATokTokenizer.from_pretrained(NAME) / CATokProcessor.from_pretrained(NAME).
#
# Usage: bash scripts/train_shipped.sh [PRESET] [NAME]
#   bash scripts/train_shipped.sh                          # the default (no preset, K from the data) -> metaworld-mt10
#   bash scripts/train_shipped.sh k8 metaworld-mt10-k8     # a K=8 preset      -> metaworld-mt10-k8
#   EXTRA_TRAIN=metaworld-mt10-extra FROM_RUN=runs/main MADE_BY="bash scripts/main.sh" \
#     bash scripts/train_shipped.sh default metaworld-mt10   # ships the main job's run (what ships now)
#
# Steps: 1. catok train --data DATA --extra-train EXTRA_TRAIN [--preset PRESET] --out RUNS/shipped-<PRESET> --threads THREADS
#        2. catok eval on the held-out episodes of that run (its split.json) -> RUNS/shipped-<PRESET>/eval.json
#        3. the tokenizer folder + eval.json + model card (README.md) + processor files
#           -> DEST/NAME (written atomically by CATokProcessor.save_pretrained)
# Environment (all optional): DATA (metaworld-mt10), EXTRA_TRAIN (more training episodes, the held-out ones
# stay DATA's; none by default; the main job's is metaworld-mt10-extra), THREADS (2), RUNS (runs), DEST (src/catok/pretrained),
# TRAIN_ARGS (extra `catok train` arguments, e.g. "--steps 20" for a smoke run), PYTHON (python), CATOK (catok),
# FROM_RUN (a folder that `catok train --data DATA --preset PRESET` already wrote, e.g. the main job's
# runs/main: step 1 is skipped and that run is evaluated and shipped; the card names its command),
# MADE_BY (with FROM_RUN: the command that made that run, for the card, when it was not `catok train`,
# e.g. "python benchmarks/core_curve.py --minutes 120 --threads 2"), TRAINED_ON (the card's training data
# when it is more than DATA, the data the held-out episodes come from).
set -euo pipefail
cd "$(dirname "$0")/.."

PRESET=${1:-default}
NAME=${2:-metaworld-mt10}
DATA=${DATA:-metaworld-mt10}
EXTRA_TRAIN=${EXTRA_TRAIN:-}
EXTRA=()
if [ -n "$EXTRA_TRAIN" ]; then EXTRA=(--extra-train "$EXTRA_TRAIN"); fi
THREADS=${THREADS:-2}
RUNS=${RUNS:-runs}
DEST=${DEST:-src/catok/pretrained}
PYTHON=${PYTHON:-python}
CATOK=${CATOK:-catok}
TRAIN_ARGS=${TRAIN_ARGS:-}

PRESET_ARGS=()
if [ "$PRESET" != "default" ]; then PRESET_ARGS=(--preset "$PRESET"); fi
RUN="${FROM_RUN:-$RUNS/shipped-$PRESET}"

# shellcheck disable=SC2086  # TRAIN_ARGS is a list of words
TRAIN=("$CATOK" train --data "$DATA" "${EXTRA[@]}" "${PRESET_ARGS[@]}" --out "$RUN" --threads "$THREADS" --no-eval $TRAIN_ARGS)
EVAL=("$CATOK" eval --tokenizer "$RUN" --data "$DATA" --episodes val --threads "$THREADS" --json "$RUN/eval.json")

if [ -z "${FROM_RUN:-}" ]; then
  echo "+ ${TRAIN[*]}"
  "${TRAIN[@]}"
else
  if [ -n "${MADE_BY:-}" ]; then
    TRAIN=("$MADE_BY")
  else
    TRAIN=("$CATOK" train --data "$DATA" "${EXTRA[@]}" "${PRESET_ARGS[@]}" --out "$RUN")
  fi
  echo "shipping the existing run $RUN (made by: ${TRAIN[*]})"
fi
echo "+ ${EVAL[*]}"
"${EVAL[@]}"

if [ -z "${FROM_RUN:-}" ]; then
  COMMAND="bash scripts/train_shipped.sh $PRESET $NAME   # = ${TRAIN[*]} && ${EVAL[*]}"
else
  SHIP="FROM_RUN=$RUN bash scripts/train_shipped.sh $PRESET $NAME"
  if [ -n "$EXTRA_TRAIN" ]; then SHIP="EXTRA_TRAIN=$EXTRA_TRAIN $SHIP"; fi
  COMMAND="${TRAIN[*]} && $SHIP   # = ${EVAL[*]} and shipping"
fi
DEFAULT_TRAINED_ON="$DATA"
if [ -n "$EXTRA_TRAIN" ]; then DEFAULT_TRAINED_ON="$DATA + $EXTRA_TRAIN (training only); held out: the episodes of $DATA in split.json"; fi
"$PYTHON" - "$RUN" "$DEST/$NAME" "${TRAINED_ON:-$DEFAULT_TRAINED_ON}" "$COMMAND" <<'EOF'
import shutil
import sys
from pathlib import Path

from catok.processor import CATokProcessor

run, dest, data, command = sys.argv[1:]
proc = CATokProcessor.from_pretrained(run)  # picks up run/eval.json as the card's metrics
path = proc.save_pretrained(dest, data=data, command=command)
# The held-out episodes, so that `catok eval --tokenizer NAME --episodes val` reproduces the card.
shutil.copyfile(Path(run) / "split.json", Path(path) / "split.json")
print(f"shipped {proc.tokenizer!r} -> {path}")
EOF
