"""`python -m export.onnx`: the deployment path as a fixed-shape ONNX graph, checked with onnxruntime.

    python -m export.onnx --model=flowpilot.pt --out=flowpilot.onnx [--future=true] [--fp16=true]
        [--mode=frozen] [--batch=1] [--opset=17]

Graph inputs (fixed shapes, batch B): ``depth`` (B, 96, 160) float32 metres (0 = invalid, after host
preprocessing), ``state_goal`` (B, 25), ``speed_cmd`` (B,), ``prev_ctrl`` (B, 8, 3) metres in the
current ego frame, ``prev_valid`` (B,) bool, ``noise_action`` (B, 5, 3) and, for the video model,
``noise_video`` (B, F, h, w, C), standard normal. Outputs: ``free`` (B, 5, 3), the control points b3..b7
in metres, and with ``--future=true`` the ``future_latent`` (B, F, h, w, C). Inside: the distilled encoder,
latent standardisation, the MoT and the unrolled Euler sampler; b0..b2 and the curve are the host's.

Checks after export: onnxruntime against the torch module on random inputs (max |diff| <= 1e-4), no
non-finite constant anywhere in the graph (the attention mask value is finite), opset >= 17. With
``--fp16=true`` a second graph FILE_fp16.onnx holds fp16 weights and compute, with the Euler state, the
conditioning arithmetic, norms, RoPE and softmax in float32 (explicit casts, for TensorRT's strongly
typed mode, export/tensorrt.py); its torch twin must reach cosine >= 0.999 against float32.
The model config travels in the graph's metadata ("flowpilot_config"), for export/runtime.py.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import os
import warnings

import numpy as np

from fpjax.base import cli
from fpjax.base import model_spec as ms

try:
    import onnx
    import torch
    from onnx import numpy_helper

    from export import graph_cost
    from export import torch as export_torch
    from export.torch_model import Planner
except ModuleNotFoundError as err:  # `python -m export.onnx` without the extra: one line, no traceback
    cli.on_import_error(err, "export.onnx", __name__)

MIN_OPSET = 17
INPUTS = ("depth", "state_goal", "speed_cmd", "prev_ctrl", "prev_valid", "noise_action", "noise_video")
ORT_ATOL, FP16_MIN_COSINE = 1e-4, 0.999


def input_names(cfg: ms.ModelConfig) -> list[str]:
    return list(INPUTS if cfg.video else INPUTS[:-1])


def example_inputs(cfg: ms.ModelConfig, batch: int = 1, seed: int = 0) -> dict[str, np.ndarray]:
    """Plausible random inputs: depth with dropouts, a tilted drone flying towards a goal ahead."""
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.3, 6.0, (batch, *ms.DEPTH_HW)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = 0.0
    s = np.zeros((batch, ms.STATE_DIM), np.float32)
    s[:, 3:12] = rng.normal(0, [2, 1, 0.5, 1, 1, 1, 2, 2, 2], (batch, 9))
    q = np.concatenate([np.ones((batch, 1)), rng.normal(0, 0.1, (batch, 3))], -1)
    s[:, 12:16] = q / np.linalg.norm(q, axis=-1, keepdims=True)
    s[:, 16:19] = rng.normal([15, 0, 0], [10, 3, 1], (batch, 3))
    x = {
        "depth": depth,
        "state_goal": s,
        "speed_cmd": rng.uniform(1.0, 6.0, batch).astype(np.float32),
        "prev_ctrl": rng.normal(0, 2, (batch, ms.N_PREV, 3)).astype(np.float32),
        "prev_valid": (np.arange(batch) % 2 == 0),
        "noise_action": rng.standard_normal((batch, ms.N_FREE, 3)).astype(np.float32),
    }
    if cfg.video:
        x["noise_video"] = rng.standard_normal((batch, *cfg.video_noise_shape)).astype(np.float32)
    return x


def run_torch(planner: Planner, inputs: dict) -> list[np.ndarray]:
    with torch.no_grad():
        out = planner(*(torch.from_numpy(np.array(inputs[k])) for k in input_names(planner.model_cfg)))
    return [o.float().numpy() for o in (out if isinstance(out, tuple) else (out,))]


def export_module(module, args: tuple, path: str, input_names, output_names, opset: int = MIN_OPSET) -> str:
    """Traces ``module(*args)`` (the args fix every shape) into an ONNX file; checks the graph."""
    if opset < MIN_OPSET:
        raise ValueError(f"opset must be >= {MIN_OPSET}, got {opset}")
    with warnings.catch_warnings():
        # torch 2.13's dynamo exporter needs onnxscript; the TorchScript one covers this graph fully.
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module.eval(), args, path, input_names=list(input_names), output_names=list(output_names),
            opset_version=opset, dynamo=False, do_constant_folding=True,
        )  # fmt: skip
    check_graph(path)
    return path


def export(planner: Planner, path: str, inputs: dict, opset: int = MIN_OPSET) -> str:
    """The Planner as ONNX at ``path``, shapes fixed by ``inputs``, the configs in its metadata."""
    names = input_names(planner.model_cfg)
    outputs = ["free", "future_latent"] if planner.return_future else ["free"]
    args = tuple(torch.from_numpy(np.asarray(inputs[k])) for k in names)
    export_module(planner, args, path, names, outputs, opset)
    model = onnx.load(path)
    meta = {
        "model_config": dataclasses.asdict(planner.model_cfg),
        "encoder_config": dataclasses.asdict(planner.enc_cfg),
        "sampler": {"steps": planner.steps, "shift": planner.shift, "mode": planner.mode},
        "batch": int(args[0].shape[0]),
    }
    model.metadata_props.add(key="flowpilot_config", value=json.dumps(meta))
    onnx.checker.check_model(model)
    onnx.save(model, path)
    return path


def graph_summary(path: str) -> dict:
    """Node count of an exported graph and its op histogram (TensorRT builds one layer per node
    before its own fusions, so fewer nodes is less for it to fuse, and a faster build)."""
    graph = onnx.load(path).graph
    ops = dict(collections.Counter(n.op_type for n in graph.node).most_common())
    return {
        "nodes": len(graph.node),
        "non_constant_nodes": len(graph.node) - ops.get("Constant", 0),
        "ops": ops,
    }


def check_graph(path: str) -> None:
    """Opset >= 17 and every constant finite (a -inf mask would turn an fp16 softmax into NaN)."""
    model = onnx.load(path)
    opset = max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx"))
    if opset < MIN_OPSET:
        raise ValueError(f"{path}: opset {opset} < {MIN_OPSET}")
    tensors = [(t.name, t) for t in model.graph.initializer]
    for node in model.graph.node:
        tensors += [
            (f"{node.name}.{a.name}", a.t) for a in node.attribute if a.type == onnx.AttributeProto.TENSOR
        ]
    for name, t in tensors:
        arr = numpy_helper.to_array(t)
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            raise ValueError(f"{path}: constant {name} holds non-finite values")


def ort_session(path: str, providers=None):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # Errors only: the optimizer's "can't constant fold Gemm" warnings (a dozen per session) concern
    # weights it leaves as Gemm inputs on purpose and mean nothing to the user.
    opts.log_severity_level = 3
    return ort.InferenceSession(path, opts, providers=providers or ["CPUExecutionProvider"])


def run_ort(session, inputs: dict) -> list[np.ndarray]:
    feed = {i.name: np.asarray(inputs[i.name]) for i in session.get_inputs()}
    return session.run(None, feed)


def validate(path: str, planner: Planner, inputs: dict, atol: float = ORT_ATOL) -> float:
    """Max |onnxruntime - torch| over all outputs; raises above ``atol``."""
    got, want = run_ort(ort_session(path), inputs), run_torch(planner, inputs)
    err = max(float(np.max(np.abs(g - w))) for g, w in zip(got, want, strict=True))
    if not err <= atol:
        raise AssertionError(f"{path}: onnxruntime differs from torch by {err:.3g} > {atol}")
    return err


def cosine(a, b) -> float:
    a, b = np.ravel(a).astype(np.float64), np.ravel(b).astype(np.float64)
    return float(a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-30))


def fp16_cosine(bundle: dict, inputs: dict, **build_kw) -> float:
    """Cosine between the fp16 network's free points (fp32 Euler state) and the float32 ones."""
    p32 = export_torch.build(bundle, **build_kw)
    p16 = export_torch.build(bundle, dtype=torch.float16, **build_kw)
    return cosine(run_torch(p16, inputs)[0], run_torch(p32, inputs)[0])


