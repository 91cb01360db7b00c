"""Where a batch-1 plan's wall time goes beyond its kernels, on this device.

    python scripts/plan_overhead.py [--preset=base] [--runs=300] [--profile_dir=/tmp/po]

Times, in one process: a jitted no-op over N small argument buffers (the runtime's per-buffer cost),
then the 3-step plan as train.bench runs it (weights as a tree of ~170 arrays) against the same plan
with the weights passed as a `Packed` tree (one stack per shape). With --profile_dir, each plan's
kernels (busy time, count) and its host events with the most time per call.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from fpjax import flow
from fpjax import model as M
from fpjax.packed import Packed
from train import bench, trace_summary


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="base")
    ap.add_argument("--runs", type=int, default=300)
    ap.add_argument("--profile_dir", default="")
    args = ap.parse_args()
    print(f"device {jax.devices()[0].device_kind}")

    for n in (1, 64, 170, 340):
        xs = [jnp.full((4,), float(i)) for i in range(n)]
        noop = jax.jit(lambda xs: xs[0][:1] + 1.0)
        t = bench.call_seconds(lambda xs=xs, noop=noop: noop(xs), args.runs, warmup=5)
        print(f"noop over {n:4d} buffers: {np.median(t) * 1e6:8.1f} us median", flush=True)

    cfg = M.PRESETS[args.preset]
    params = jax.device_put(bench.perturbed(M.init(jax.random.key(0), cfg)))
    one = bench.synthetic_batch(cfg, 1, jax.random.key(7))
    cond = {k: one[k] for k in ("cond_latent", "state_goal", "speed_cmd", "prev_ctrl")}
    pv = one["prev_valid"]
    folded = flow.fold_schedule(params, cfg, 3)
    packed = Packed.pack(params)
    print(
        f"weights: {len(jax.tree.leaves(params))} arrays as a tree, {len(packed.stacks)} packed", flush=True
    )

    @jax.jit
    def plan(params, key, cond, prev_valid, folded):  # flow.sample takes a tree or a Packed
        return flow.sample(params, cfg, key, **cond, prev_valid=prev_valid, steps=3, folded=folded)["ctrl"]

    key = jax.random.key(1)
    ref = plan(params, key, cond, pv, folded)
    out = plan(packed, key, cond, pv, folded)
    print(f"packed vs tree: max |ctrl diff| {float(jnp.max(jnp.abs(out - ref))):.3g} m", flush=True)
    for name, w in (("tree", params), ("packed", packed)):
        t = bench.call_seconds(lambda w=w: plan(w, key, cond, pv, folded), args.runs, warmup=5)
        print(f"plan, weights as {name:6s}: {np.median(t) * 1e3:.3f} ms median, "
              f"{np.percentile(t, 90) * 1e3:.3f} ms p90", flush=True)  # fmt: skip
        if args.profile_dir:
            s = trace_summary.profile(
                lambda w=w: plan(w, key, cond, pv, folded), 20, f"{args.profile_dir}/{name}"
            )
            print(trace_summary.format_table(s, f"plan_{name}"), flush=True)
            for r in trace_summary.host_top(s["trace"], 20, top=25):
                print(f"  host {r['us']:9.1f} us x{r['count']:<7.1f} {r['name']}")


if __name__ == "__main__":
    main()
