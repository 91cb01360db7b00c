"""A planner that ignores the camera: the floor every depth-based planner must clear.

The YOPO-style lattice (envs.baselines.yopo) scored on an empty depth image: the same primitives,
speed profile, progress, smoothness and consistency terms from the same state-goal vector, with no
obstacle ever seen. It flies toward the goal at the commanded speed and survives a forest only where
the route happens to be clear, so its success rate is what a learned planner reaches without using
depth at all; a learned planner near it has learnt to fly, not to avoid.

Shapes: B worlds, H x W image.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import closed_loop
from envs.baselines import yopo


def plan_one(s_25, speed, prev_8x3, prev_valid, cfg: yopo.YopoConfig, cam):
    """One replan -> (ctrl_8x3 ego frame, cost): yopo.plan_one on an image with no return anywhere."""
    empty_HxW = jnp.zeros((cam.height, cam.width), jnp.float32)  # 0 m: no return (DESIGN.md)
    return yopo.plan_one(empty_HxW, s_25, speed, prev_8x3, prev_valid, cfg, cam)


def planner(cfg: yopo.YopoConfig | None = None) -> closed_loop.Planner:
    """Stateless batched planner reading ``state_B.obs`` except its depth image."""
    cfg = yopo.YopoConfig() if cfg is None else cfg

    def plan_fn(state, key):
        del key  # deterministic
        o = state.obs

        def one(s, speed, prev, valid):
            return plan_one(s, speed, prev, valid, cfg, state.cfg.camera)[0]

        return jax.vmap(one)(o.state_goal_25, o.speed_cmd, o.prev_ctrl_8x3, o.prev_valid)

    return closed_loop.stateless(plan_fn)
