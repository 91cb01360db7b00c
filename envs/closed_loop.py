"""Closed-loop episodes of any planner in the batched environment, jitted end to end.

A planner is a `Planner(init, plan)` pair: `init(state_B) -> memory` and
`plan(memory, state_B, key) -> (memory, ctrl_Bx8x3)` (ego frame of `state_B.obs`), called every
`replan_dt`; memory is any pytree (a fused occupancy map, say; `()` for stateless planners). Planners
that fly from onboard sensing read only `state_B.obs`; the privileged expert also reads the world.
The controller tracks the latest plan at 100 Hz inside `envs.env.step`. Every world runs
one episode (no auto-reset) until it ends or `max_steps` pass; finished worlds are frozen.

`python -m envs.closed_loop` measures the privileged expert's success over a speed x sparsity grid.
Shapes: B worlds (episodes), S steps.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import sys
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs import env as envlib
from envs import expert as expertlib
from envs import forest, quadrotor, scenery, visibility
from envs import guide as guidelib
from fpjax import bernstein as bz
from fpjax import statevec as sv


class Planner(NamedTuple):
    """`init`, `plan` as in the module docstring. A planner that reads large arrays (network weights)
    lists them in `consts` and gives `rebind(consts) -> Planner` reading those instead: `jit_run`
    then passes them into the compiled program as arguments. Closed over, jit would bake them into
    the program as constants (250 MB for the base model: slow compiles, a copy per program)."""

    init: Callable
    plan: Callable
    consts: Any = ()
    rebind: Callable | None = None


def bind(planner: Planner, consts) -> Planner:
    """The planner reading `consts` (traced arguments inside jit) instead of its own."""
    return planner if planner.rebind is None else planner.rebind(consts)


def jit_run(planner: Planner, max_steps: int, record: bool = False):
    """`run` jitted with the planner's consts as an argument: -> fn(consts, state_B, key)."""
    return jax.jit(lambda c, s, k: run(bind(planner, c), s, k, max_steps, record=record))


def stateless(plan_fn) -> Planner:
    """A Planner from `plan_fn(state_B, key) -> ctrl_Bx8x3`."""
    return Planner(lambda state: (), lambda memory, state, key: (memory, plan_fn(state, key)))


def expert_plan_batch(state: envlib.State, key, ecfg: expertlib.ExpertConfig, fields=None):
    """The privileged expert for every world of a batch -> (ctrl_Bx8x3 in the ego frame, info);
    ``fields``: the worlds' envs.guide fields (batched), needed when ``ecfg.guide``."""
    cfg = state.cfg
    qs = jax.vmap(quadrotor.read_state)(state.data)
    # a0 of the plan being executed at the replan instant, as in the observation (DESIGN.md).
    a0 = jnp.where(
        state.plan_valid[:, None], bz.acceleration(state.plan_8x3, cfg.replan_dt, cfg.horizon_s), 0.0
    )
    keys = jax.random.split(key, qs.pos_x3.shape[0])
    world = state.world
    if ecfg.sensing_limited:
        seen = functools.partial(visibility.seen_world, cam=cfg.camera, near_m=ecfg.near_m)
        world = jax.vmap(seen)(world, qs.pos_x3, qs.quat_x4)
    plan = jax.vmap(expertlib.plan, in_axes=(0, 0, 0, 0, 0, 0, 0, 0, 0, None, None if fields is None else 0))
    ctrl_w, info = plan(
        world, qs.pos_x3, qs.vel_x3, a0, state.world.goal_x3, state.speed_cmd,
        state.plan_8x3, state.plan_valid, keys, ecfg, fields,
    )  # fmt: skip
    return jax.vmap(sv.world_to_ego_points)(ctrl_w, qs.pos_x3, sv.yaw_of_quat(qs.quat_x4)), info


