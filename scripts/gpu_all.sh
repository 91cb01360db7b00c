#!/usr/bin/env bash
# Everything one GPU lease should produce, meant to run detached (setsid) from a snapshot of the repo
# so that the lease's later calls only watch it (scripts/device_watch.sh): the pipeline
# (scripts/gpu_pipeline.sh) first, then the benchmarks (scripts/device_bench.sh). Progress goes to
# $FP_ROOT/all.log; $FP_ROOT/ALL_DONE marks the end.
set -u
export FP_ROOT=${FP_ROOT:-runs/gpu} PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false FP_NO_INSTALL=1
mkdir -p "$FP_ROOT/bench"
{
  echo "=== gpu_all start $(date +%T) $(git rev-parse --short HEAD 2>/dev/null)"
  bash scripts/gpu_pipeline.sh
  echo "=== pipeline exit $?"
  OUT="$FP_ROOT/bench" bash scripts/device_bench.sh ${FP_BENCH_PARTS:-env export gen train}
  echo "=== gpu_all end $(date +%T)"
} >>"$FP_ROOT/all.log" 2>&1
touch "$FP_ROOT/ALL_DONE"
