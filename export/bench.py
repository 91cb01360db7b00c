"""`python -m export.bench`: per-stage latency of the deployment path, as the paper's Table II.

    python -m export.bench [--model=flowpilot.pt | --preset=base] [--runs=1000] [--warmup=20]
        [--device=all|cpu|cuda] [--threads=N] [--json=FILE]

Stages, batch 1: depth preprocessing (host, opencv: a raw 848x480 16UC1 frame -> 160x96 metres,
export.runtime's path), the distilled depth encoder with latent standardisation, the 3-step flow
denoising, and the total inference latency: one call from the preprocessed depth to the five free
points, their copy to the host and the host's Bernstein completion to 8 control points (the paper's
"total" also excludes preprocessing). Backends: torch eager and onnxruntime on the CPU always; on
CUDA torch eager, torch with CUDA graphs, and onnxruntime where it has a CUDA provider. Each cell is
mean, std and max over ``--runs`` timed calls after ``--warmup``; CUDA calls are synchronised.
The denoising stage is also timed on the module-by-module sampler (`reference sampler` rows: the
baseline of export/torch_sampler.py's folded one), with both samplers' kernel counts (dispatched
operators that compute) and ONNX node counts.
A ``--preset`` model has random weights: latency does not depend on their values.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import os
import platform
import tempfile
import time

import numpy as np

from export import runtime
from fpjax.base import cli, curve
from fpjax.base import model_spec as ms

try:
    import torch
    from torch import nn

    from export import graph_cost
    from export import onnx as export_onnx
    from export import torch as export_torch
except ModuleNotFoundError as err:  # `python -m export.bench` without the extra: one line, no traceback
    cli.on_import_error(err, "export.bench", __name__)

STAGES = (
    "Depth preprocessing",
    "Distilled depth encoder",
    "Flow denoising, 3 steps",
    "Total inference latency",
)


def d455_frame(seed: int = 0, hw=(480, 848)) -> np.ndarray:
    """A synthetic D455 16UC1 frame (mm): ground, a few trunks, sky beyond range, 3 % dropouts."""
    rng = np.random.default_rng(seed)
    H, W = hw
    rows = np.arange(H, dtype=np.float64)[:, None]
    depth = np.where(rows > H / 2, 1500.0 * H / 2 / np.maximum(rows - H / 2, 1.0), 0.0) + np.zeros((1, W))
    for c, r, d in zip(
        rng.integers(0, W, 6), rng.integers(15, 60, 6), rng.uniform(1500, 5500, 6), strict=True
    ):
        depth[:, max(c - r, 0) : c + r] = d
    depth[rng.random(depth.shape) < 0.03] = 0.0
    return np.clip(depth, 0, 65535).astype(np.uint16)


def _stats(fn, runs: int, warmup: int, sync=None) -> dict:
    for _ in range(warmup):
        fn()
    sync and sync()
    ms = np.empty(runs)
    for i in range(runs):
        t0 = time.perf_counter()
        fn()
        sync and sync()
        ms[i] = 1e3 * (time.perf_counter() - t0)
    return {"mean": float(ms.mean()), "std": float(ms.std()), "max": float(ms.max())}


def _complete(state_goal, free) -> np.ndarray:
    s = state_goal[0]
    return curve.full_points(s[0:3], s[3:6], s[6:9], np.asarray(free)[0])


class _Encode(nn.Module):
    def __init__(self, planner):
        super().__init__()
        self.planner = planner

    def forward(self, depth):
        return self.planner.encode(depth)


class _Denoise(_Encode):
    def forward(self, cond_latent, *conditioning):
        return self.planner.denoise(cond_latent, *conditioning)[0]


# Operators that only make a view of their input: no kernel on a GPU.
VIEW_OPS = frozenset(
    "view _unsafe_view reshape permute expand slice select unsqueeze squeeze t transpose split "
    "split_with_sizes chunk unbind alias detach as_strided".split()
)


def count_ops(fn, *args) -> collections.Counter:
    """Every operator `fn(*args)` dispatches, by name (no autograd)."""
    from torch.utils._python_dispatch import TorchDispatchMode

    ops = collections.Counter()

    class Count(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            ops[func.overloadpacket.__name__] += 1
            return func(*args, **(kwargs or {}))

    with torch.no_grad(), Count():
        fn(*args)
    return ops


def count_kernels(fn, *args) -> int:
    """Operators of `fn(*args)` that compute (views excluded): at batch 1 on a GPU, its kernels."""
    return sum(n for op, n in count_ops(fn, *args).items() if op not in VIEW_OPS)


def reference_of(planner):
    """The same planner on the module-by-module sampler (Planner.denoise_reference): the baseline."""
    import copy

    ref = copy.deepcopy(planner)
    ref.folded = None
    return ref


def sampler_counts(planner, reference, x: dict) -> dict:
    """Kernels of one 3-step denoising and ONNX nodes of the whole graph, folded and reference."""
    names = export_onnx.input_names(planner.model_cfg)
    t = [torch.from_numpy(x[k]) for k in names]
    out = {}
    for name, p in (("folded", planner), ("reference", reference)):
        with torch.no_grad():
            z = p.encode(t[0])
        out[f"denoise_kernels_{name}"] = count_kernels(p.denoise, z, *t[1:])
        with tempfile.TemporaryDirectory() as d:
            path = export_onnx.export_module(p, tuple(t), os.path.join(d, "p.onnx"), names, ["free"])
            g = export_onnx.graph_summary(path)
            if name == "folded":  # the deployed graph's work and its Orin NX roofline (FP16)
                cost = graph_cost.summary(path)
                out.update({f"graph_{k}": v for k, v in cost.items() if k != "by_op"})
        out[f"onnx_nodes_{name}"] = g["nodes"]
        out[f"onnx_non_constant_nodes_{name}"] = g["non_constant_nodes"]
        out[f"onnx_layernorm_nodes_{name}"] = g["ops"].get("LayerNormalization", 0)
    return out


def bench_torch(planner, x: dict, device: str, runs: int, warmup: int, cuda_graph: bool = False) -> dict:
    planner = planner.to(device).eval()
    names = export_onnx.input_names(planner.model_cfg)
    t = [torch.from_numpy(x[k]).to(device) for k in names]
    sync = torch.cuda.synchronize if device.startswith("cuda") else None
    with torch.inference_mode():
        z = planner.encode(t[0])
    enc, den, tot = (lambda d: planner.encode(d)), (lambda *a: planner.denoise(*a)[0]), planner
    if cuda_graph:
        from export.tensorrt import CudaGraphRunner

        enc, den, tot = (
            CudaGraphRunner(enc, t[:1]),
            CudaGraphRunner(den, [z, *t[1:]]),
            CudaGraphRunner(tot, t),
        )
    with torch.inference_mode():
        return {
            STAGES[1]: _stats(lambda: enc(t[0]), runs, warmup, sync),
            STAGES[2]: _stats(lambda: den(z, *t[1:]), runs, warmup, sync),
            STAGES[3]: _stats(lambda: _complete(x["state_goal"], tot(*t).cpu().numpy()), runs, warmup),
        }


def bench_ort(planner, x: dict, runs: int, warmup: int, providers, threads: int | None) -> dict:
    import onnxruntime as ort

    names = export_onnx.input_names(planner.model_cfg)
    t = [torch.from_numpy(x[k]) for k in names]
    with torch.no_grad():
        z = planner.encode(t[0]).numpy()
    opts = ort.SessionOptions()
    opts.log_severity_level = 3  # errors only: the constant-folding warnings mean nothing here
    if threads:
        opts.intra_op_num_threads = threads
    with tempfile.TemporaryDirectory() as d:
        graphs = {
            "enc": (_Encode(planner), t[:1], ["depth"], {"depth": x["depth"]}),
            "den": (_Denoise(planner), [torch.from_numpy(z), *t[1:]], ["cond_latent", *names[1:]],
                    {"cond_latent": z, **{k: x[k] for k in names[1:]}}),
            "tot": (planner, t, names, x),
        }  # fmt: skip
        sess, feeds = {}, {}
        for key, (module, args, inames, feed) in graphs.items():
            path = export_onnx.export_module(
                module, tuple(args), os.path.join(d, key + ".onnx"), inames, ["out"]
            )
            sess[key], feeds[key] = ort.InferenceSession(path, opts, providers=providers), feed
    run = {k: (lambda k=k: sess[k].run(None, feeds[k])) for k in sess}
    return {
        STAGES[1]: _stats(run["enc"], runs, warmup),
        STAGES[2]: _stats(run["den"], runs, warmup),
        STAGES[3]: _stats(lambda: _complete(x["state_goal"], run["tot"]()[0]), runs, warmup),
    }


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def table(results: dict, header: str) -> str:
    lines = [header, f"{'stage':<26} {'backend':<38} {'mean ms':>9} {'std ms':>9} {'max ms':>9}"]
    for stage in STAGES:
        for backend, res in results.items():
            if stage in res:
                r = res[stage]
                lines.append(f"{stage:<26} {backend:<38} {r['mean']:9.3f} {r['std']:9.3f} {r['max']:9.3f}")
    return "\n".join(lines)


class _Progress(dict):
    """The results dict, printing each backend's row as it lands (a timeout still leaves the rows)."""

    def __setitem__(self, name, stages):
        super().__setitem__(name, stages)
        cells = "; ".join(
            f"{k}: {v['mean']:.3f} +- {v['std']:.3f} (max {v['max']:.3f}) ms" for k, v in stages.items()
        )
        print(f"export.bench: {name}: {cells}", flush=True)


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    model: str = ""  # file of python -m export.torch (empty: the preset's model, random weights)
    preset: str = "base"  # set by --preset=NAME: the model and encoder preset of fpjax.base.model_spec
    runs: int = 1000  # timed calls per cell
    warmup: int = 20  # untimed calls before them
    device: str = "all"  # all, cpu or cuda
    threads: int | None = None  # CPU threads for torch and onnxruntime (none: their default)
    json: str = ""  # also write the results here (empty: no file)

    def __post_init__(self):
        if self.device not in ("all", "cpu", "cuda"):
            raise ValueError(f"device must be all, cpu or cuda, got {self.device!r}")
        if self.preset not in ms.MODEL_PRESETS or self.preset not in ms.ENCODER_PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}; known: {sorted(ms.MODEL_PRESETS)}")
        if self.runs < 1 or self.warmup < 0:
            raise ValueError(f"runs must be >= 1 and warmup >= 0, got {self.runs}, {self.warmup}")


