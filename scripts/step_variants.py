"""The attention kernels' warps per program against the base train step and the batch-1 plan.

    python scripts/step_variants.py [--steps=20] [--plan_runs=300] [--profile_dir=/tmp/sv]

For each (forward, backward) warp count: the bf16 train step at batch 256 as train.bench times it
(back to back, and one step waited on alone) and, with --profile_dir, the two kernels' time per step;
then the 3-step plan (train.bench's, float32) for each forward warp count. One process, one device.
"""

from __future__ import annotations

import argparse

import jax
import numpy as np

from fpjax import flow
from fpjax import joint_attention as ja
from fpjax import model as M
from train import bench, trace_summary


def _kernel_ms(summary: dict, name: str) -> float:
    return sum(r["ms"] for r in summary["top"] if r["name"] == name)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--plan_runs", type=int, default=300)
    ap.add_argument("--profile_dir", default="")
    ap.add_argument("--step_warps", default="4:4,4:8,8:8")
    ap.add_argument("--plan_warps", default="4,2,8")
    args = ap.parse_args()
    mcfg = M.PRESETS["base"]
    cfg = bench.BenchConfig(steps=args.steps, plan_runs=args.plan_runs)
    print(f"device {jax.devices()[0].device_kind}", flush=True)
    with ja.use_backend("pallas"):
        for pair in args.step_warps.split(","):
            fwd, bwd = (int(x) for x in pair.split(":"))
            ja.NUM_WARPS.update(joint_attention_fwd=fwd, joint_attention_bwd=bwd)
            ja._build.cache_clear()
            r, _, run_step = bench.time_train_step(mcfg, cfg, 256)
            line = f"step warps fwd {fwd} bwd {bwd}: {r['step_ms']:.2f} ms back to back, "
            line += f"{r['step_blocking_ms']:.2f} ms alone, loss {r['first_loss']:.4f}"
            if args.profile_dir:
                s = trace_summary.profile(run_step, 3, f"{args.profile_dir}/step_{fwd}_{bwd}", top=40)
                line += f"; kernels {s['kernel_ms']:.2f} ms, fwd {_kernel_ms(s, 'joint_attention_fwd'):.3f}"
                line += f" ms, bwd {_kernel_ms(s, 'joint_attention_bwd'):.3f} ms"
            print(line, flush=True)
            del run_step
        params = jax.device_put(bench.perturbed(M.init(jax.random.key(0), mcfg)))
        one = bench.synthetic_batch(mcfg, 1, jax.random.key(7))
        cond = {k: one[k] for k in ("cond_latent", "state_goal", "speed_cmd", "prev_ctrl")}
        weights, folded = flow.sampling_weights(params), flow.fold_schedule(params, mcfg, 3)
        key = jax.random.key(1)
        for fwd in (int(x) for x in args.plan_warps.split(",")):
            ja.NUM_WARPS.update(joint_attention_fwd=fwd, joint_attention_bwd=4)
            ja._build.cache_clear()

            @jax.jit
            def plan(w, key, cond, pv, f):
                return flow.sample(w, mcfg, key, **cond, prev_valid=pv, steps=3, folded=f)["ctrl"]

            t = bench.call_seconds(
                lambda: plan(weights, key, cond, one["prev_valid"], folded), args.plan_runs, 5
            )
            print(f"plan warps fwd {fwd}: {np.median(t) * 1e3:.3f} ms median", flush=True)


if __name__ == "__main__":
    main()