def expert_planner(ecfg: expertlib.ExpertConfig) -> Planner:
    """The privileged expert as a planner: reads the true state and the world. With ``ecfg.guide``
    its memory is each world's envs.guide field, built once per episode."""
    if not ecfg.guide:
        return stateless(lambda state, key: expert_plan_batch(state, key, ecfg)[0])

    def init(state):
        return jax.vmap(guidelib.build, in_axes=(0, None))(state.world, ecfg.guide_grid)

    return Planner(init, lambda fields, state, key: (fields, expert_plan_batch(state, key, ecfg, fields)[0]))


def reset_episodes(keys_B, speeds_B, cfg: envlib.EnvConfig) -> envlib.State:
    """One world per key with a given commanded speed each (same scenes for every planner)."""

    def one(k, v):
        s = envlib.reset(k, cfg)
        obs = s.obs._replace(speed_cmd=jnp.asarray(v, jnp.float32))
        return dataclasses.replace(s, speed_cmd=jnp.asarray(v, jnp.float32), obs=obs)

    return jax.vmap(one)(keys_B, speeds_B)


def run(planner: Planner, state_B: envlib.State, key, max_steps: int, record: bool = False):
    """Fly up to `max_steps` replans -> (final state, per-step trace or None).

    A `lax.while_loop` that stops as soon as every world's episode has ended: finished worlds are
    frozen by envs.env.step, so the result equals that of all `max_steps` steps (replan i always gets
    key i of `split(key, max_steps)`). The trace has `max_steps` rows; rows after the stop repeat the
    last one, as the frozen worlds would have.
    """
    keys = jax.random.split(key, max_steps)

    def record_row(new, ctrl):
        qs = jax.vmap(quadrotor.read_state)(new.data)
        return {"pos": qs.pos_x3, "vel": qs.vel_x3, "done": new.status.done, "ctrl_ego": ctrl}

    def advance(memory, state, k):
        memory, ctrl = planner.plan(memory, state, k)
        return memory, envlib.step_batch(state, ctrl), ctrl

    memory0 = planner.init(state_B)
    trace0 = None
    if record:
        shapes = jax.eval_shape(lambda m, s: record_row(*advance(m, s, keys[0])[1:]), memory0, state_B)
        trace0 = jax.tree.map(lambda a: jnp.zeros((max_steps, *a.shape), a.dtype), shapes)

    def cond(carry):
        i, _, state, _ = carry
        return (i < max_steps) & ~jnp.all(state.status.done)

    def body(carry):
        i, memory, state, trace = carry
        memory, new, ctrl = advance(memory, state, keys[i])
        if record:
            row = record_row(new, ctrl)
            trace = jax.tree.map(lambda t, r: jax.lax.dynamic_update_index_in_dim(t, r, i, 0), trace, row)
        return i + 1, memory, new, trace

    n, _, final, trace = jax.lax.while_loop(cond, body, (jnp.int32(0), memory0, state_B, trace0))
    if record:
        last = jnp.maximum(n - 1, 0)
        fill = jnp.arange(max_steps) < n

        def pad(t):
            f = fill.reshape((max_steps,) + (1,) * (t.ndim - 1))
            return jnp.where(f, t, jax.lax.dynamic_index_in_dim(t, last, 0, keepdims=True))

        trace = jax.tree.map(pad, trace)
    return final, trace


def episode_metrics(final: envlib.State, speeds_B) -> dict:
    """Per-episode arrays (numpy) of everything the tables need."""
    st, m = jax.device_get(final.status), jax.device_get(final.metrics)
    t = np.asarray(m.time, np.float64)
    length = np.asarray(m.path_length, np.float64)
    mean_speed = length / np.maximum(t, 1e-9)
    # A non-finite vehicle state (a planner that emitted NaN) fails every flag test silently; it is
    # counted apart so that it never reads as a timeout.
    qpos, qvel = np.asarray(final.data.qpos), np.asarray(final.data.qvel)
    diverged = ~(np.isfinite(qpos).all(-1) & np.isfinite(qvel).all(-1))
    ended = np.asarray(st.success) | np.asarray(st.collision) | np.asarray(st.out_of_bounds)
    return {
        "success": np.asarray(st.success),
        "collision": np.asarray(st.collision),
        "timeout": ~ended & ~diverged,
        "out_of_bounds": np.asarray(st.out_of_bounds),
        "ground_hit": np.asarray(st.ground_hit),  # of the collisions, those with the ground plane
        "diverged": diverged & ~ended,
        "time": t,
        "mean_speed": mean_speed,
        "peak_speed": np.asarray(m.max_speed, np.float64),
        "v_cmd_ratio": mean_speed / np.asarray(speeds_B, np.float64),
        "norm_jerk": np.asarray(m.jerk_sq, np.float64) * t**5 / np.maximum(length, 1e-9) ** 2,
        "speed_cmd": np.asarray(speeds_B, np.float64),
    }


