#!/usr/bin/env bash
# Everything one GPU lease should produce, meant to run detached (setsid) from a snapshot of the repo
# so that the lease's later calls only watch it (scripts/device_watch.sh): the benchmarks
# (scripts/device_bench.sh, about 9 minutes) and the pipeline (scripts/gpu_pipeline.sh), in the order
# FP_ORDER gives (default: benchmarks first; they are short and three issues wait on them). Progress
# goes to $FP_ROOT/all.log; $FP_ROOT/ALL_DONE marks the end.
set -u
export FP_ROOT=${FP_ROOT:-runs/gpu} PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false FP_NO_INSTALL=1
mkdir -p "$FP_ROOT/bench"
{
  echo "=== gpu_all start $(date +%T) $(git rev-parse --short HEAD 2>/dev/null)"
  for part in ${FP_ORDER:-bench pipeline}; do
    case $part in
      bench) OUT="$FP_ROOT/bench" bash scripts/device_bench.sh ${FP_BENCH_PARTS:-env export gen train} ;;
      pipeline) bash scripts/gpu_pipeline.sh ;;
    esac
    echo "=== $part exit $?"
  done
  echo "=== gpu_all end $(date +%T)"
} >>"$FP_ROOT/all.log" 2>&1
touch "$FP_ROOT/ALL_DONE"
