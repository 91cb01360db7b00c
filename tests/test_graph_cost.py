"""export/graph_cost.py: FLOPs and bytes of hand-built graphs in closed form, and of the exported
planner against fpjax.model_cost's closed-form count of the same computation."""

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

from onnx import TensorProto as TP  # noqa: E402
from onnx import helper as H  # noqa: E402
from onnx import numpy_helper  # noqa: E402

from export import graph_cost as gc  # noqa: E402
from export import onnx as eo  # noqa: E402
from export import torch as et  # noqa: E402
from fpjax import model_cost  # noqa: E402
from fpjax.base import model_spec as ms  # noqa: E402


def test_hand_built_graph_in_closed_form():
    w_gemm = numpy_helper.from_array(np.zeros((5, 4), np.float32), "wg")
    w_conv = numpy_helper.from_array(np.zeros((4, 2, 3, 3), np.float32), "wc")
    nodes = [
        H.make_node("MatMul", ["a", "b"], ["ab"]),  # (2, 3, 4) @ (4, 5)
        H.make_node("Gemm", ["g", "wg"], ["gy"], transB=1),  # (3, 4) @ (5, 4)^T
        H.make_node("Conv", ["x", "wc"], ["cy"], pads=[1, 1, 1, 1]),  # (1, 2, 8, 8) -> (1, 4, 8, 8)
        H.make_node("Relu", ["cy"], ["r"]),  # element-wise: fused, not a kernel
        H.make_node("LayerNormalization", ["ab", "s"], ["ln"], axis=-1),
    ]
    f = lambda n, s: H.make_tensor_value_info(n, TP.FLOAT, s)  # noqa: E731
    graph = H.make_graph(
        nodes, "g", [f("a", [2, 3, 4]), f("b", [4, 5]), f("g", [3, 4]), f("x", [1, 2, 8, 8]), f("s", [5])],
        [f("gy", [3, 5]), f("r", [1, 4, 8, 8]), f("ln", [2, 3, 5])], [w_gemm, w_conv],
    )  # fmt: skip
    model = H.make_model(graph, opset_imports=[H.make_opsetid("", 17)])
    cost = gc.graph_cost(model)
    assert cost["flops"] == 2 * (2 * 3 * 4 * 5) + 2 * (3 * 4 * 5) + 2 * (4 * 8 * 8) * (2 * 3 * 3)
    assert cost["kernels"] == 4 and cost["by_op"]["Conv"] == 1
    elems = (24 + 20 + 30) + (12 + 20 + 15) + (128 + 72 + 256) + (30 + 5 + 30)
    assert cost["bytes"] == 4 * elems
    assert gc.graph_cost(model, float_bytes=2)["bytes"] == 2 * elems
    # Every node here is tiny: the estimate is its launches, plus its bytes at the Orin's bandwidth.
    want = sum(max(fl / (0.25 * model_cost.ORIN_NX_FP16_FLOPS), b / (0.6 * model_cost.ORIN_NX_BYTES_PER_S))
               for _, fl, b in cost["rows"])  # fmt: skip
    assert gc.orin_nx_ms(cost) == pytest.approx(1e3 * want + 4 * 5e-3)


def _encoder_flops(enc: ms.DistillConfig) -> int:
    """The distilled encoder's convolutions in closed form: per stage a 3x3 stride-2 conv and a residual
    block of two 3x3 convs, then a 1x1 conv to the latent channels."""
    h, w = ms.DEPTH_HW
    flops, c = 0, 2
    for width in enc.widths:
        h, w = (h + 1) // 2, (w + 1) // 2
        flops += 2 * h * w * width * c * 9 + 2 * (2 * h * w * width * width * 9)
        c = width
    return flops + 2 * h * w * enc.latent_channels * c


@pytest.mark.parametrize("video", [True, False])
def test_exported_planner_flops_equal_the_closed_form(tmp_path, video):
    cfg = dataclasses.replace(ms.MODEL_PRESETS["tiny"], video=video)
    enc = ms.ENCODER_PRESETS["tiny"]
    bundle = et.random_bundle(cfg, enc, steps=3, shift=ms.SAMPLE_SHIFT)
    x = eo.example_inputs(cfg, 1)
    p = et.build(bundle, return_future=video)  # the future latent read: no step's video head is pruned
    got = gc.graph_cost(eo.export(p, str(tmp_path / "p.onnx"), x))["flops"]
    # fpjax.model_cost's closed form of one model evaluation, less what the folded sampler does not
    # repeat: the flow times' MLPs and AdaLN (folded away) and the conditioning tokens (state, speed,
    # previous plan, V_c: embedded once per plan).
    da = cfg.d_action
    once = 2 * (
        (ms.STATE_DIM + 1 + 3 * ms.N_PREV) * da + cfg.n_cond * cfg.patch_dim * (cfg.d_video if video else da)
    )
    per_step = model_cost.flops_per_step(cfg, 1) - model_cost.time_conditioning_flops(cfg, 1) - once
    assert got == 3 * per_step + once + _encoder_flops(enc)
