"""`python -m train.bench`: train-step throughput and MFU of the world-action model, and plan latency.

Measured in one run on whatever device JAX has:
  * ceiling: a large matmul in the compute dtype (the baseline every MFU ratio is also given against),
  * train step: the real sharded step (train.loop.make_train_step over fpjax.flow.loss, Phase-2 losses,
    full attention) on latents of the model's shapes, its state in train.loop's default form (trees:
    ~4 arrays per parameter array, or fpjax.flat buffers; the other form in `flat_state_*` or
    `tree_state_*` rows), dispatched back to back as train.loop.run does
    (step_ms; step_blocking_ms is one step waited on alone), samples/s, step time, MFU = model FLOPs/s over
    the datasheet peak (H100 SXM bf16 dense 989 TFLOP/s; none on CPU) and over the measured ceiling,
  * plan: the jitted 3-step Euler sampler at batch 1 (median of `plan_runs`) as train.policy runs it,
    with the fixed grid's AdaLN modulations folded once (fpjax.flow.fold_schedule) and the weights
    joined and packed once (fpjax.flow.sampling_weights), beside the same plan in bfloat16, with the
    weights as a plain tree, unfolded, and one unfolded model evaluation.
  * the depth VAE (train.bench_vae, `--vae=`): its train step and the latent cache's encoder, under
    each causal-convolution implementation, with FLOP and byte floors.
Model FLOPs = 3 x forward (fpjax.model_cost), the usual fwd + bwd convention; XLA's own count of the
compiled step is printed beside it. The VAE encoder is not in the step: the latents of a frozen VAE
can be computed once per sample (train.common.encode_clip), as the paper's frozen Wan VAE.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from fpjax import flat, flow, model_cost, optim, trace_summary
from fpjax import joint_attention as ja
from fpjax import model as M
from fpjax.base.results_io import write_json_atomic
from fpjax.mesh import data_mesh
from train import bench_vae, loop

PEAK_TFLOPS = {"h100": {"bfloat16": 989.0, "float32": 494.0}, "h200": {"bfloat16": 989.0, "float32": 494.0}}


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    model: str = "base"
    batch_size: int = 256
    dtype: str = "bfloat16"
    steps: int = 20
    warmup: int = 3
    plan_runs: int = 200
    matmul_n: int = 8192
    sweep: tuple[int, ...] = (1024, 2048)  # further batch sizes, step time and MFU only
    profile_dir: str = ""  # non-empty: trace the step and the plan there, print kernel tables
    plan_only: bool = False  # skip the train step (e.g. to compare XLA_FLAGS on the plan alone)
    attention: str = "auto"  # fpjax.joint_attention backend of the main rows: auto, xla, pallas
    compare: bool | None = None  # also time the other attention backend; None: on a GPU
    compare_state_forms: bool = True  # also time the step in loop.flat_state's other state form
    vae: str = "base"  # fpjax.vae preset of the VAE rows (train.bench_vae); "": none
    vae_batch: int = 64  # clips of 9 frames, the recipe's VAE batch
    vae_runs: int = 10
    out: str = ""


PRESETS = {
    "default": BenchConfig(),
    "cpu": BenchConfig(
        model="small",
        batch_size=16,
        dtype="float32",
        steps=5,
        plan_runs=20,
        matmul_n=1024,
        sweep=(),
        vae="tiny",
        vae_batch=2,
        vae_runs=2,
    ),
}


def _peak(dtype: str) -> float | None:
    kind = jax.devices()[0].device_kind.lower()
    for name, table in PEAK_TFLOPS.items():
        if name in kind:
            return table.get(dtype)
    return None


def call_seconds(fn, runs: int, warmup: int = 0) -> np.ndarray:
    """Wall seconds of each of `runs` calls of `fn()` (blocking on its result), after `warmup` untimed
    calls: the one batch-1 latency loop of train.bench, train.distill and train.evaluate."""
    for _ in range(warmup):
        jax.block_until_ready(fn())
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        out.append(time.perf_counter() - t0)
    return np.array(out)


def _progress(rows: dict) -> None:
    """One line per finished stage, so a run cut short by a timeout still leaves its numbers."""
    print("train.bench: " + json.dumps(rows, default=str), flush=True)


def matmul_ceiling(n: int, dtype: str) -> float:
    """Achieved TFLOP/s of an n x n x n matmul in `dtype` (median of 10, rotating inputs)."""
    keys = jax.random.split(jax.random.key(0), 3)
    xs = [jax.random.normal(k, (n, n), jnp.dtype(dtype)) for k in keys]
    mm = jax.jit(lambda a, b: a @ b)
    jax.block_until_ready(mm(xs[0], xs[1]))
    it = iter(range(10**9))
    t = call_seconds(lambda: mm(xs[next(it) % 3], xs[1]), 10)
    return 2 * n**3 / np.median(t) / 1e12


def synthetic_batch(cfg: M.ModelConfig, batch: int, key) -> dict:
    k = jax.random.split(key, 6)
    h, w = cfg.latent_hw
    sg = jax.random.normal(k[0], (batch, 25)).at[:, :3].set(0.0)
    return {
        "cond_latent": jax.random.normal(k[1], (batch, h, w, cfg.latent_channels)),
        "future_latent": jax.random.normal(k[2], (batch, cfg.future_frames, h, w, cfg.latent_channels)),
        "state_goal": sg,
        "speed_cmd": jax.random.uniform(k[3], (batch,), minval=3.0, maxval=8.0),
        "prev_ctrl": jax.random.normal(k[4], (batch, 8, 3)),
        "prev_valid": jnp.ones((batch,), bool),
        "label_free": jax.random.normal(k[5], (batch, 5, 3)),
    }


def time_train_step(mcfg: M.ModelConfig, cfg: BenchConfig, batch_size: int, flat_state: bool | None = None):
    """Median step time of the real sharded Phase-2 train step at one batch size -> (rows, holder, run):
    ``run()`` takes one more step; ``holder["state"]`` is the newest state (the step donates its input)
    in the step's form, ``holder["tree"]()`` the same in tree form. `flat_state`: the state as
    fpjax.flat buffers or as trees (None: train.loop's default on this backend)."""
    flat_state = loop.uses_flat_state(loop.LoopConfig.flat_state if flat_state is None else flat_state)

    def loss_fn(params, batch, key):
        return flow.loss(params, mcfg, key, batch, lam=1.0, mask_mode="full")

    ocfg = optim.OptimConfig(lr=1e-4, warmup_steps=10)
    mesh = data_mesh()
    state = loop.init_state(M.init(jax.random.key(0), mcfg), ocfg, 0)
    layout = flat.Layout.of(state.params) if flat_state else None
    if layout is not None:
        state = loop.flatten_state(state, layout)
    step = loop.make_train_step(loss_fn, ocfg, cfg.dtype, mesh, total_steps=1000, layout=layout)
    state = loop.replicate(state, mesh)
    rows = {"state_arrays": len(jax.tree.leaves(state))}
    batches = [
        loop.shard_batch(jax.device_get(synthetic_batch(mcfg, batch_size, jax.random.key(i))), mesh)
        for i in range(3)
    ]
    compiled = step.lower(state, batches[0]).compile()
    xla = compiled.cost_analysis()
    xla = xla[0] if isinstance(xla, list | tuple) else xla
    nan = float("nan")
    rows["xla_step_gflop"] = float(xla.get("flops", nan)) / 1e9 if xla else nan
    # XLA's count of the bytes its own kernels read and write: the element-wise traffic of the step
    # (library matmuls and the Pallas kernels are custom calls it does not cost in FLOPs).
    rows["xla_step_gbytes"] = float(xla.get("bytes accessed", nan)) / 1e9 if xla else nan
    for i in range(cfg.warmup):
        state, m = step(state, batches[i % 3])
        if i == 0:  # at init: the zero heads make it the same under either attention backend
            rows["first_loss"] = float(m["loss"])
    jax.block_until_ready(m)
    # As train.loop.run steps: dispatched back to back, the host never waiting on the device, so
    # one step's dispatch overlaps the previous step's kernels. The median of `steps` blocking calls
    # (dispatch + kernels + sync, serialised) is kept beside it as the latency of one step.
    t0 = time.perf_counter()
    for i in range(cfg.steps):
        state, m = step(state, batches[i % 3])
    jax.block_until_ready(m["loss"])
    step_s = (time.perf_counter() - t0) / cfg.steps
    t = []
    for i in range(cfg.steps):
        t0 = time.perf_counter()
        state, m = step(state, batches[i % 3])
        jax.block_until_ready(m["loss"])
        t.append(time.perf_counter() - t0)
    model_flops = 3 * model_cost.flops_per_step(mcfg, batch_size)
    rows.update(
        batch=batch_size,
        dtype=cfg.dtype,
        step_ms=step_s * 1e3,
        step_blocking_ms=float(np.median(t)) * 1e3,
        samples_per_s=batch_size / step_s,
        model_gflop_per_step=model_flops / 1e9,
        achieved_tflops=model_flops / step_s / 1e12,
    )
    holder = {"state": state}

    def run_step():  # for the profiler: the state advances, as in training
        holder["state"], m = step(holder["state"], batches[0])
        return m["loss"]

    def tree_state():
        st = holder["state"]
        return st if layout is None else loop.unflatten_state(st, layout)

    holder["tree"] = tree_state

    return rows, holder, run_step


def _add_mfu(r: dict, peak: float | None, ceiling: float) -> None:
    r["mfu_vs_datasheet"] = r["achieved_tflops"] / peak if peak else float("nan")
    r["mfu_vs_measured_matmul"] = r["achieved_tflops"] / ceiling
    _progress(r)


def perturbed(params, scale: float = 0.02, seed: int = 11):
    """Every weight moved off its init: zero-initialised heads and gates would make any two attention
    implementations give the same outputs (and no gradient through them)."""
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.key(seed), len(leaves))
    return tree.unflatten(
        [x + scale * jax.random.normal(k, x.shape, x.dtype) for x, k in zip(leaves, keys, strict=True)]
    )