def pool(ep: dict) -> dict:
    ok = ep["success"]
    out = {"episodes": int(ok.size)}
    for k in ("success", "collision", "timeout", "out_of_bounds", "diverged", "ground_hit"):
        out[f"{k}_rate"] = float(np.mean(ep[k]))
    for k in ("time", "mean_speed", "peak_speed", "v_cmd_ratio", "norm_jerk"):
        vals = ep[k][ok]
        out[k] = [float(vals.mean()), float(vals.std())] if vals.size else [float("nan"), float("nan")]
    return out


def pool_by_speed(ep: dict, speeds) -> dict:
    """`pool` of each commanded speed's episodes, keyed by the speed."""
    return {v: pool({k: a[ep["speed_cmd"] == v] for k, a in ep.items()}) for v in speeds}


def summarize(state_B: envlib.State, speeds_B) -> dict:
    """Rates and (mean, std) of the episode metrics over a batch of finished episodes."""
    return pool(episode_metrics(state_B, speeds_B))


@dataclasses.dataclass(frozen=True)
class ExpertEvalConfig:
    speeds: tuple[float, ...] = (3.0, 4.0, 5.0, 6.0, 7.0, 8.0)
    sparsities: tuple[float, ...] = (10.0, 15.0)
    scene: str = "plain"  # envs.scenery.SCENES: "rich" flies leaning, forked, branched forests
    trials: int = 100
    seed: int = 0
    max_steps: int = 300
    out: str = ""
    expert: expertlib.ExpertConfig = expertlib.ExpertConfig()


def main(cfg: ExpertEvalConfig) -> dict:
    """Every speed of one sparsity flies in one batch: trials x speeds worlds, one compile."""
    results = {}
    planner = expert_planner(cfg.expert)
    for s in cfg.sparsities:
        ecfg = envlib.EnvConfig(world=forest.WorldConfig(sparsity=s, **scenery.scene(cfg.scene)))
        t0 = time.perf_counter()
        trial_keys = jax.random.split(jax.random.key(cfg.seed), cfg.trials)
        keys = jnp.repeat(trial_keys, len(cfg.speeds), axis=0)
        speeds = jnp.tile(jnp.asarray(cfg.speeds, jnp.float32), cfg.trials)
        runner = jax.jit(lambda st, k: run(planner, st, k, cfg.max_steps)[0])
        final = runner(reset_episodes(keys, speeds, ecfg), jax.random.key(cfg.seed + 1))
        jax.block_until_ready(final.status)
        wall = time.perf_counter() - t0
        for v, r in pool_by_speed(episode_metrics(final, speeds), cfg.speeds).items():
            results[f"sparsity={s:g},speed={v:g}"] = r
            print(f"sparsity {s:g} speed {v:g}: " + json.dumps(r), file=sys.stderr, flush=True)
        print(f"sparsity {s:g}: {keys.shape[0]} episodes in {wall:.1f} s", file=sys.stderr, flush=True)
    if cfg.out:
        with open(cfg.out, "w") as f:
            json.dump(results, f, indent=1)
    return results


if __name__ == "__main__":
    from fpjax.base import cli

    cli.run_main(main, ExpertEvalConfig, {"default": ExpertEvalConfig()}, prog="envs.closed_loop")
