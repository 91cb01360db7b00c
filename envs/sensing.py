"""Onboard-realistic sensing for closed-loop evaluation: D455-like depth, visual-inertial odometry.

`realistic(planner, cfg)` wraps any envs.closed_loop.Planner so that it flies on what an onboard stack
would give it instead of the simulator's truth; the vehicle still flies in the true world. Its latency
is applied by the environment (`EnvConfig.latency_s`: the new plan takes over from the old one that
many seconds after the observation). Every draw comes from the episode's own key and the replan key,
so every planner meets the same noise on the same scene.

Depth (`noisy_depth`, jnp, in jit; the same model and `NoiseConfig` as envs.depth_noise's host
version, plus edge fattening; its parameters `STEREO_FIT`, fitted to the stereo model): foreground
spreads `edge_fatten_px` pixels sideways over a background more than `edge_jump` behind it (block
matching's fattening), Gaussian error sigma_0 + sigma_z2 z^2, pixels at depth discontinuities dropped
with probability `edge_dropout`, random square holes, and returns outside [min_range, max_range] read 0.

Odometry (`Odometry`, drawn once per episode): the estimate's displacement from the start is the
true one scaled by (1 + s), s ~ N(0, scale_sigma) per axis (a VIO's scale error: drift in proportion
to distance flown), plus a random walk of `walk_sigma` m/sqrt(s); its yaw drifts at a constant rate
~ N(0, yaw_rate_sigma) plus white noise `yaw_sigma`; its velocity is the true one scaled alike plus
white noise `vel_sigma`. The planner reads the estimate in its observation (state-goal vector, the
previous plan in its ego frame) and as the vehicle's pose (`state.data`, which map-based planners fuse
depth with); the plan it returns is flown relative to the estimated heading, as an onboard
controller tracking the plan in the odometry frame would.

Shapes: B worlds, H x W depth pixels.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs import closed_loop, quadrotor
from envs.depth_noise import NoiseConfig
from fpjax import statevec as sv

_EPISODE_SALT = 0x5E45  # folded into each world's key for its episode's odometry errors


# The noise model fitted to envs.stereo's D455 model on training forests (envs.sensing_fit, run by
# `python -m envs.stereo_check`; its results/stereo.json lays both models' statistics side by side).
STEREO_FIT = NoiseConfig(sigma_0=0.0011, sigma_z2=0.0046, edge_dropout=0.0, hole_rate=0.0022)


@dataclasses.dataclass(frozen=True)
class SensingConfig:
    depth: NoiseConfig = STEREO_FIT
    edge_fatten_px: int = 1  # foreground spreads this far sideways over a farther background
    # Visual-inertial odometry at drone speeds: 0.5-2 % of distance flown is typical of published VIO
    # drift figures; 1 % scale error, a few cm of random walk and about 1 degree of yaw per 30 s.
    scale_sigma: float = 0.01
    walk_sigma: float = 0.02  # m / sqrt(s)
    vel_sigma: float = 0.05  # m/s
    yaw_rate_sigma_deg: float = 0.05  # deg/s
    yaw_sigma_deg: float = 0.2  # deg

    def __post_init__(self):
        for name in ("edge_fatten_px", "scale_sigma", "walk_sigma", "vel_sigma", "yaw_rate_sigma_deg",
                     "yaw_sigma_deg"):  # fmt: skip
            if getattr(self, name) < 0:
                raise ValueError(f"SensingConfig.{name}={getattr(self, name)!r} must be >= 0")


def _window(x_HxW, size: int, op: str):
    """size x size max or min filter, the image border ignored (cv2's default for dilate and erode)."""
    init, fn = (-jnp.inf, jax.lax.max) if op == "max" else (jnp.inf, jax.lax.min)
    pad = size // 2
    return jax.lax.reduce_window(x_HxW, init, fn, (size, size), (1, 1), ((pad, pad), (pad, pad)))


def edge_mask(depth_HxW, cfg: NoiseConfig):
    """envs.depth_noise.edge_mask in jnp: valid pixels within edge_width of a depth jump larger than
    edge_jump (3 x 3 neighbourhood) or of the valid region's border."""
    valid = depth_HxW > 0
    hi = _window(jnp.where(valid, depth_HxW, 0.0), 3, "max")
    lo = _window(jnp.where(valid, depth_HxW, 1e6), 3, "min")
    jump = valid & (hi - lo > cfg.edge_jump)
    v = valid.astype(jnp.float32)
    border = _window(v, 3, "max") > _window(v, 3, "min")
    edges = (jump | border).astype(jnp.float32)
    if cfg.edge_width > 1:
        edges = _window(edges, 2 * (cfg.edge_width - 1) + 1, "max")
    return (edges > 0) & valid


def fatten(depth_HxW, px: int, jump: float):
    """Block matching's edge fattening: a valid pixel with a valid pixel more than `jump` nearer within
    `px` columns takes that nearer depth."""
    if px == 0:
        return depth_HxW
    valid = depth_HxW > 0
    d = jnp.where(valid, depth_HxW, jnp.inf)
    near = jax.lax.reduce_window(d, jnp.inf, jax.lax.min, (1, 2 * px + 1), (1, 1), ((0, 0), (px, px)))
    return jnp.where(valid & (d - near > jump), near, depth_HxW)


def noisy_depth(key, depth_HxW, cfg: SensingConfig):
    """One clean z-depth image (0: no return) as the D455-like sensor would return it."""
    n = cfg.depth
    k_noise, k_edge, k_hole = jax.random.split(key, 3)
    clean = depth_HxW.astype(jnp.float32)
    valid = clean > 0
    d = fatten(clean, cfg.edge_fatten_px, n.edge_jump)
    d = d + jax.random.normal(k_noise, d.shape) * (n.sigma_0 + n.sigma_z2 * jnp.square(d))
    drop = edge_mask(clean, n) & (jax.random.uniform(k_edge, d.shape) < n.edge_dropout)
    if n.hole_rate > 0:
        seeds = (jax.random.uniform(k_hole, d.shape) < n.hole_rate).astype(jnp.float32)
        drop = drop | (_window(seeds, n.hole_size, "max") > 0)
    keep = valid & ~drop & (d >= n.min_range) & (d <= n.max_range)
    return jnp.where(keep, d, 0.0)


class Odometry(NamedTuple):
    """One episode's odometry errors (leading B in a batch)."""

    scale_x3: jnp.ndarray  # displacement scale error per world axis
    yaw_rate: jnp.ndarray  # rad/s
    walk_x3: jnp.ndarray  # m, the random walk so far


def draw_odometry(world_key, cfg: SensingConfig) -> Odometry:
    k_s, k_y = jax.random.split(jax.random.fold_in(world_key, _EPISODE_SALT))
    return Odometry(
        cfg.scale_sigma * jax.random.normal(k_s, (3,)),
        math.radians(cfg.yaw_rate_sigma_deg) * jax.random.normal(k_y, ()),
        jnp.zeros(3),
    )


def estimate(state, odo: Odometry, key, cfg: SensingConfig):
    """One world's (unbatched) odometry at this replan -> (odo with the walk advanced, est position,
    est velocity, yaw error, true quadrotor state)."""
    k_w, k_v, k_y = jax.random.split(key, 3)
    dt = state.cfg.replan_dt
    walk = odo.walk_x3 + cfg.walk_sigma * math.sqrt(dt) * jax.random.normal(k_w, (3,))
    qs = quadrotor.read_state(state.data)
    start = state.world.start_x3
    pos = start + (1.0 + odo.scale_x3) * (qs.pos_x3 - start) + walk
    vel = (1.0 + odo.scale_x3) * qs.vel_x3 + cfg.vel_sigma * jax.random.normal(k_v, (3,))
    yaw_err = odo.yaw_rate * state.metrics.time + math.radians(cfg.yaw_sigma_deg) * jax.random.normal(k_y, ())
    return odo._replace(walk_x3=walk), pos, vel, yaw_err, qs


def sensed_state(state, key, odo: Odometry, cfg: SensingConfig):
    """One world's state as the onboard stack sees it -> (state, odo, yaw error). The observation's
    acceleration and jerk (from the executing plan) and the previous plan keep their world meaning
    and are re-expressed in the estimated ego frame."""
    k_odo, k_depth = jax.random.split(key)
    odo, pos, vel, yaw_err, qs = estimate(state, odo, k_odo, cfg)
    yaw_true = sv.yaw_of_quat(qs.quat_x4)
    quat = sv.quat_mul(sv.yaw_quat(yaw_err), qs.quat_x4)  # the yaw error about the world's z
    obs = state.obs
    s = sv.split(obs.state_goal_25)
    a0_w, j0_w = sv.ego_to_world_vec(s["a0"], yaw_true), sv.ego_to_world_vec(s["j0"], yaw_true)
    s_est = sv.build(pos, vel, a0_w, j0_w, quat, state.world.goal_x3)
    prev = sv.world_to_ego_vec(obs.prev_ctrl_8x3, yaw_err)
    obs = obs._replace(depth_HxW=noisy_depth(k_depth, obs.depth_HxW, cfg), state_goal_25=s_est,
                       prev_ctrl_8x3=jnp.where(obs.prev_valid, prev, 0.0))  # fmt: skip
    data = state.data.replace(
        qpos=state.data.qpos.at[0:3].set(pos).at[3:7].set(quat), qvel=state.data.qvel.at[0:3].set(vel)
    )
    return dataclasses.replace(state, obs=obs, data=data), odo, yaw_err


def realistic(planner: closed_loop.Planner, cfg: SensingConfig = SensingConfig()) -> closed_loop.Planner:
    """`planner` flying on noisy depth and drifting odometry; memory: (its own, Odometry)."""

    def wrap(inner: closed_loop.Planner) -> closed_loop.Planner:
        def init(state_B):
            return inner.init(state_B), jax.vmap(lambda k: draw_odometry(k, cfg))(state_B.key)

        def plan(memory, state_B, key):
            mem, odo = memory
            # The sensing draws depend on the replan key alone: every planner meets the same noise.
            keys = jax.random.split(jax.random.fold_in(key, _EPISODE_SALT), state_B.speed_cmd.shape[0])
            seen, odo, yaw_err = jax.vmap(lambda s, k, o: sensed_state(s, k, o, cfg))(state_B, keys, odo)
            mem, ctrl = inner.plan(mem, seen, key)
            # Flown relative to the estimated heading: the true path turns by the yaw error.
            return (mem, odo), sv.ego_to_world_vec(ctrl, yaw_err[:, None])

        rebind = None if inner.rebind is None else (lambda consts: wrap(inner.rebind(consts)))
        return closed_loop.Planner(init, plan, inner.consts, rebind)

    return wrap(planner)
