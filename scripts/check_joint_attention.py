"""The Pallas joint attention against the XLA one inside the model, forward and gradient, on this device.

    python scripts/check_joint_attention.py [--preset=base] [--batch=8]

Prints, per (dtype, mask), the relative difference of the losses and the largest difference of every
parameter's gradient relative to that gradient's largest entry; exits 1 past the tolerance (float32 1e-4,
bfloat16 5e-2: the XLA path rounds its logits to bfloat16, the kernel keeps them in float32). XLA's
float32 products run at full precision here (jax_default_matmul_precision=highest): a GPU's default
TF32 would leave the reference itself about 1e-3 off, and the kernel computes float32 at IEEE precision.
The tests check the same on the CPU with Pallas's interpreter; this runs the Triton kernels.
"""

from __future__ import annotations

import argparse
import sys

import jax
import numpy as np

from fpjax import flow
from fpjax import joint_attention as ja
from fpjax import model as M
from train import bench


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="base")
    ap.add_argument("--batch", type=int, default=8)
    args = ap.parse_args()
    cfg = M.PRESETS[args.preset]
    params = M.init(jax.random.key(0), cfg)
    params = bench.perturbed(params, seed=1)  # zero heads and gates would hide every difference
    batch = bench.synthetic_batch(cfg, args.batch, jax.random.key(2))
    ok = True
    print(f"device {jax.devices()[0].device_kind}, preset {args.preset}, batch {args.batch}")
    jax.config.update("jax_default_matmul_precision", "highest")
    for dtype, tol, mode in (
        ("bfloat16", 5e-2, "full"),
        ("float32", 1e-4, "phase1"),
        ("float32", 1e-4, "full"),
    ):
        p = jax.tree.map(lambda x, dtype=dtype: x.astype(dtype), params)

        def loss(p, mode=mode):
            return flow.loss(p, cfg, jax.random.key(3), batch, mask_mode=mode)[0]

        res = {}
        for backend in ("xla", "pallas"):
            with ja.use_backend(backend):
                res[backend] = jax.jit(jax.value_and_grad(loss))(p)
        (la, ga), (lr, gr) = res["pallas"], res["xla"]
        worst, where = 0.0, ""
        named = jax.tree_util.tree_leaves_with_path(ga)
        for (path, a), r in zip(named, jax.tree.leaves(gr), strict=True):
            a, r = np.asarray(a, np.float32), np.asarray(r, np.float32)
            rel = float(np.max(np.abs(a - r)) / max(float(np.max(np.abs(r))), 1e-30))
            if rel > worst:
                worst, where = rel, jax.tree_util.keystr(path)
        dl = abs(float(la) - float(lr)) / abs(float(lr))
        good = dl < tol and worst < tol
        ok &= good
        print(f"{dtype:9s} {mode:7s} loss {float(lr):.6f} vs {float(la):.6f} (rel {dl:.1e}); "
              f"worst gradient rel diff {worst:.1e} at {where}  {'ok' if good else 'FAIL'}")  # fmt: skip
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
