#!/usr/bin/env bash
# One device call's worth of watching a detached scripts/gpu_all.sh: print its log as it grows, return
# after WATCH_S seconds, when it is done, or when the lease nears its end (DEADLINE_EPOCH), and pack
# the results so far (logs, eval JSON/table/figures, bench output; no checkpoints) into $OUT.
# Usage: bash scripts/device_watch.sh DIR [WATCH_S]
set -u
dir=$1 watch=${2:-570}
root=$dir/runs/gpu
[ -d "$dir" ] || { echo "WATCH: NO_RUN ($dir is missing: the machine was restarted)"; exit 0; }
deadline=$(cat "$dir/DEADLINE_EPOCH" 2>/dev/null || echo 0)
end=$(($(date +%s) + watch))
[ "$deadline" -gt 0 ] && [ "$deadline" -lt "$end" ] && end=$deadline
seen=0
while :; do
  if [ -f "$root/all.log" ]; then
    n=$(wc -l <"$root/all.log")
    [ "$n" -gt "$seen" ] && sed -n "$((seen + 1)),${n}p" "$root/all.log" && seen=$n
  fi
  [ -f "$root/ALL_DONE" ] && break
  [ "$(date +%s)" -ge "$end" ] && break
  sleep 5
done
for f in "$root"/logs/*.log; do [ -f "$f" ] && tr '\r' '\n' <"$f" | grep -v warp | tail -n 3 | sed "s|^|$(basename "$f"): |"; done
if [ -n "${OUT:-}" ]; then
  (cd "$root" && tar czf "$OUT/results.tgz" --exclude='*/ckpt*' --exclude='*step_*' all.log logs eval bench \
    vae/summary.json phase1/metrics.jsonl phase2/metrics.jsonl phase2/summary.json vae/metrics.jsonl 2>/dev/null)
  ls -la "$OUT"
fi
if [ -f "$root/ALL_DONE" ]; then echo "WATCH: ALL_DONE"; elif [ "$(date +%s)" -ge "$deadline" ] && [ "$deadline" -gt 0 ]; then echo "WATCH: DEADLINE"; else echo "WATCH: RUNNING"; fi
