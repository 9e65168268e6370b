#!/usr/bin/env bash
# Train the embedded default from nothing: simulator data -> encoder pretraining -> imitation -> one DAgger
# round -> fine-tuning -> export. Sized to fit about 90 minutes on two CPU cores (README, "Training").
#
# usage: scripts/train_default.sh OUT_DIR
#
# Each stage writes OUT_DIR/.done_<stage> when it finishes and is skipped on a rerun, so a killed run resumes
# at the stage it was in (a training stage from its last checkpoint); each stage's wall time is appended to OUT_DIR/timings.tsv. The model to ship is
# OUT_DIR/export/uss-tiny.onnx (with its .text.onnx and .prompt.onnx beside it).
#
# UNTIL=STAGE stops after that stage (data_stt data_dt data_at [turnaway_stt turnaway_dt turnaway_at] vision base
# base_export dagger final export).
# Sizes come from the environment (defaults: the one-run recipe of README, "Training"); a smoke run sets them small.
# Needs the four packages installed: pip install ./clients . ./export ./sim
set -euo pipefail
source "$(dirname "$0")/serve_model.sh"

OUT=${1:?usage: scripts/train_default.sh OUT_DIR}
MAX_STEPS=${MAX_STEPS:-300}  # episode cap, 0.1 s steps (uss-sim-data's and uss-dagger's default)
STT_EPISODES=${STT_EPISODES:-40}
DT_EPISODES=${DT_EPISODES:-100}
AT_EPISODES=${AT_EPISODES:-70}
DATA_SEED=${DATA_SEED:-0}
VISION_STEPS=${VISION_STEPS:-1000}
BASE_STEPS=${BASE_STEPS:-2200}
BASE_WARMUP=${BASE_WARMUP:-50}
DAGGER_DT=${DAGGER_DT:-10}
DAGGER_STT=${DAGGER_STT:-6}
DAGGER_AT=${DAGGER_AT:-4}
DAGGER_SEED=${DAGGER_SEED:-500000}  # off the training seeds (0..) and the held-out evaluation seeds (1000000..)
FINAL_STEPS=${FINAL_STEPS:-500}
FINAL_WARMUP=${FINAL_WARMUP:-20}
# TURN_AWAY=P (> 0) adds a second data set from the start: episodes whose executed yaw is pushed off the
# teacher's at chance P per step (uss-sim-data --turn-away), so the target passes into a side camera and the
# teacher's label turns back to it (docs/ARCHITECTURE.md, "The target in a side camera, from the start of
# training"). Both training stages
# draw it at TURN_AWAY_WEIGHT against the teacher's data at 2 (and the DAgger rollouts at 1).
TURN_AWAY=${TURN_AWAY:-0}
TURN_AWAY_STT=${TURN_AWAY_STT:-15}
TURN_AWAY_DT=${TURN_AWAY_DT:-40}
TURN_AWAY_AT=${TURN_AWAY_AT:-15}
TURN_AWAY_SEED=${TURN_AWAY_SEED:-800000}  # off the training, DAgger and held-out seeds
TURN_AWAY_WEIGHT=${TURN_AWAY_WEIGHT:-1}
# LAMBDA_PRES=W and PRESENCE_POS_WEIGHT=P (uss-train --lambda-pres, --presence-pos-weight) weight L_pres in both
# training stages; unset, the paper's 0.05 and 1 (session 10's fine-tuning at 1 and 4: docs/ARCHITECTURE.md, "The
# target in a side camera, from the start of training").
LAMBDA_PRES=${LAMBDA_PRES:-}
PRESENCE_POS_WEIGHT=${PRESENCE_POS_WEIGHT:-}
PORT=${PORT:-8765}
THREADS=${THREADS:-2}
PROGRESS=${PROGRESS:-}  # set to --no-progress for logs without bars

mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
TIMINGS=$OUT/timings.tsv
# Shared by every training stage: windows of 4 context + 4 loss frames, 6 per step.
TRAIN_SHARED=(--batch-size 6 --loss-steps 4 --context-frames 4 --threads "$THREADS" --probe-windows 24
              --cache "$OUT/cache" $PROGRESS)

stage() {  # stage NAME COMMAND...: run COMMAND unless NAME is done; record its wall time
  local name=$1
  shift
  if [[ -f $OUT/.done_$name ]]; then
    echo "train_default: $name done before, skipped"
    return
  fi
  echo "train_default: $name: $*"
  local start=$SECONDS
  "$@"
  printf '%s\t%d\n' "$name" $((SECONDS - start)) >> "$TIMINGS"
  touch "$OUT/.done_$name"
  if [[ $name == "${UNTIL:-}" ]]; then
    echo "train_default: stopped after $name (UNTIL=$UNTIL)"
    exit 0
  fi
}

rollouts() {  # rollouts MODEL.onnx DATA_DIR: the DAgger round's rollouts of a served model, two streams at once
  local model=$1 out=$2 status=0
  serve_model "$model" "$PORT" "$OUT/serve.log" || status=$?
  # The server goes when this function returns, however it returns; the trap then removes itself.
  trap "kill $SERVER_PID 2>/dev/null || true; trap - RETURN" RETURN
  (( status == 0 )) || return $status
  local ws=ws://127.0.0.1:$PORT
  uss-dagger --server "$ws" --out "$out" --split dt --episodes "$DAGGER_DT" --seed "$DAGGER_SEED" \
    --max-steps "$MAX_STEPS" $PROGRESS &
  local dt=$!
  if (( DAGGER_STT > 0 )); then
    uss-dagger --server "$ws" --out "$out" --split stt --episodes "$DAGGER_STT" --seed "$DAGGER_SEED" \
      --max-steps "$MAX_STEPS" $PROGRESS || status=$?
  fi
  if (( DAGGER_AT > 0 )); then
    uss-dagger --server "$ws" --out "$out" --split at --episodes "$DAGGER_AT" --seed "$DAGGER_SEED" \
      --max-steps "$MAX_STEPS" $PROGRESS || status=$?
  fi
  wait $dt || status=$?
  return $status
}