# --preset=NAME picks the model of a run without --model; the first is the default.
PRESETS = {k: BenchConfig(preset=k) for k in ("base", "small", "tiny")}


def main(cfg: BenchConfig) -> dict:
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if cfg.model:
        bundle, what = torch.load(cfg.model, map_location="cpu", weights_only=True), cfg.model
    else:
        mcfg, ecfg = ms.MODEL_PRESETS[cfg.preset], ms.ENCODER_PRESETS[cfg.preset]
        bundle = export_torch.random_bundle(mcfg, ecfg, steps=ms.SAMPLE_STEPS, shift=ms.SAMPLE_SHIFT)
        what = f"preset {cfg.preset} (random weights)"
    planner = export_torch.build(bundle)
    x = export_onnx.example_inputs(planner.model_cfg, 1)
    n_mot = sum(p.numel() for p in planner.model.parameters())
    n_enc = sum(p.numel() for p in planner.encoder.parameters())

    reference = reference_of(planner)  # the baseline rows and counts: one copy for all of them
    onboard = runtime.OnboardPlanner(runtime.TorchBackend(planner))
    raw = d455_frame()
    pre = {STAGES[0]: _stats(lambda: onboard.preprocess(raw), cfg.runs, cfg.warmup)}
    results = _Progress()
    results["host (opencv)"] = pre
    if cfg.device in ("all", "cpu"):
        results["torch eager, cpu"] = bench_torch(planner, x, "cpu", cfg.runs, cfg.warmup)
        ref = bench_torch(reference, x, "cpu", cfg.runs, cfg.warmup)
        results["torch eager, cpu, reference sampler"] = {STAGES[2]: ref[STAGES[2]]}
        results["onnxruntime, cpu"] = bench_ort(
            planner, x, cfg.runs, cfg.warmup, ["CPUExecutionProvider"], cfg.threads
        )
    cuda = cfg.device in ("all", "cuda") and torch.cuda.is_available()
    if cfg.device == "cuda" and not cuda:
        raise SystemExit("export.bench: --device=cuda but torch sees no CUDA device")
    if cuda:
        results["torch eager, cuda"] = bench_torch(planner, x, "cuda", cfg.runs, cfg.warmup)
        results["torch+cudagraph, cuda"] = bench_torch(
            planner, x, "cuda", cfg.runs, cfg.warmup, cuda_graph=True
        )
        ref = bench_torch(reference, x, "cuda", cfg.runs, cfg.warmup, cuda_graph=True)
        results["torch+cudagraph, cuda, reference sampler"] = {STAGES[2]: ref[STAGES[2]]}
        # The deployment precision (export.onnx --fp16): fp16 weights and compute, fp32 Euler state.
        half = export_torch.build(bundle, dtype=torch.float16)
        results["torch+cudagraph, cuda, fp16"] = bench_torch(
            half, x, "cuda", cfg.runs, cfg.warmup, cuda_graph=True
        )
        import onnxruntime as ort

        if "CUDAExecutionProvider" in ort.get_available_providers():
            p = ["CUDAExecutionProvider", "CPUExecutionProvider"]
            results["onnxruntime, cuda"] = bench_ort(planner.cpu(), x, cfg.runs, cfg.warmup, p, cfg.threads)
    devices = [f"cpu: {cpu_name()}, {os.cpu_count()} cores, torch {torch.get_num_threads()} threads"]
    if cuda:
        devices.append(f"cuda: {torch.cuda.get_device_name()}")
    header = (
        f"FlowPilot deployment latency, {what}: MoT {n_mot / 1e6:.2f} M + encoder "
        f"{n_enc / 1e6:.3f} M params, batch 1, {cfg.runs} runs; {'; '.join(devices)}"
    )
    print(table(results, header))
    counts = sampler_counts(planner.cpu(), reference.cpu(), x)
    for backend, res in results.items():  # the folded sampler against the reference, same backend
        if backend.endswith(", reference sampler"):
            base = backend.removesuffix(", reference sampler")
            counts[f"denoise_speedup_vs_reference, {base}"] = (
                res[STAGES[2]]["mean"] / results[base][STAGES[2]]["mean"]
            )
    print("export.bench: " + json.dumps(counts))
    if cuda and "onnxruntime, cuda" not in results:
        print("(onnxruntime here has no CUDAExecutionProvider: its CUDA row is absent)")
    out = {"header": header, "results": dict(results), "sampler": counts}
    if cfg.json:
        with open(cfg.json, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    cli.run_main(main, BenchConfig, PRESETS, prog="export.bench")
