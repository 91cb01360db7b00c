"""TensorRT deployment of the ONNX graph (Jetson Orin NX in the paper), and CUDA-graph runners.

Build and time the engine with trtexec (fixed shapes are in the graph, so no --shapes):

    # Recommended: the fp16 graph of `python -m export.onnx --fp16=true`, strongly typed, so TensorRT
    # keeps exactly its precisions: fp16 weights and matmuls, fp32 Euler state, norms, RoPE, softmax.
    trtexec --onnx=flowpilot_fp16.onnx --stronglyTyped --useCudaGraph --saveEngine=flowpilot.plan \\
            --warmUp=500 --iterations=1000 --avgRuns=1000 --noDataTransfers
    # Alternative: the fp32 graph with TensorRT free to pick fp16 kernels; the Euler accumulation
    # is then not pinned to fp32 (check its outputs against export.onnx's torch reference).
    trtexec --onnx=flowpilot.onnx --fp16 --useCudaGraph --saveEngine=flowpilot.plan
    # Per-layer times: add --dumpProfile --separateProfileRun.

From Python: ``build_engine(onnx, plan)`` and ``TensorRTRunner(plan)`` (tensorrt >= 10: named I/O
tensors, execute_async_v3, the enqueue captured once into a CUDA graph and replayed). Where
tensorrt is not installed (our H100 image), ``CudaGraphRunner`` captures the torch module instead,
which is what export.bench times as "torch+cudagraph".

    python -m export.tensorrt --onnx=flowpilot_fp16.onnx --engine=flowpilot.plan [--runs=1000]
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from fpjax.base import cli
from fpjax.base import model_spec as ms


class CudaGraphRunner:
    """Replays one CUDA-graph capture of ``fn(*static_inputs)``; inputs are copied into the static
    buffers, outputs alias static tensors (copy them if they must outlive the next call)."""

    def __init__(self, fn, example_inputs, warmup: int = 3):
        import torch

        self.torch = torch
        self.static_in = [x.clone() for x in example_inputs]
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.inference_mode(), torch.cuda.stream(side):
            for _ in range(warmup):  # lazy init (cuBLAS handles, workspaces) must happen before capture
                fn(*self.static_in)
        torch.cuda.current_stream().wait_stream(side)
        self.graph = torch.cuda.CUDAGraph()
        with torch.inference_mode(), torch.cuda.graph(self.graph):
            self.static_out = fn(*self.static_in)

    def __call__(self, *inputs):
        for buf, x in zip(self.static_in, inputs, strict=True):
            buf.copy_(x, non_blocking=True)
        self.graph.replay()
        return self.static_out


def build_engine(onnx_path: str, engine_path: str, *, fp16: bool = True, workspace_mib: int = 1024) -> str:
    """Parses the ONNX graph and serialises an engine. A graph with fp16 weights (export.onnx --fp16=true)
    is built strongly typed; a float32 graph with the FP16 builder flag when ``fp16``."""
    import onnx
    import tensorrt as trt

    typed = any(t.data_type == onnx.TensorProto.FLOAT16 for t in onnx.load(onnx_path).graph.initializer)
    logger = trt.Logger(trt.Logger.WARNING)
    builder = trt.Builder(logger)
    flags = 1 << int(trt.NetworkDefinitionCreationFlag.STRONGLY_TYPED) if typed else 0
    network = builder.create_network(flags)
    parser = trt.OnnxParser(network, logger)
    with open(onnx_path, "rb") as f:
        if not parser.parse(f.read()):
            errors = "; ".join(str(parser.get_error(i)) for i in range(parser.num_errors))
            raise RuntimeError(f"TensorRT could not parse {onnx_path}: {errors}")
    config = builder.create_builder_config()
    config.set_memory_pool_limit(trt.MemoryPoolType.WORKSPACE, workspace_mib << 20)
    if fp16 and not typed:
        config.set_flag(trt.BuilderFlag.FP16)
    engine = builder.build_serialized_network(network, config)
    if engine is None:
        raise RuntimeError(f"TensorRT failed to build an engine from {onnx_path}")
    with open(engine_path, "wb") as f:
        f.write(engine)
    return engine_path


class TensorRTRunner:
    """A deserialised engine with static device buffers (torch tensors), replayed as a CUDA graph;
    a backend for export.runtime.OnboardPlanner (dict of numpy inputs -> free points)."""

    def __init__(self, engine_path: str, model_cfg=None):
        import tensorrt as trt
        import torch

        self.torch, self.model_cfg = torch, model_cfg
        self.runtime = trt.Runtime(trt.Logger(trt.Logger.WARNING))
        with open(engine_path, "rb") as f:
            self.engine = self.runtime.deserialize_cuda_engine(f.read())
        self.context = self.engine.create_execution_context()
        self.buffers, self.inputs = {}, []
        for i in range(self.engine.num_io_tensors):
            name = self.engine.get_tensor_name(i)
            dtype = torch.from_numpy(np.zeros(0, trt.nptype(self.engine.get_tensor_dtype(name)))).dtype
            buf = torch.zeros(tuple(self.engine.get_tensor_shape(name)), dtype=dtype, device="cuda")
            self.context.set_tensor_address(name, buf.data_ptr())
            self.buffers[name] = buf
            if self.engine.get_tensor_mode(name) == trt.TensorIOMode.INPUT:
                self.inputs.append(name)
        self.stream = torch.cuda.Stream()
        self.context.execute_async_v3(self.stream.cuda_stream)  # first enqueue allocates; not capturable
        self.stream.synchronize()
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph, stream=self.stream):
            self.context.execute_async_v3(self.stream.cuda_stream)

    def __call__(self, inputs: dict) -> np.ndarray:
        for name in self.inputs:
            self.buffers[name].copy_(self.torch.from_numpy(np.asarray(inputs[name])))
        self.graph.replay()
        return self.buffers["free"].float().cpu().numpy()


@dataclasses.dataclass(frozen=True)
class TensorRTConfig:
    onnx: str = ""  # graph of python -m export.onnx, best the --fp16=true one (required)
    engine: str = ""  # the engine file to write, .plan (required)
    runs: int = 1000  # timed calls of the engine

    def __post_init__(self):
        if self.runs < 1:
            raise ValueError(f"runs must be >= 1, got {self.runs}")


PRESETS = {"default": TensorRTConfig()}


def main(cfg: TensorRTConfig) -> None:
    cli.require(cfg, "onnx", "engine")
    try:
        import tensorrt  # noqa: F401
    except ImportError:
        raise SystemExit(
            "export.tensorrt: the tensorrt package is not installed here; build with trtexec (module "
            "docstring) on the target, or time the torch module with CUDA graphs: python -m export.bench"
        ) from None
    import json

    import onnx

    from export import onnx as export_onnx
    from export import spec

    meta = json.loads({p.key: p.value for p in onnx.load(cfg.onnx).metadata_props}["flowpilot_config"])
    model_cfg = spec.from_dict(ms.ModelConfig, meta["model_config"], cfg.onnx)
    runner = TensorRTRunner(build_engine(cfg.onnx, cfg.engine), model_cfg)
    x = export_onnx.example_inputs(model_cfg, meta["batch"])
    times = []
    for _ in range(cfg.runs):
        t0 = time.perf_counter()
        runner(x)
        times.append(1e3 * (time.perf_counter() - t0))
    print(
        f"export.tensorrt: {cfg.engine}: {np.mean(times):.3f} +- {np.std(times):.3f} ms, "
        f"max {np.max(times):.3f} ms"
    )


if __name__ == "__main__":
    cli.run_main(main, TensorRTConfig, PRESETS, prog="export.tensorrt")
