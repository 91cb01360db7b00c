"""The work in an exported ONNX graph (FLOPs, bytes, kernels) and a Jetson Orin NX roofline from it.

Counted from the graph itself after ONNX shape inference, so it is the deployed computation (the
folded sampler, the unrolled steps, the encoder), not the model's closed form:
  * FLOPs: 2 per multiply-add of every MatMul, Gemm and Conv;
  * bytes: of each such node and of every LayerNormalization and Softmax, its inputs and output at
    their dtypes (a weight is read once per node that uses it: at batch 1 nothing stays in the Orin's
    4 MB L2 between steps); element-wise nodes are assumed fused into their neighbours, as TensorRT does;
  * kernels: those nodes, one launch each.
Estimate (a planning roofline, not a measurement): per node the larger of its FLOPs at `compute_eff`
of the FP16 tensor peak and its bytes at `memory_eff` of the bandwidth, plus `launch_us` per kernel.
Orin NX 16 GB figures from fpjax.base.hardware (Super mode: 9.6 TFLOP/s FP16 dense, 102.4 GB/s).
"""

from __future__ import annotations

import math

import numpy as np
import onnx
from onnx import numpy_helper, shape_inference

from fpjax.base import hardware

HEAVY = ("MatMul", "Gemm", "Conv")
KERNELS = (*HEAVY, "LayerNormalization", "Softmax")


def _shapes(model: onnx.ModelProto, float_bytes: int | None) -> dict[str, tuple[tuple[int, ...], int]]:
    """name -> (shape, bytes per element) of every tensor shape inference could type; floating-point
    tensors at `float_bytes` each where given (a float32 graph costed as its FP16 deployment)."""
    inferred = shape_inference.infer_shapes(model, data_prop=True)
    out = {}
    for vi in (*inferred.graph.input, *inferred.graph.value_info, *inferred.graph.output):
        t = vi.type.tensor_type
        dims = [d.dim_value if d.HasField("dim_value") else None for d in t.shape.dim]
        if t.HasField("shape") and all(d is not None for d in dims):
            out[vi.name] = (tuple(dims), np.dtype(onnx.helper.tensor_dtype_to_np_dtype(t.elem_type)))
    for init in model.graph.initializer:
        arr = numpy_helper.to_array(init)
        out[init.name] = (arr.shape, arr.dtype)
    return {
        k: (shape, float_bytes if float_bytes and dt.kind == "f" else dt.itemsize)
        for k, (shape, dt) in out.items()
    }


def _node_flops(node, shapes) -> int:
    get = lambda i: shapes.get(node.input[i], (None, 0))[0]  # noqa: E731
    if node.op_type == "MatMul":
        a, b = get(0), get(1)
        if a is None or b is None:
            raise ValueError(f"graph_cost: shape inference left the inputs of MatMul {node.name!r} unknown")
        m, k = (1, a[0]) if len(a) == 1 else a[-2:]
        n = b[-1] if len(b) > 1 else 1
        batch = (
            math.prod(np.broadcast_shapes(tuple(a[:-2]), tuple(b[:-2]))) if len(a) > 2 or len(b) > 2 else 1
        )
        return 2 * batch * m * k * n
    if node.op_type == "Gemm":
        a, b = get(0), get(1)
        trans_a = any(at.name == "transA" and at.i for at in node.attribute)
        m, k = (a[1], a[0]) if trans_a else a
        trans_b = any(at.name == "transB" and at.i for at in node.attribute)
        n = b[0] if trans_b else b[1]
        return 2 * m * k * n
    if node.op_type == "Conv":
        w = get(1)
        out = shapes.get(node.output[0], (None, 0))[0]
        if w is None or out is None:
            raise ValueError(f"graph_cost: no shape for Conv {node.name!r}")
        # The weight (O, I / group, kh, kw) already holds each output's inputs, grouped or not.
        return 2 * math.prod(out) * math.prod(w[1:])
    return 0


def _tensor_bytes(name, shapes) -> int:
    shape, size = shapes.get(name, (None, 0))
    return 0 if shape is None else math.prod(shape) * size


def graph_cost(path_or_model, float_bytes: int | None = None) -> dict:
    """FLOPs, bytes and kernel count of the graph (module docstring); `float_bytes`: see `_shapes`."""
    model = onnx.load(path_or_model) if isinstance(path_or_model, str) else path_or_model
    shapes = _shapes(model, float_bytes)
    rows = []
    for node in model.graph.node:
        if node.op_type not in KERNELS:
            continue
        flops = _node_flops(node, shapes)
        moved = sum(_tensor_bytes(n, shapes) for n in (*node.input, *node.output) if n)
        rows.append((node.op_type, flops, moved))
    return {
        "flops": sum(r[1] for r in rows),
        "bytes": sum(r[2] for r in rows),
        "kernels": len(rows),
        "by_op": {op: sum(1 for r in rows if r[0] == op) for op in KERNELS},
        "rows": rows,
    }


def orin_nx_ms(
    cost: dict, *, compute_eff: float = 0.25, memory_eff: float = 0.6, launch_us: float = 5.0
) -> float:
    """Roofline milliseconds of `graph_cost`'s nodes on an Orin NX (module docstring)."""
    peak, bw = compute_eff * hardware.ORIN_NX_FP16_FLOPS, memory_eff * hardware.ORIN_NX_BYTES_PER_S
    seconds = sum(max(flops / peak, moved / bw) for _, flops, moved in cost["rows"])
    return 1e3 * seconds + 1e-3 * launch_us * cost["kernels"]


def summary(path_or_model, float_bytes: int | None = 2) -> dict:
    """graph_cost without its rows, with the Orin NX estimate; floats costed as FP16 by default (the
    deployment precision, export.onnx --fp16), whatever the graph's own dtype."""
    cost = graph_cost(path_or_model, float_bytes)
    return {
        "gflop": cost["flops"] / 1e9,
        "mbytes": cost["bytes"] / 1e6,
        "kernels": cost["kernels"],
        "by_op": cost["by_op"],
        "orin_nx_ms": orin_nx_ms(cost),
    }