def _bf16(tree):
    return jax.tree.map(lambda x: x.astype(jnp.bfloat16) if x.dtype == jnp.float32 else x, tree)


def _time_plans(params, mcfg: M.ModelConfig, cfg: BenchConfig, one: dict, profiles: dict, runs_only=False):
    """Batch-1 latencies of the 3-step plan as train.policy runs it (AdaLN modulations folded, weights
    joined and packed: flow.fold_schedule, flow.sampling_weights), the same plan in bfloat16 (the
    onboard engine runs FP16), with the weights as a plain tree, the unfolded plan and one model
    evaluation, traced under the current attention backend -> (rows, the plan's ctrl with `perturbed`
    weights, for comparing backends)."""
    cond = {k: one[k] for k in ("cond_latent", "state_goal", "speed_cmd", "prev_ctrl")}

    @jax.jit
    def plan(weights, key, cond, prev_valid, folded):
        return flow.sample(weights, mcfg, key, **cond, prev_valid=prev_valid, folded=folded)["ctrl"]

    @jax.jit
    def plan_unfolded(params, key, cond, prev_valid):
        return flow.sample(params, mcfg, key, **cond, prev_valid=prev_valid)["ctrl"]

    @jax.jit
    def evaluate_once(params, cond, prev_valid):
        h, w = mcfg.latent_hw
        z_v = jnp.zeros((1, mcfg.future_frames, h, w, mcfg.latent_channels))
        return M.apply(params, mcfg, **cond, prev_use=prev_valid, noisy_video=z_v, t_video=jnp.ones(1),
                       noisy_action=jnp.zeros((1, 5, 3)), t_action=jnp.ones(1))[1]  # fmt: skip

    def prepared(p):  # as train.policy does once per checkpoint -> (weights, folded)
        return flow.sampling_weights(p), flow.fold_schedule(p, mcfg)  # flow.SAMPLE_STEPS, as the paper

    pv = one["prev_valid"]
    weights, folded = prepared(params)
    key0, key1 = jax.random.key(0), jax.random.key(1)  # made once: a key per call is a dispatch too
    probe = perturbed(params)
    w_probe, f_probe = prepared(probe)
    ctrl = jax.block_until_ready(plan(w_probe, key0, cond, pv, f_probe))
    plan_t = call_seconds(lambda: plan(weights, key1, cond, pv, folded), cfg.plan_runs, warmup=3)
    rows = {"plan_3step_ms_median": float(np.median(plan_t)) * 1e3}
    rows["plan_3step_ms_max"] = float(np.max(plan_t)) * 1e3
    if runs_only:
        return rows, ctrl
    w_probe16, f_probe16 = prepared(_bf16(probe))
    ctrl16 = plan(w_probe16, key0, cond, pv, f_probe16)
    rows["plan_bf16_ctrl_max_diff_m"] = float(jnp.max(jnp.abs(ctrl16 - ctrl)))
    w16, f16 = prepared(_bf16(params))
    timed = {
        "plan_3step_bf16": lambda: plan(w16, key1, cond, pv, f16),
        "plan_3step_tree_weights": lambda: plan(params, key1, cond, pv, folded),
        "plan_3step_unfolded": lambda: plan_unfolded(params, key1, cond, pv),
        "one_eval": lambda: evaluate_once(params, cond, pv),
    }
    for name, fn in timed.items():
        jax.block_until_ready(fn())
        rows[f"{name}_ms_median"] = float(np.median(call_seconds(fn, cfg.plan_runs))) * 1e3
    rows["plan_over_3_evals"] = rows["plan_3step_ms_median"] / (3 * rows["one_eval_ms_median"])
    _progress(rows)
    if cfg.profile_dir:
        plans = {"plan": lambda: plan(weights, key1, cond, pv, folded), "plan_bf16": timed["plan_3step_bf16"],
                 "plan_unfolded": timed["plan_3step_unfolded"]}  # fmt: skip
        for name, fn in plans.items():
            title = name.replace("plan", "plan_3step", 1)
            profiles[title] = trace_summary.profile(fn, 20, f"{cfg.profile_dir}/{name}")
            print(trace_summary.format_table(profiles[title], title), flush=True)
            rows[f"{name}_kernels"] = profiles[title]["kernels"]
    return rows, ctrl


