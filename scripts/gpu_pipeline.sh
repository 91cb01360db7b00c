#!/usr/bin/env bash
# The whole paper pipeline on one GPU, time-boxed: expert data -> VAE -> Phase 1 -> Phase 2 -> the
# closed-loop grid. Every stage resumes (a rerun skips what is done), is bounded by `timeout`, and
# logs to $FP_ROOT/logs. Sizes come from the environment, so the same script smoke-tests on a CPU:
#   FP_MODEL=tiny FP_VAE=tiny FP_WORLDS=8 FP_SEG_STEPS=60 FP_TRIALS=2 ... bash scripts/gpu_pipeline.sh
# Training stages stop at their step count or their FP_*_MIN wall-time cap, whichever comes first.
set -u
ROOT=${FP_ROOT:-runs/gpu}
MODEL=${FP_MODEL:-base}  # fpjax.model preset
VAE=${FP_VAE:-base}      # fpjax.vae preset
WORLDS=${FP_WORLDS:-1024}
SEGMENTS=${FP_SEGMENTS:-1}
SEG_STEPS=${FP_SEG_STEPS:-300}
SAMPLE_EVERY=${FP_SAMPLE_EVERY:-3}
VAE_STEPS=${FP_VAE_STEPS:-3000} VAE_MIN=${FP_VAE_MIN:-3.5} VAE_BATCH=${FP_VAE_BATCH:-64}
# Step counts set the LR schedule's length; the minute caps stop a stage early if it is slower.
P1_STEPS=${FP_P1_STEPS:-8000} P1_MIN=${FP_P1_MIN:-2.5}
P2_STEPS=${FP_P2_STEPS:-16000} P2_MIN=${FP_P2_MIN:-5}
AO_STEPS=${FP_AO_STEPS:-8000} AO_MIN=${FP_AO_MIN:-0} # > 0: also train the action-only variant
BATCH=${FP_BATCH:-128}
WARMUP=${FP_WARMUP:-300}
TRIALS=${FP_TRIALS:-20}
SPEEDS=${FP_SPEEDS:-3,4,5,6,7,8}
DTYPE=${FP_DTYPE:-bfloat16}
export PYTHONUNBUFFERED=1
mkdir -p "$ROOT/logs"
data=(--data.sim="$ROOT/data" --data.cache_dir="$ROOT/cache")
stage() { # stage NAME SECONDS cmd...: run it, log it, print its wall time, status and last lines
  local name=$1 secs=$2
  shift 2
  local t0=$SECONDS
  echo "=== $name start $(date +%T)"
  timeout "$secs" "$@" >"$ROOT/logs/$name.log" 2>&1
  local rc=$?
  echo "=== $name rc=$rc $((SECONDS - t0)) s"
  tr '\r' '\n' <"$ROOT/logs/$name.log" | grep -v warp | tail -n 5
  return $rc
}
train_args() { # train_args PREFIX RUN_DIR STEPS MINUTES BATCH: the shared loop/optim overrides
  local p=$1
  echo "--${p}run_dir=$2 --${p}loop.steps=$3 --${p}loop.max_minutes=$4 --${p}loop.batch_size=$5" \
    "--${p}loop.resume=true --${p}loop.log_every=50 --${p}loop.ckpt_every=1000" \
    "--${p}loop.compute_dtype=$DTYPE --${p}optim.total_steps=$3 --${p}optim.warmup_steps=$WARMUP" \
    "--${p}data.sim=$ROOT/data --${p}data.cache_dir=$ROOT/cache"
}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null
stage generate 420 python -m envs.generate --preset=base --out_dir="$ROOT/data" --worlds="$WORLDS" \
  --segments="$SEGMENTS" --segment_steps="$SEG_STEPS" --sample_every="$SAMPLE_EVERY" || exit 1
# shellcheck disable=SC2046  # word splitting of train_args is intended
stage vae 600 python -m train.vae --preset=base --vae="$VAE" \
  $(train_args "" "$ROOT/vae" "$VAE_STEPS" "$VAE_MIN" "$VAE_BATCH") || exit 1
# shellcheck disable=SC2046
stage phase1 900 python -m train.phase1 --preset=base --model="$MODEL" --vae_run="$ROOT/vae" \
  $(train_args "" "$ROOT/phase1" "$P1_STEPS" "$P1_MIN" "$BATCH") || exit 1
# shellcheck disable=SC2046
stage phase2 900 python -m train.phase2 --preset=base --wam.model="$MODEL" --wam.vae_run="$ROOT/vae" \
  --wam.init_from="$ROOT/phase1" $(train_args wam. "$ROOT/phase2" "$P2_STEPS" "$P2_MIN" "$BATCH") || exit 1
planners=flowpilot,depth_frozen,expert,yopo,ego
ao=()
if [ "$AO_MIN" != 0 ]; then # the paper's action-only model: no video stream, so no Phase 1
  # shellcheck disable=SC2046
  stage action_only 600 python -m train.phase2 --preset=base --wam.model="$MODEL" --wam.model.video=false \
    --wam.vae_run="$ROOT/vae" $(train_args wam. "$ROOT/action_only" "$AO_STEPS" "$AO_MIN" "$BATCH") &&
    ao=(--action_only_run="$ROOT/action_only") && planners=$planners,action_only
fi
stage evaluate 600 python -m train.evaluate --flowpilot_run="$ROOT/phase2" "${ao[@]}" --trials="$TRIALS" \
  --speeds="$SPEEDS" --out_dir="$ROOT/eval" --planners="$planners"
cat "$ROOT/eval/table.md" 2>/dev/null
