"""The kernels of one call, in launch order, from a jax.profiler trace directory (train.trace_summary).

    python scripts/kernel_sequence.py TRACE_DIR_OR_FILE --calls=N [--call=K]

Splits the device events of a trace of N calls into N equal runs and prints call K's kernels: start
offset, gap since the previous kernel ended, duration, name. Where a per-kernel table says how much, this
says which op a kernel is (neighbours place it) and where the idle gaps fall.
"""

from __future__ import annotations

import argparse
import glob
import os

from train import trace_summary


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("trace")
    ap.add_argument("--calls", type=int, required=True)
    ap.add_argument("--call", type=int, default=-1, help="which call (default: the last)")
    args = ap.parse_args()
    path = args.trace
    if os.path.isdir(path):
        found = sorted(glob.glob(os.path.join(path, "**", "*.trace.json.gz"), recursive=True))
        if not found:
            raise SystemExit(f"no *.trace.json.gz under {path}")
        path = found[-1]
    events = sorted(trace_summary.device_events(trace_summary.read_trace(path)), key=lambda e: float(e["ts"]))
    if len(events) % args.calls:
        print(f"# {len(events)} events do not split into {args.calls} equal calls; splitting anyway")
    n = len(events) // args.calls
    run = events[args.call * n : (args.call + 1) * n] if args.call >= 0 else events[-n:]
    t0, end = float(run[0]["ts"]), float(run[0]["ts"])
    print(f"# {path}: {n} kernels per call; start_us gap_us dur_us name")
    for e in run:
        ts, dur = float(e["ts"]), float(e["dur"])
        print(f"{ts - t0:9.1f} {ts - end:7.1f} {dur:7.1f} {e['name'][:120]}")
        end = max(end, ts + dur)


if __name__ == "__main__":
    main()