@dataclasses.dataclass(frozen=True)
class OnnxExportConfig:
    model: str = ""  # file written by python -m export.torch (required)
    out: str = ""  # output .onnx file (required)
    future: bool = False  # also output the future latent
    fp16: bool = False  # also write and check FILE_fp16.onnx
    mode: str = ""  # the sampler: full or frozen (empty: the file's)
    batch: int = 1
    opset: int = MIN_OPSET

    def __post_init__(self):
        if self.mode not in ("", "full", "frozen"):
            raise ValueError(f"mode must be full, frozen or empty (the file's), got {self.mode!r}")
        if self.batch < 1:
            raise ValueError(f"batch must be >= 1, got {self.batch}")
        if self.opset < MIN_OPSET:
            raise ValueError(f"opset must be >= {MIN_OPSET}, got {self.opset}")


PRESETS = {"default": OnnxExportConfig()}


def main(cfg: OnnxExportConfig) -> dict:
    cli.require(cfg, "model", "out")
    bundle = torch.load(cfg.model, map_location="cpu", weights_only=True)
    kw = dict(mode=cfg.mode or None, return_future=cfg.future)
    planner = export_torch.build(bundle, **kw)
    inputs = example_inputs(planner.model_cfg, cfg.batch)
    export(planner, cfg.out, inputs, cfg.opset)
    report = {"onnx": cfg.out, "ort_max_abs_diff": validate(cfg.out, planner, inputs)}
    summary = graph_summary(cfg.out)
    report.update(nodes=summary["nodes"], non_constant_nodes=summary["non_constant_nodes"])
    cost = graph_cost.summary(cfg.out)  # FLOPs, bytes (as FP16) and the Orin NX roofline of this graph
    report.update(gflop=cost["gflop"], mbytes_fp16=cost["mbytes"], kernels=cost["kernels"],
                  orin_nx_ms_estimate=cost["orin_nx_ms"])  # fmt: skip
    if cfg.fp16:
        path16 = os.path.splitext(cfg.out)[0] + "_fp16.onnx"
        export(export_torch.build(bundle, dtype=torch.float16, **kw), path16, inputs, cfg.opset)
        report["onnx_fp16"] = path16
        report["fp16_cosine"] = cos = fp16_cosine(bundle, inputs, **kw)
        if cos < FP16_MIN_COSINE:
            raise SystemExit(f"export.onnx: fp16 cosine {cos:.5f} < {FP16_MIN_COSINE}")
    print("export.onnx: " + json.dumps(report))
    return report


if __name__ == "__main__":
    cli.run_main(main, OnnxExportConfig, PRESETS, prog="export.onnx")
