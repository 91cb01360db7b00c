"""fpjax.trace_summary on a hand-written trace: counts, overlap-aware busy time, ranking."""

import gzip
import json

import pytest

from fpjax import trace_summary


def _trace(path):
    events = [
        {"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/host:CPU"}},
        {"ph": "M", "pid": 2, "name": "process_name", "args": {"name": "/device:GPU:0"}},
        {"ph": "X", "pid": 1, "tid": 0, "ts": 0.0, "dur": 1000.0, "name": "host work"},
        {"ph": "X", "pid": 2, "tid": 7, "ts": 0.0, "dur": 10.0, "name": "gemm"},
        {"ph": "X", "pid": 2, "tid": 8, "ts": 5.0, "dur": 10.0, "name": "gemm"},  # overlaps by 5
        {"ph": "X", "pid": 2, "tid": 7, "ts": 40.0, "dur": 4.0, "name": "fusion"},
        {"ph": "X", "pid": 2, "tid": 7, "ts": 96.0, "dur": 4.0, "name": "fusion"},
        {"ph": "X", "pid": 2, "tid": 7, "ts": 60.0, "dur": 2.0, "name": "loop_add_fusion_7"},
        {"ph": "X", "pid": 2, "tid": 7, "ts": 70.0, "dur": 6.0, "name": "nvjet_sm90_tst_128x160"},
    ]
    with gzip.open(path, "wt") as f:
        json.dump({"traceEvents": events}, f)


def test_summarize_counts_device_kernels_only(tmp_path):
    p = str(tmp_path / "x.trace.json.gz")
    _trace(p)
    s = trace_summary.summarize(p, calls=2)
    assert s["kernels"] == 3.0  # 6 device events over 2 calls; the host event is not a kernel
    assert s["kernel_ms"] == pytest.approx(36e-3 / 2)
    assert s["busy_ms"] == pytest.approx(31e-3 / 2)  # 0-15 once, plus 4 + 4 + 2 + 6
    assert s["span_ms"] == pytest.approx(100e-3 / 2)
    assert s["busy_frac"] == pytest.approx(0.31)
    assert [r["name"] for r in s["top"]] == ["gemm", "fusion", "nvjet_sm90_tst_128x160", "loop_add_fusion_7"]
    assert s["top"][0]["share"] == pytest.approx(20 / 36)
    # cuBLAS's gemm and the nvjet kernel are both matmuls; the fusion's number is dropped
    kinds = {r["kind"]: (r["count"], r["ms"]) for r in s["by_kind"]}
    assert kinds == {"matmul": (1.5, pytest.approx(13e-3)), "fusion": (1.0, pytest.approx(4e-3)),
                     "loop_add": (0.5, pytest.approx(1e-3))}  # fmt: skip
    assert [r["kind"] for r in s["by_kind"]] == ["matmul", "fusion", "loop_add"]
    assert "by kind: matmul 72%" in trace_summary.format_table(s, "t")
    assert "gemm" in trace_summary.format_table(s, "t")


def test_host_top_lists_only_host_events_per_call(tmp_path):
    p = str(tmp_path / "x.trace.json.gz")
    _trace(p)
    top = trace_summary.host_top(p, calls=2)
    assert top == [{"name": "host work", "count": 0.5, "us": 500.0}]  # no kernel among them
