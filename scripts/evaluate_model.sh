#!/usr/bin/env bash
# Evaluate a model closed-loop through a real uss-serve, in blocks of 10 held-out episodes, two at a time.
#
# usage: scripts/evaluate_model.sh MODEL.onnx OUT_DIR CELL...
#   CELL is SPLIT:PROMPT:SEED (e.g. dt:box:1000000 runs seeds 1000000..1000009 of DT with box prompts).
#
# Each block writes OUT_DIR/SPLIT_PROMPT_SEED.{md,json} (uss-eval's report) and is skipped on a rerun if that
# report exists; at the end every report is pooled per cell into OUT_DIR/summary.{md,json} (uss-eval-summary).
# Why a script: the README's evaluation tables are many such blocks, and they should be rerun exactly.
# PORT (default 8790), EPISODES (default 10) and SERVE_ARGS (more uss-serve arguments, split on spaces, e.g.
# "--max-yaw-rate 0.8") come from the environment.
set -euo pipefail
source "$(dirname "$0")/serve_model.sh"

MODEL=${1:?usage: scripts/evaluate_model.sh MODEL.onnx OUT_DIR SPLIT:PROMPT:SEED...}
OUT=${2:?usage: scripts/evaluate_model.sh MODEL.onnx OUT_DIR SPLIT:PROMPT:SEED...}
shift 2
(( $# > 0 )) || { echo "evaluate_model: name at least one SPLIT:PROMPT:SEED cell" >&2; exit 2; }
PORT=${PORT:-8790}
EPISODES=${EPISODES:-10}
mkdir -p "$OUT"
# A rerun skips the blocks already in OUT_DIR, so it must serve the model as they were served: the reports of
# two server settings would otherwise be pooled as one model's.
if [[ -f $OUT/serve_args && $(cat "$OUT/serve_args") != "${SERVE_ARGS:-}" ]]; then
  echo "evaluate_model: $OUT was evaluated with SERVE_ARGS='$(cat "$OUT/serve_args")', not '${SERVE_ARGS:-}';" \
    "use another OUT_DIR" >&2
  exit 2
fi
printf '%s' "${SERVE_ARGS:-}" > "$OUT/serve_args"

status=0
# shellcheck disable=SC2086  # SERVE_ARGS is a list of words
serve_model "$MODEL" "$PORT" "$OUT/serve.log" ${SERVE_ARGS:-} || status=$?
trap 'kill $SERVER_PID 2>/dev/null || true' EXIT
(( status == 0 )) || exit 1

block() {  # block SPLIT:PROMPT:SEED
  local split prompt seed
  IFS=: read -r split prompt seed <<< "$1"
  local table=$OUT/${split}_${prompt}_${seed}
  [[ -f $table.json ]] && return 0
  uss-eval --server "ws://127.0.0.1:$PORT" --split "$split" --prompt "$prompt" --episodes "$EPISODES" \
    --seed "$seed" --table "$table" --no-progress > "$table.log" 2>&1
  echo "evaluate_model: $split $prompt from $seed: $(sed -n 5p "$table.md")"  # the table's one row
}

pending=()
for cell in "$@"; do
  block "$cell" &
  pending+=($!)
  if (( ${#pending[@]} == 2 )); then
    for pid in "${pending[@]}"; do wait "$pid" || status=$?; done
    pending=()
  fi
done
for pid in "${pending[@]}"; do wait "$pid" || status=$?; done

uss-eval-summary "$OUT"/*_*_*.json --out "$OUT/summary"
exit $status