def main(cfg: BenchConfig) -> dict:
    mcfg = M.PRESETS[cfg.model]
    dev = jax.devices()[0]
    rows = {"device": f"{jax.device_count()} x {dev.device_kind}", "model": cfg.model}
    profiles = {}

    def stage_done(part: dict) -> None:
        """Print a finished stage and rewrite --out with every row so far, so that a run cut
        short by a timeout still leaves its numbers (`complete` tells the two apart)."""
        _progress(part)
        if cfg.out:
            write_json_atomic(cfg.out, dict(rows, profiles=profiles, complete=False))

    rows["params_M"] = model_cost.param_count(mcfg) / 1e6
    ceiling = matmul_ceiling(cfg.matmul_n, cfg.dtype)
    rows["matmul_ceiling_tflops"] = ceiling
    rows["xla_flags"] = os.environ.get("XLA_FLAGS", "")
    stage_done(rows)

    peak = _peak(cfg.dtype)
    main_backend = cfg.attention
    rows["attention"] = "pallas" if ja.use_pallas(main_backend) else "xla"
    other = "xla" if rows["attention"] == "pallas" else "pallas"
    compare = jax.default_backend() == "gpu" if cfg.compare is None else cfg.compare
    params = M.init(jax.random.key(0), mcfg)
    if not cfg.plan_only:
        with ja.use_backend(main_backend):
            r, holder, run_step = time_train_step(mcfg, cfg, cfg.batch_size)
        _add_mfu(r, peak, ceiling)
        rows.update(r)
        if cfg.profile_dir:  # the step was traced under main_backend; the profile replays it
            profiles["train_step"] = trace_summary.profile(run_step, 5, cfg.profile_dir + "/step")
            print(trace_summary.format_table(profiles["train_step"], "train_step"), flush=True)
        params = holder["tree"]().params  # trained a few steps: not the zero-init heads
        del holder, run_step
        if cfg.compare_state_forms:  # the same step with the train state in loop.flat_state's other form
            other_flat = not loop.uses_flat_state(loop.LoopConfig.flat_state)
            name = "flat_state" if other_flat else "tree_state"
            with ja.use_backend(main_backend):
                r = time_train_step(mcfg, cfg, cfg.batch_size, flat_state=other_flat)[0]
            rows.update(
                {
                    f"{name}_{k}": r[k]
                    for k in ("state_arrays", "xla_step_gbytes", "step_ms", "step_blocking_ms")
                }
            )
            rows[f"step_speedup_vs_{name}"] = rows[f"{name}_step_ms"] / rows["step_ms"]
            stage_done({k: v for k, v in rows.items() if name in k})

    params = jax.device_put(params)  # stays on the device: a host copy would be re-sent every call
    one = synthetic_batch(mcfg, 1, jax.random.key(7))  # device arrays
    with ja.use_backend(main_backend):
        plan_rows, ctrl = _time_plans(params, mcfg, cfg, one, profiles)
    rows.update(plan_rows)
    stage_done(plan_rows)
    if "train_step" in profiles:
        rows["step_kernels"] = profiles["train_step"]["kernels"]
    if compare:  # the other attention backend on the same weights, batch and keys
        with ja.use_backend(other):
            if not cfg.plan_only:
                r = time_train_step(mcfg, cfg, cfg.batch_size)[0]
                _add_mfu(r, peak, ceiling)
                rows.update({f"{other}_{k}": r[k] for k in ("step_ms", "samples_per_s", "mfu_vs_datasheet")})
            other_rows, other_ctrl = _time_plans(params, mcfg, cfg, one, {}, runs_only=True)
        rows.update({f"{other}_{k}": v for k, v in other_rows.items()})
        rows["plan_ctrl_max_diff_m"] = float(jnp.max(jnp.abs(ctrl - other_ctrl)))
        if not cfg.plan_only:
            rows["step_speedup_vs_" + other] = rows[f"{other}_step_ms"] / rows["step_ms"]
        rows["plan_speedup_vs_" + other] = (
            rows[f"{other}_plan_3step_ms_median"] / rows["plan_3step_ms_median"]
        )
        stage_done(
            {
                k: v
                for k, v in rows.items()
                if k.startswith((other, "plan_ctrl", "step_speedup", "plan_speedup"))
            }
        )
    if cfg.vae and not cfg.plan_only:
        rows.update(bench_vae.rows(cfg.vae, cfg.dtype, cfg.vae_batch, cfg.vae_runs, ceiling))
        stage_done({k: v for k, v in rows.items() if k.startswith("vae")})
    # The sweep comes last: its large-batch compiles are the slowest part, and a timeout there
    # should not cost the plan's numbers.
    for batch_size in () if cfg.plan_only else cfg.sweep:
        with ja.use_backend(main_backend):
            r, holder, run_step = time_train_step(mcfg, cfg, batch_size)
        _add_mfu(r, peak, ceiling)
        for k in ("step_ms", "samples_per_s", "achieved_tflops", "mfu_vs_datasheet"):
            rows[f"b{batch_size}_{k}"] = r[k]
        del holder, run_step
        stage_done({k: v for k, v in rows.items() if k.startswith(f"b{batch_size}_")})
    print(f"{'quantity':<28} value")
    for k, v in rows.items():
        print(f"{k:<28} {v:.4g}" if isinstance(v, float) else f"{k:<28} {v}")
    if cfg.out:
        write_json_atomic(cfg.out, dict(rows, profiles=profiles, complete=True))
    return rows


if __name__ == "__main__":
    from fpjax.base import cli

    cli.run_main(main, BenchConfig, PRESETS, prog="train.bench")
