"""The batched forest environment: functional ``reset(key, cfg) -> State``, ``step(state, ctrl) -> State``.

A step takes a plan, eight Bernstein control points in the ego frame of the current observation
(DESIGN.md), and advances one replanning interval (0.1 s): the controller tracks the plan at 100 Hz
over 500 Hz physics. Collision (centre within trunk radius + drone_radius of a trunk axis, within
drone_radius of a box or of the ground) and success (within goal_radius of the goal, no collision
before) are checked at every control tick. The observation is the depth image, the 25-d state-goal
vector s and the commanded speed, plus the previous plan in the current ego frame. In s, p0 and v0
are measured; a0 and j0 are the executing plan's at the replan instant (zero at reset), so that
consecutive plans join with continuous acceleration, as a receding-horizon planner does.

Episodes: ``status`` and ``metrics`` describe the episode the last step belonged to. Without
auto-reset a finished world is frozen (steps return it unchanged) until reset; with
``auto_reset`` the step that ends an episode returns the next episode's world, vehicle and
observation, with the finished episode's status and metrics, and the following step starts them anew.
Everything is jit- and vmap-able over worlds (`reset_batch`, `step_batch`). The config is static pytree
metadata of State, so ``step`` needs no config argument.

Shape legend: B worlds, H x W image, ``ctrl_8x3`` control points, T control ticks per step.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from mujoco import mjx

from envs import controller, depth, forest, quadrotor
from envs.camera import CameraConfig
from fpjax import bernstein as bz
from fpjax import statevec as sv


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    world: forest.WorldConfig = forest.WorldConfig()
    quad: quadrotor.QuadConfig = quadrotor.QuadConfig()
    camera: CameraConfig = CameraConfig()
    control: controller.ControllerConfig = controller.ControllerConfig()
    replan_dt: float = 0.1  # s per step
    horizon_s: float = bz.HORIZON_S
    # m/s, commanded cruise speed ~ U per episode: reset's range unless it is given one (the state then
    # carries it as data, State.speed_range, which auto-reset draws from).
    speed_range: tuple[float, float] = (3.0, 8.0)
    drone_radius: float = 0.2  # m
    goal_radius: float = 1.0  # m
    bounds_margin: float = 5.0  # m beyond the world's extent (and above its obstacles) ends the episode
    max_time: float = 30.0  # s, then timeout
    auto_reset: bool = False
    # s from the observation until its plan takes over (onboard compute): the old plan is tracked until
    # the first control tick at or after it. Less than replan_dt.
    latency_s: float = 0.0

    def __post_init__(self):
        for name in ("replan_dt", "horizon_s", "drone_radius", "goal_radius", "max_time"):
            if not getattr(self, name) > 0:
                raise ValueError(f"EnvConfig.{name}={getattr(self, name)!r} must be > 0")
        lo, hi = self.speed_range
        if not 0 < lo <= hi:
            raise ValueError(f"EnvConfig.speed_range={self.speed_range!r} must satisfy 0 < lo <= hi")
        ticks = self.replan_dt / self.control.ctrl_dt
        if abs(ticks - round(ticks)) > 1e-6 or self.replan_dt > self.horizon_s:
            raise ValueError(
                f"EnvConfig.replan_dt={self.replan_dt!r} must be a multiple of ctrl_dt "
                f"({self.control.ctrl_dt}) and at most the horizon ({self.horizon_s})"
            )

        if not 0 <= self.latency_s < self.replan_dt:
            raise ValueError(
                f"EnvConfig.latency_s={self.latency_s!r} must be in [0, replan_dt={self.replan_dt})"
            )

    @property
    def ticks(self) -> int:
        return round(self.replan_dt / self.control.ctrl_dt)

    @property
    def latency_ticks(self) -> int:
        """Control ticks still following the previous plan: latency_s rounded up to whole ticks."""
        return min(math.ceil(self.latency_s / self.control.ctrl_dt - 1e-9), self.ticks - 1)


class Obs(NamedTuple):
    depth_HxW: jnp.ndarray
    state_goal_25: jnp.ndarray
    speed_cmd: jnp.ndarray
    prev_ctrl_8x3: jnp.ndarray  # previous plan in the current ego frame, zeros if absent
    prev_valid: jnp.ndarray


class Status(NamedTuple):
    collision: jnp.ndarray
    success: jnp.ndarray
    timeout: jnp.ndarray
    done: jnp.ndarray
    out_of_bounds: jnp.ndarray  # left the world (a failure that is not a collision)
    ground_hit: jnp.ndarray  # the collision was the ground plane (below drone_radius), not an obstacle


class Metrics(NamedTuple):
    time: jnp.ndarray  # s since reset
    path_length: jnp.ndarray  # m flown
    progress: jnp.ndarray  # 1 - distance to goal / start-goal distance
    min_clearance: jnp.ndarray  # m, closest approach to a trunk surface or box
    max_speed: jnp.ndarray  # m/s
    jerk_sq: jnp.ndarray  # integral of |reference jerk|^2 dt, m^2/s^5


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=[
        "data", "world", "key", "speed_cmd", "speed_range", "plan_8x3", "plan_valid", "obs", "status",
        "metrics", "episode",
    ],
    meta_fields=["cfg"],
)  # fmt: skip
@dataclasses.dataclass(frozen=True)
class State:
    data: mjx.Data
    world: forest.World
    key: jnp.ndarray
    speed_cmd: jnp.ndarray
    # (lo, hi) m/s this slot's episodes draw speed_cmd from (auto-reset's too): data, not config, so
    # states flying different ranges share one compiled program
    speed_range: jnp.ndarray
    plan_8x3: jnp.ndarray  # executing plan, world frame, started at the last step
    plan_valid: jnp.ndarray
    obs: Obs | None  # None only inside step, between physics and rendering
    status: Status
    metrics: Metrics
    episode: jnp.ndarray  # episodes started in this slot (auto-reset counts up)
    cfg: EnvConfig

    @property
    def done(self):
        return self.status.done


@functools.lru_cache(maxsize=8)
def _model(qcfg: quadrotor.QuadConfig) -> mjx.Model:
    # Built eagerly even when first asked for inside a trace, so the cached arrays are concrete.
    with jax.ensure_compile_time_eval():
        return quadrotor.put_model(qcfg)


def _observe(world, data, plan_8x3, plan_valid, speed_cmd, cfg: EnvConfig) -> Obs:
    qs = quadrotor.read_state(data)
    t = cfg.replan_dt  # the executing plan started one step ago
    a0 = jnp.where(plan_valid, bz.acceleration(plan_8x3, t, cfg.horizon_s), 0.0)
    j0 = jnp.where(plan_valid, bz.jerk(plan_8x3, t, cfg.horizon_s), 0.0)
    s = sv.build(qs.pos_x3, qs.vel_x3, a0, j0, qs.quat_x4, world.goal_x3)
    yaw = sv.yaw_of_quat(qs.quat_x4)
    prev = jnp.where(plan_valid, sv.world_to_ego_points(plan_8x3, qs.pos_x3, yaw), 0.0)
    img = depth.render_body(world, qs.pos_x3, qs.quat_x4, cfg.camera)
    return Obs(img, s, speed_cmd, prev, plan_valid)


def _zero_status():
    f = jnp.array(False)
    return Status(f, f, f, f, f, f)


def _zero_metrics(clear):
    z = jnp.float32(0.0)
    return Metrics(z, z, z, jnp.asarray(clear, jnp.float32), z, z)


def _with_obs(state: State) -> State:
    obs = _observe(state.world, state.data, state.plan_8x3, state.plan_valid, state.speed_cmd, state.cfg)
    return dataclasses.replace(state, obs=obs)


# Jitted: one program per config and shapes, which the persistent compilation cache can share; run op
# by op, a reset dispatches and compiles each of its hundreds of operations on its own, several times
# slower.
@functools.partial(jax.jit, static_argnames="cfg")
def reset(key, cfg: EnvConfig, episode=0, world: forest.World | None = None, speed_range=None) -> State:
    """A new world (or the given one) and a hovering vehicle at its start, heading to the goal, at a
    commanded speed drawn from `speed_range` ((lo, hi) m/s; None: cfg.speed_range)."""
    if speed_range is None:
        speed_range = cfg.speed_range
    return _with_obs(_start(key, cfg, episode, world, jnp.asarray(speed_range, jnp.float32)))


def _start(key, cfg: EnvConfig, episode, world, speed_range) -> State:
    """`reset` without the observation (obs=None), so auto-reset renders once per step."""
    k_world, k_speed, k_next = jax.random.split(key, 3)
    world = forest.generate(k_world, cfg.world) if world is None else world
    to_goal = world.goal_x3 - world.start_x3
    quat = sv.yaw_quat(jnp.arctan2(to_goal[1], to_goal[0]))
    data = quadrotor.init_data(_model(cfg.quad), world.start_x3, quat)
    speed = jax.random.uniform(k_speed, (), minval=speed_range[0], maxval=speed_range[1])
    plan = jnp.broadcast_to(world.start_x3, (bz.NUM_POINTS, 3))
    valid = jnp.array(False)
    metrics = _zero_metrics(forest.clearance(world, world.start_x3))
    return State(
        data, world, k_next, speed, speed_range, plan, valid, None, _zero_status(), metrics,
        jnp.asarray(episode, jnp.int32), cfg,
    )  # fmt: skip


def _advance(state: State, ctrl_8x3) -> State:
    """Control, physics, flags and metrics of one step; obs is left None for `_with_obs`."""
    cfg, world = state.cfg, state.world
    qs = quadrotor.read_state(state.data)
    yaw0 = sv.yaw_of_quat(qs.quat_x4)
    plan = sv.ego_to_world_points(jnp.asarray(ctrl_8x3, jnp.float32), qs.pos_x3, yaw0)
    lag, dt = cfg.latency_ticks, cfg.control.ctrl_dt
    tick_t = jnp.arange(cfg.ticks) * dt  # time since the observation, at each control tick
    data, jerk_Tx3 = state.data, bz.jerk(plan, tick_t[lag:], cfg.horizon_s)
    if lag:  # the previous plan (one replan_dt into it; hovering before the first) until then
        old = jnp.where(state.plan_valid, state.plan_8x3, jnp.broadcast_to(qs.pos_x3, state.plan_8x3.shape))
        data, old_trace = controller.track(
            _model(cfg.quad), data, old, cfg.replan_dt, yaw0, lag, cfg.quad, cfg.control
        )
        old_jerk = jnp.where(state.plan_valid, bz.jerk(old, cfg.replan_dt + tick_t[:lag], cfg.horizon_s), 0.0)
        jerk_Tx3 = jnp.concatenate([old_jerk, jerk_Tx3])
    data, trace = controller.track(
        _model(cfg.quad), data, plan, lag * dt, yaw0, cfg.ticks - lag, cfg.quad, cfg.control
    )
    if lag:
        trace = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), old_trace, trace)
    pos_Tx3 = trace.pos_Tx3
    clear_T = jax.vmap(lambda p: forest.clearance(world, p))(pos_Tx3)
    low_T = pos_Tx3[:, 2] < cfg.drone_radius
    hit_T = (clear_T < cfg.drone_radius) | low_T
    hit_so_far_T = jnp.cumsum(hit_T) > 0
    # The first hit of this step decides what was hit; an obstacle touched at that tick counts as one.
    first = jnp.argmax(hit_T)
    ground_hit = state.status.ground_hit | (
        ~state.status.collision & hit_T[first] & low_T[first] & (clear_T[first] >= cfg.drone_radius)
    )
    at_goal_T = jnp.linalg.norm(pos_Tx3 - world.goal_x3, axis=-1) < cfg.goal_radius
    collision = state.status.collision | hit_so_far_T[-1]
    success = state.status.success | jnp.any(at_goal_T & ~hit_so_far_T)
    m = state.metrics
    t = m.time + cfg.replan_dt
    w, mb = cfg.world, cfg.bounds_margin
    p = pos_Tx3[-1]
    outside = (p[0] < -mb) | (p[0] > w.length + mb) | (jnp.abs(p[1]) > 0.5 * w.width + mb)
    outside = outside | (p[2] > max(w.tree_height, w.box_height) + mb)
    out_of_bounds = state.status.out_of_bounds | (outside & ~collision & ~success)
    timeout = (t >= cfg.max_time - 1e-6) & ~collision & ~success & ~out_of_bounds
    steps_Tx3 = jnp.diff(jnp.concatenate([qs.pos_x3[None], pos_Tx3]), axis=0)
    span = jnp.linalg.norm(world.goal_x3 - world.start_x3)
    metrics = Metrics(
        t,
        m.path_length + jnp.sum(jnp.linalg.norm(steps_Tx3, axis=-1)),
        1.0 - jnp.linalg.norm(world.goal_x3 - pos_Tx3[-1]) / span,
        jnp.minimum(m.min_clearance, jnp.min(clear_T)),
        jnp.maximum(m.max_speed, jnp.max(trace.speed_T)),
        m.jerk_sq + jnp.sum(jerk_Tx3**2) * cfg.control.ctrl_dt,
    )
    done = collision | success | timeout | out_of_bounds
    status = Status(collision, success, timeout, done, out_of_bounds, ground_hit)
    return dataclasses.replace(
        state,
        data=data,
        plan_8x3=plan,
        plan_valid=jnp.array(True),
        obs=None,
        status=status,
        metrics=metrics,
    )


def _select(pred, a, b):
    return jax.tree.map(lambda x, y: jnp.where(pred, x, y), a, b)


def step(state: State, ctrl_8x3) -> State:
    """Advance one replanning interval following ``ctrl_8x3`` (ego frame of ``state.obs``)."""
    cfg = state.cfg
    if cfg.auto_reset:  # the step after an episode's end starts the new episode's bookkeeping
        fresh_metrics = _zero_metrics(forest.clearance(state.world, state.world.start_x3))
        state = dataclasses.replace(
            state,
            status=_select(state.status.done, _zero_status(), state.status),
            metrics=_select(state.status.done, fresh_metrics, state.metrics),
        )
        nxt = _advance(state, ctrl_8x3)
        k_reset, k_keep = jax.random.split(state.key)
        fresh = _start(k_reset, cfg, state.episode + 1, None, state.speed_range)
        fresh = dataclasses.replace(fresh, status=nxt.status, metrics=nxt.metrics)
        nxt = dataclasses.replace(nxt, key=k_keep)
        return _with_obs(_select(nxt.status.done, fresh, nxt))
    return _select(state.status.done, state, _with_obs(_advance(state, ctrl_8x3)))


def plan_future(state: State, ctrl_8x3, n_frames: int, stride: int):
    """What the camera sees while the vehicle flies ``ctrl_8x3`` (ego frame of ``state.obs``) open
    loop, with no replanning, from ``state``: the depth after every ``stride`` replan intervals,
    ``n_frames`` frames -> (depth_FxHxW, pos_Fx3, quat_Fx4). The controller tracks the plan at 100 Hz as in
    `step`, from plan time 0 on; the state itself is not changed (a branch of the simulation).
    Collisions are not checked: the frames are those of the plan, wherever it goes."""
    cfg = state.cfg
    qs = quadrotor.read_state(state.data)
    yaw0 = sv.yaw_of_quat(qs.quat_x4)
    plan = sv.ego_to_world_points(jnp.asarray(ctrl_8x3, jnp.float32), qs.pos_x3, yaw0)
    if n_frames * stride * cfg.replan_dt > cfg.horizon_s + 1e-6:
        raise ValueError(f"{n_frames} frames {stride} steps apart run past the plan's {cfg.horizon_s} s")

    def frame(data, j):
        t0 = j * stride * cfg.replan_dt
        data, _ = controller.track(_model(cfg.quad), data, plan, t0, yaw0, stride * cfg.ticks, cfg.quad,
                                   cfg.control)  # fmt: skip
        q = quadrotor.read_state(data)
        return data, (depth.render_body(state.world, q.pos_x3, q.quat_x4, cfg.camera), q.pos_x3, q.quat_x4)

    _, out = jax.lax.scan(frame, state.data, jnp.arange(n_frames))
    return out


@functools.partial(jax.jit, static_argnums=1)
def reset_batch(keys_B, cfg: EnvConfig, speed_range=None) -> State:
    """Batched reset: one world per key (`reset`'s speed range for all)."""
    return jax.vmap(lambda k: reset(k, cfg, speed_range=speed_range))(keys_B)


@jax.jit
def step_batch(state_B: State, ctrl_Bx8x3) -> State:
    """`step` over worlds. Closed loops and data chunks call this inside their own programs: being a
    jit, it is traced once per config and batch shape instead of in every program, and XLA inlines it,
    so the compiled program is the same."""
    return jax.vmap(step)(state_B, ctrl_Bx8x3)
