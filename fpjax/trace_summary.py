"""Where device time goes: a jax.profiler trace of a few calls, reduced to a kernel table.

`profile(fn, calls, log_dir)` traces `calls` blocking calls of `fn()` (after one untimed call) with
`jax.profiler.trace` and returns `summarize(path)` of the ``*.trace.json.gz`` it wrote. `summarize`
reads that Chrome-trace JSON and, over the events of the device processes (names starting with
``/device:`` or naming a GPU, e.g. ``/device:GPU:0``; none on a CPU backend), reports:

  kernels        events per call
  kernel_ms      summed kernel time per call
  busy_ms        time per call during which at least one kernel ran (overlaps counted once)
  span_ms        first kernel start to last kernel end, per call
  busy_frac      busy / span: near 1 means the device never waits; far below 1 means launch-bound
  top            the kernels with the most summed time: name, count per call, ms per call, share
  by_kind        the same summed over kinds (`kernel_kind`): matmul, or XLA's fusion kind
                 (loop_add, input_reduce, input_transpose, ...), best first: where the step's
                 time goes beyond the top few kernels

This is the "count the work first" tool of METHOD.md: kernels per call times a few microseconds each
is the launch floor that batch-1 latency cannot go under without fewer, larger kernels.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re

import jax


def read_trace(path: str) -> dict:
    """The Chrome-trace JSON of a ``*.trace.json.gz`` (or plain ``.json``) file."""
    with gzip.open(path, "rt") if path.endswith(".gz") else open(path) as f:
        return json.load(f)


def device_events(trace: dict) -> list[dict]:
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    names = {
        e["pid"]: e["args"]["name"]
        for e in events
        if e.get("ph") == "M" and e.get("name") == "process_name" and "args" in e
    }
    device_pids = {pid for pid, n in names.items() if str(n).startswith("/device:") or "GPU" in str(n)}
    return [e for e in events if e.get("ph") == "X" and e.get("pid") in device_pids and "dur" in e]


_MATMUL = re.compile(r"gemm|nvjet|cublas|cutlass|xmma|sm90_|sm80_|ampere_")


def kernel_kind(name: str) -> str:
    """'matmul' for GEMM kernels (cuBLAS, CUTLASS, XLA's Triton gemm fusions: names with gemm, nvjet,
    cublas, cutlass, xmma or an sm80_/sm90_ tag), else XLA's fusion kind without its number
    ('loop_add_fusion_7' -> 'loop_add', 'input_reduce_fusion' -> 'input_reduce'), else the name."""
    if _MATMUL.search(name):
        return "matmul"
    head = name.split("_fusion")[0] if "_fusion" in name else re.sub(r"[._]\d+$", "", name)
    return head or name


def host_events(trace: dict) -> list[dict]:
    """Complete events of every other process (the host threads: dispatch, runtime, launches)."""
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    device = {id(e) for e in device_events(trace)}
    return [e for e in events if e.get("ph") == "X" and "dur" in e and id(e) not in device]


def host_top(path: str, calls: int = 1, top: int = 25) -> list[dict]:
    """The host events with the most summed (inclusive: nested events count in each) time per call:
    where a batch-1 call's wall time goes beyond its kernels."""
    events = host_events(read_trace(path))
    per_name = collections.defaultdict(lambda: [0, 0.0])
    for e in events:
        per_name[e["name"]][0] += 1
        per_name[e["name"]][1] += float(e["dur"])
    ranked = sorted(per_name.items(), key=lambda kv: -kv[1][1])[:top]
    return [{"name": n[:90], "count": c / calls, "us": us / calls} for n, (c, us) in ranked]


def _union_us(intervals: list[tuple[float, float]]) -> float:
    total, end = 0.0, -float("inf")
    for a, b in sorted(intervals):
        if b > end:
            total += b - max(a, end)
            end = b
    return total


def summarize(path: str, calls: int = 1, top: int = 12) -> dict:
    """Kernel table of one trace file (see the module docstring); times are per call."""
    events = device_events(read_trace(path))
    out = {"trace": path, "calls": calls, "kernels": len(events) / calls}
    if not events:
        empty = dict(kernel_ms=0.0, busy_ms=0.0, span_ms=0.0, busy_frac=float("nan"), top=[], by_kind=[])
        return dict(out, **empty)
    iv = [(float(e["ts"]), float(e["ts"]) + float(e["dur"])) for e in events]
    kernel_us = sum(b - a for a, b in iv)
    span_us = max(b for _, b in iv) - min(a for a, _ in iv)
    per_name = collections.defaultdict(lambda: [0, 0.0])
    for e in events:
        per_name[e["name"]][0] += 1
        per_name[e["name"]][1] += float(e["dur"])
    ranked = sorted(per_name.items(), key=lambda kv: -kv[1][1])[:top]
    per_kind = collections.defaultdict(lambda: [0, 0.0])
    for n, (c, us) in per_name.items():
        kind = per_kind[kernel_kind(n)]
        kind[0] += c
        kind[1] += us
    busy_us = _union_us(iv)
    return dict(
        out,
        kernel_ms=kernel_us / calls / 1e3,
        busy_ms=busy_us / calls / 1e3,
        span_ms=span_us / calls / 1e3,
        busy_frac=busy_us / span_us if span_us > 0 else float("nan"),
        top=[
            {"name": n[:90], "count": c / calls, "ms": us / calls / 1e3, "share": us / kernel_us}
            for n, (c, us) in ranked
        ],
        by_kind=[
            {"kind": k, "count": c / calls, "ms": us / calls / 1e3, "share": us / kernel_us}
            for k, (c, us) in sorted(per_kind.items(), key=lambda kv: -kv[1][1])
        ],
    )


def profile(fn, calls: int, log_dir: str, top: int = 12) -> dict:
    """Trace `calls` blocking calls of `fn()` (one warm call first) and summarize the trace."""
    jax.block_until_ready(fn())
    os.makedirs(log_dir, exist_ok=True)
    before = set(glob.glob(os.path.join(log_dir, "**", "*.trace.json.gz"), recursive=True))
    with jax.profiler.trace(log_dir, create_perfetto_trace=False):
        for _ in range(calls):
            jax.block_until_ready(fn())
    new = sorted(set(glob.glob(os.path.join(log_dir, "**", "*.trace.json.gz"), recursive=True)) - before)
    if not new:
        raise RuntimeError(f"jax.profiler wrote no *.trace.json.gz under {log_dir}")
    return summarize(new[-1], calls, top)


def format_table(s: dict, title: str) -> str:
    lines = [
        f"{title}: {s['kernels']:.0f} kernels/call, kernel {s['kernel_ms']:.3f} ms, "
        f"busy {s['busy_ms']:.3f} ms, span {s['span_ms']:.3f} ms, busy/span {s['busy_frac']:.2f}"
    ]
    if s["by_kind"]:
        kinds = ", ".join(f"{r['kind']} {r['share']:.0%} (x{r['count']:.0f})" for r in s["by_kind"][:8])
        lines.append(f"  by kind: {kinds}")
    for r in s["top"]:
        lines.append(f"  {r['ms']:8.3f} ms {r['share']:6.1%} x{r['count']:<6.1f} {r['name']}")
    return "\n".join(lines)