# 1. Teacher-labelled episodes of the three splits (each episode seed = DATA_SEED + i within its split).
for split in stt dt at; do
  count_var=${split^^}_EPISODES
  if (( ${!count_var} > 0 )); then
    stage "data_$split" uss-sim-data --out "$OUT/data" --split "$split" --episodes "${!count_var}" \
      --seed "$DATA_SEED" --max-steps "$MAX_STEPS" --workers 2 $PROGRESS
  fi
done

if awk -v p="$TURN_AWAY" 'BEGIN { exit !(p > 0) }'; then  # a number: 0 and 0.0 are both off
  for split in stt dt at; do
    count_var=TURN_AWAY_${split^^}
    if (( ${!count_var} > 0 )); then
      stage "turnaway_$split" uss-sim-data --out "$OUT/turnaway" --split "$split" --episodes "${!count_var}" \
        --seed "$TURN_AWAY_SEED" --max-steps "$MAX_STEPS" --turn-away "$TURN_AWAY" --workers 2 $PROGRESS
    fi
  done
  BASE_DATA=(--data "$OUT/data" --data "$OUT/turnaway" --data-weight 2 --data-weight "$TURN_AWAY_WEIGHT")
  FINAL_DATA=(--data "$OUT/data" --data "$OUT/dagger" --data "$OUT/turnaway" --data-weight 2 --data-weight 1
              --data-weight "$TURN_AWAY_WEIGHT")
else
  BASE_DATA=(--data "$OUT/data")
  FINAL_DATA=(--data "$OUT/data" --data "$OUT/dagger" --data-weight 2 --data-weight 1)
fi

# 2. The image encoder's stand-in for PE-Spatial's pretraining, saved in PE's checkpoint layout.
stage vision uss-pretrain-vision --data "$OUT/data" --out "$OUT/vision/pe_tiny.pt" --steps "$VISION_STEPS" \
  --threads "$THREADS" --cache "$OUT/cache" $PROGRESS

# 3. Imitation from scratch on the frozen encoder (switches explained in docs/ARCHITECTURE.md). A training
#    stage killed part-way left its last checkpoint (every 200 steps): the rerun resumes it (--resume).
#    COMMAND_INPUT=1 adds --command-input, session 7's experiment (the plan also reads the previous velocity
#    command): its probe loss is far lower, but closed loop it copies its own speed and fails ("The last
#    command" there), so it is off.
BASE_START=(--config tiny --memory-length 4 --lr 1e-3 --backbone-lr-mult 1.0 --trainable-blocks 0
            --vision-checkpoint "$OUT/vision/pe_tiny.pt" --planner-init xavier --lambda-token 1.0 --petr-on-tokens
            --lambda-attn 0.5 --lambda-pos 1.0)
#    COMMAND_DROPOUT=P (with COMMAND_INPUT=1) zeroes that command on a share P of the training frames of both
#    training stages, the history dropout of "The last command" against copying it.
COMMAND_DROPOUT=${COMMAND_DROPOUT:-0}
[[ ${COMMAND_INPUT:-0} == 1 ]] && BASE_START+=(--command-input)
TRAIN_SHARED+=(--command-dropout "$COMMAND_DROPOUT")
[[ -n $LAMBDA_PRES ]] && TRAIN_SHARED+=(--lambda-pres "$LAMBDA_PRES")
[[ -n $PRESENCE_POS_WEIGHT ]] && TRAIN_SHARED+=(--presence-pos-weight "$PRESENCE_POS_WEIGHT")
[[ -f $OUT/base/uss.pt && ! -f $OUT/.done_base ]] && BASE_START=(--resume)
stage base uss-train "${BASE_START[@]}" "${BASE_DATA[@]}" --out "$OUT/base/uss.pt" --steps "$BASE_STEPS" \
  --warmup "$BASE_WARMUP" --seed 0 "${TRAIN_SHARED[@]}"

# 4. The DAgger round: the base model drives, the teacher labels every state it reaches.
stage base_export uss-export --checkpoint "$OUT/base/uss.pt" --out "$OUT/base/uss-tiny.onnx"
stage dagger rollouts "$OUT/base/uss-tiny.onnx" "$OUT/dagger"

# 5. Fine-tuning on the teacher's episodes and the relabelled rollouts (weighted 2 : 1; with TURN_AWAY, 2 : 1 : W).
FINAL_START=(--init "$OUT/base/uss.pt" --lr 3e-4)
[[ -f $OUT/final/uss.pt && ! -f $OUT/.done_final ]] && FINAL_START=(--resume)
stage final uss-train "${FINAL_START[@]}" "${FINAL_DATA[@]}" --out "$OUT/final/uss.pt" --steps "$FINAL_STEPS" \
  --warmup "$FINAL_WARMUP" --seed 1 "${TRAIN_SHARED[@]}"
stage export uss-export --checkpoint "$OUT/final/uss.pt" --out "$OUT/export/uss-tiny.onnx"

echo "train_default: done in $(awk -F'\t' '{s += $2} END {printf "%d min %d s", s / 60, s % 60}' "$TIMINGS")" \
  "(stages: $TIMINGS); model: $OUT/export/uss-tiny.onnx"
