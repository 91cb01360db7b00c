#!/usr/bin/env bash
# One device call: the joint-attention check, train.bench with traces, the plan's optimized HLO and
# both programs' kernel sequences, all under $OUT. Usage there (after the .whl install line):
#   bash scripts/device_anatomy.sh [extra train.bench flags]
set -u
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
echo "=== check $(date +%T)"
timeout "${FP_CHECK_S:-200}" python scripts/check_joint_attention.py --batch=4 2>&1 | grep -v "^Failed to import" | tee "$OUT/check.txt"
echo "=== bench $(date +%T)"
rm -rf /tmp/fp_prof
XLA_FLAGS="${XLA_FLAGS:-} --xla_dump_to=/tmp/fp_dump --xla_dump_hlo_module_re=jit_plan" \
  timeout "${FP_TRAIN_S:-260}" python -m train.bench --sweep= --profile_dir=/tmp/fp_prof \
  --out="$OUT/train_bench.json" "$@" 2>&1 | grep -v "^Failed to import" | tee "$OUT/train_bench.txt"
echo "=== sequences $(date +%T)"
[ -d /tmp/fp_prof/plan ] && python scripts/kernel_sequence.py /tmp/fp_prof/plan --calls=20 > "$OUT/plan_seq.txt"
[ -d /tmp/fp_prof/step ] && python scripts/kernel_sequence.py /tmp/fp_prof/step --calls=5 > "$OUT/step_seq.txt"
mkdir -p "$OUT/hlo" && find /tmp/fp_dump -name "*jit_plan.*after_optimizations.txt" -exec cp {} "$OUT/hlo/" \; 2>/dev/null
ls -la "$OUT" "$OUT/hlo"
echo "=== done $(date +%T)"
