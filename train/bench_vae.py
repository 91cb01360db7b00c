"""The depth VAE's share of the recipe, timed per causal-convolution implementation (train.bench --vae).

The recipe's VAE is slow next to the world model: in the last full H100 run its box held 200 steps,
and the latent cache encodes every training sample once (train.latent_cache) before Phase 1 starts.
For each `fpjax.conv.causal_conv3d` impl, on the device at hand and in one run, this times

  * the VAE train step (train.loop.make_train_step over fpjax.vae.loss, the bench's compute dtype)
    on `batch` clips of 9 frames, dispatched back to back as train.loop.run does,
  * the encoder's posterior mean of the same clips: the latent cache's work per sample,

and, on the host, the latent cache's and the VAE loader's gather of the same number of clips from
the data cache (train.data.PyramidDataset.gather), as float32 and as stored (float16, cast on the
device): where the gather takes longer than the encoder, the latent stage is bound by the host. The
device rows stand beside the work counted first: the FLOPs of each program as lowered
(backend-independent, so the same for both impls and countable where the device's own convolutions
are opaque library calls), the bytes XLA's compiled program moves, and the floors these give at the
rates measured in the same run (the matmul ceiling, a device copy's bandwidth). Rows are prefixed `vae_`.

Shape legend: B clips, T frames, H x W depth.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from fpjax import conv, optim, vae
from fpjax.mesh import data_mesh
from train import loop

FRAMES = 9  # the clip the recipe trains on: V_c and 8 future frames


def copy_bandwidth_gbs(n_bytes: int = 1 << 30) -> float:
    """Achieved GB/s of a device copy (read + write) of an `n_bytes` float32 array, median of 10."""
    x = jnp.ones((n_bytes // 4,), jnp.float32)
    scale = jax.jit(lambda a: a * 1.0001)
    jax.block_until_ready(scale(x))
    t = []
    for _ in range(10):
        t0 = time.perf_counter()
        jax.block_until_ready(scale(x))
        t.append(time.perf_counter() - t0)
    return 2 * n_bytes / float(np.median(t)) / 1e9


def _costs(fn, *args) -> tuple[float, float]:
    """(GFLOP as lowered, GB XLA's compiled program moves) of jit(fn)(*args); NaN where not given."""
    lowered = jax.jit(fn).lower(*args)
    counts = []
    for c in (lowered.cost_analysis(), lowered.compile().cost_analysis()):
        c = c[0] if isinstance(c, list | tuple) else c
        counts.append(c or {})
    nan = float("nan")
    return float(counts[0].get("flops", nan)) / 1e9, float(counts[1].get("bytes accessed", nan)) / 1e9


def _clips(batch: int, hw: tuple[int, int], seed: int) -> np.ndarray:
    """Depth clips (B, T, H, W) in metres, a few percent invalid (0), as the data's."""
    rng = np.random.default_rng(seed)
    d = rng.uniform(0.3, 6.0, (batch, FRAMES, *hw)).astype(np.float32)
    return np.where(rng.uniform(size=d.shape) < 0.05, 0.0, d).astype(np.float32)


def _time_loop(fn, runs: int) -> float:
    """Seconds per call of `fn` dispatched back to back (one wait at the end)."""
    out = fn()
    jax.block_until_ready(out)
    t0 = time.perf_counter()
    for _ in range(runs):
        out = fn()
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / runs


def time_impl(vcfg: vae.VAEConfig, dtype: str, batch: int, runs: int, hw=(96, 160)) -> dict:
    """Train-step and encoder rows of one VAE config (its `conv3d` impl) at `batch` clips."""
    mesh = data_mesh()
    ocfg = optim.OptimConfig(lr=1e-4, warmup_steps=10)

    def loss_fn(params, b, key):
        return vae.loss(params, vcfg, key, b["depth"])

    step = loop.make_train_step(loss_fn, ocfg, dtype, mesh, total_steps=1000)
    state = loop.replicate(loop.init_state(vae.init(jax.random.key(0), vcfg), ocfg, 0), mesh)
    batches = [loop.shard_batch({"depth": _clips(batch, hw, i)}, mesh) for i in range(2)]
    cast = jnp.dtype(dtype)

    def grads(params, depth):  # what the step differentiates, for the counts
        p = jax.tree.map(lambda x: x.astype(cast), params)
        return jax.grad(lambda q: vae.loss(q, vcfg, jax.random.key(1), depth)[0])(p)  # as the step: f32 depth

    def encode(params, depth):
        p = jax.tree.map(lambda x: x.astype(cast), params)
        return vae.encode(p, vcfg, depth)[0]  # the VAE casts its input to the weights' dtype

    step_gflop, step_gb = _costs(grads, state.params, batches[0]["depth"])
    enc_gflop, enc_gb = _costs(encode, state.params, batches[0]["depth"])
    holder = {"state": state, "i": 0}

    def one_step():
        holder["i"] += 1
        holder["state"], m = step(holder["state"], batches[holder["i"] % 2])
        return m["loss"]

    step_s = _time_loop(one_step, runs)
    params = holder["state"].params
    enc = jax.jit(encode)
    enc_s = _time_loop(lambda: enc(params, batches[0]["depth"]), runs)
    return {
        "step_ms": step_s * 1e3,
        "step_clips_per_s": batch / step_s,
        "step_gflop": step_gflop,
        "step_xla_gbytes": step_gb,
        "encode_ms": enc_s * 1e3,
        "encode_clips_per_s": batch / enc_s,
        "encode_gflop": enc_gflop,
        "encode_xla_gbytes": enc_gb,
        "final_loss": float(one_step()),
    }


def gather_ms(batch: int, runs: int, samples: int = 64) -> dict:
    """Host milliseconds of PyramidDataset.gather of `batch` random rows (their 9-frame clips) from a
    data cache of `samples` synthetic samples, per depth dtype."""
    import os
    import tempfile

    from fpjax.base import mcap_shards
    from train import data

    rng = np.random.default_rng(0)
    b = {k: np.zeros((samples, *shape), dt) for k, (shape, dt) in mcap_shards.SAMPLE_SPEC.items()}
    b["depth"] = rng.uniform(0.3, 6.0, b["depth"].shape).astype(np.float32)
    b["episode_id"][:] = b["world_id"][:] = np.arange(samples)
    out = {}
    with tempfile.TemporaryDirectory() as d:
        shards = os.path.join(d, "shards")
        with mcap_shards.ShardWriter(shards, 1 << 20, {"level": 0, "config": "{}", "seed": 0}) as w:
            w.add(b)
        cfg = data.PyramidConfig(sources=(data.Source((shards,), 0),), level_weights=(1, 0, 0),
                                 cache_dir=os.path.join(d, "cache"))  # fmt: skip
        ds = data.PyramidDataset(cfg, batch_size=1)
        rows_B = rng.integers(0, len(ds), batch)
        for name, dt in (("f32", np.float32), ("f16", data.FRAME_DTYPE)):
            ds.gather(rows_B, depth_dtype=dt)  # pages in
            t0 = time.perf_counter()
            for _ in range(runs):
                ds.gather(rows_B, depth_dtype=dt)
            out[f"gather_{name}_ms"] = (time.perf_counter() - t0) / runs * 1e3
    out["gather_f16_speedup"] = out["gather_f32_ms"] / out["gather_f16_ms"]
    return out


def rows(preset: str, dtype: str, batch: int, runs: int, ceiling_tflops: float) -> dict:
    """Every `vae_` row: each impl's times, the floors, measured over floor, and native over stacked."""
    base = vae.PRESETS[preset]
    out = {"vae_preset": preset, "vae_batch": batch, "vae_dtype": dtype}
    bw = copy_bandwidth_gbs()
    out["copy_bandwidth_gbs"] = bw
    for impl in conv.CONV3D_IMPLS:
        r = time_impl(dataclasses.replace(base, conv3d=impl), dtype, batch, runs)
        for what in ("step", "encode"):
            compute_ms = r[f"{what}_gflop"] / ceiling_tflops  # GFLOP / (TFLOP/s) = ms
            bytes_ms = r[f"{what}_xla_gbytes"] / bw * 1e3
            r[f"{what}_compute_floor_ms"] = compute_ms
            r[f"{what}_over_compute_floor"] = r[f"{what}_ms"] / compute_ms
            r[f"{what}_xla_bytes_ms"] = bytes_ms  # XLA's own kernels' traffic at the copy's rate
        out.update({f"vae_{impl}_{k}": v for k, v in r.items()})
        print("train.bench: vae " + impl + " " + str({k: round(v, 4) for k, v in r.items()}), flush=True)
    for what in ("step", "encode"):
        out[f"vae_{what}_native_speedup"] = out[f"vae_stacked_{what}_ms"] / out[f"vae_native_{what}_ms"]
    g = gather_ms(batch, runs)
    out.update({f"vae_host_{k}": v for k, v in g.items()})
    enc_ms = min(out[f"vae_{impl}_encode_ms"] for impl in conv.CONV3D_IMPLS)
    out["vae_latent_stage_host_bound_f32"] = g["gather_f32_ms"] > enc_ms  # were clips cast on the host
    out["vae_latent_stage_host_bound_f16"] = g["gather_f16_ms"] > enc_ms  # as the latent cache gathers
    print("train.bench: vae host gather " + str({k: round(v, 3) for k, v in g.items()}), flush=True)
    return out
