"""Map-based trajectory optimization in the style of EGO-Planner (Zhou et al. 2021), re-implemented.

Sees only the depth image, the state-goal vector, the commanded speed and odometry (the vehicle pose,
read from the simulator state as a VIO would report it); never the world.

Map: a robot-centric 2-D occupancy grid of the flight band (``cells`` x ``cells`` of ``cell`` metres,
world-axis aligned). Every replan it is re-centred on the drone by a whole-cell shift (so re-expressing
it loses nothing), and the current depth frame is fused: each valid pixel is back-projected with the
odometry pose, returns inside the altitude band (ground and canopy excluded; within ``band_about_drone``
of the drone's altitude) add ``l_hit`` log-odds to their cell, clamped to [0, l_max]. A cell is
occupied above ``l_occ``. No free-space carving: the scene is static and the pose exact, so hits never
need retracting.

Distance field: exact Euclidean distance transform of the grid, separable (columns, then rows), each
pass the lower envelope of parabolas evaluated by brute force, O(N^3) per pass: cheap for N = 100
and branch-free, so it jits and vmaps. Signed: positive outside obstacles, negative inside.

Optimization: the five free control points b3..b7 (ego frame) minimise smoothness (jerk) + collision
(hinge on the bilinearly interpolated signed distance) + feasibility (speed and acceleration limits)
+ goal (end point near the goal-directed local target, speed tracking) + altitude bounds, by Adam on
`jax.grad`. Several starts run in parallel: the straight goal-directed min-jerk guess, guesses fanned
a few degrees off it (a stand-in for EGO's collision-free guide paths), and the previous plan shifted
by one replan interval (EGO's warm start); the lowest final cost wins.

Shape legend: B worlds, N grid side, ``logodds_NxN`` indexed [x, y], P points, K starts, I iterations,
M samples, ``free_5x3`` b3..b7, ``ctrl_8x3`` ego-frame control points, H x W image.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs import camera, closed_loop, quadrotor
from envs import expert as expertlib
from fpjax import bernstein as bz
from fpjax import statevec as sv
from fpjax.base import geometry as geo

BIG = 1.0e8  # squared cells: "no obstacle" in the distance transform


@dataclasses.dataclass(frozen=True)
class EgoConfig:
    horizon_s: float = bz.HORIZON_S
    replan_dt: float = 0.1  # s, to shift the previous plan for the warm start
    cells: int = 100  # grid side: +-10 m around the drone
    cell: float = 0.2  # m
    band: tuple[float, float] = (0.3, 3.5)  # world z of returns that mark their column
    # ... and within this far of the drone's own altitude (0: the band alone). A column map cannot
    # tell a rock, a bush top or a mound's cap below the flight path from a trunk across it: without
    # this it blocks them all (rich forests); in plain forests every trunk spans the band either way.
    band_about_drone: float = 1.0
    l_hit: float = 0.85
    l_occ: float = 0.5
    l_max: float = 3.5
    n_fan: int = 5  # goal-directed starts: the straight guess and fanned ones
    fan_deg: float = 40.0  # widest start bearing off the goal
    iters: int = 40
    lr: float = 0.08  # m per Adam step
    n_samples: int = 24
    drone_radius: float = 0.2  # m
    margin: float = 0.4  # m of clearance asked for beyond the radius
    z_min: float = 0.6  # m, world altitude bounds
    z_max: float = 3.3
    v_max_factor: float = 1.25
    a_max: float = 14.0  # m/s^2
    brake_acc: float = 4.0  # m/s^2
    w_smooth: float = 0.02
    w_collision: float = 30.0
    w_feasible: float = 1.0
    w_goal: float = 3.0
    w_speed: float = 1.0
    w_altitude: float = 10.0
    w_infeasible: float = 100.0  # added after optimization when the distance field is hit

    def __post_init__(self):
        for name in ("horizon_s", "cell", "lr", "drone_radius", "a_max", "brake_acc"):
            if not getattr(self, name) > 0:
                raise ValueError(f"EgoConfig.{name}={getattr(self, name)!r} must be > 0")
        if self.cells < 4 or self.n_fan < 1 or self.iters < 1 or self.n_samples < 2:
            raise ValueError(f"EgoConfig: cells, n_fan, iters or n_samples too small in {self!r}")


class Map(NamedTuple):
    logodds_NxN: jnp.ndarray  # [ix, iy]; cell (ix, iy) spans world [(origin + i) cell, (origin + i + 1) cell)
    origin_x2: jnp.ndarray  # int32, world cell index of grid cell (0, 0)


def _origin(pos_x3, cfg: EgoConfig):
    return (jnp.floor(pos_x3[:2] / cfg.cell) - cfg.cells // 2).astype(jnp.int32)


def empty_map(pos_x3, cfg: EgoConfig) -> Map:
    return Map(jnp.zeros((cfg.cells, cfg.cells), jnp.float32), _origin(pos_x3, cfg))


def recenter(m: Map, pos_x3, cfg: EgoConfig) -> Map:
    """Shift the grid by whole cells so the drone sits at its centre; cells shifted in are unknown (0)."""
    new = _origin(pos_x3, cfg)
    d = new - m.origin_x2
    ix, iy = jnp.arange(cfg.cells) + d[0], jnp.arange(cfg.cells) + d[1]
    ok = ((ix >= 0) & (ix < cfg.cells))[:, None] & ((iy >= 0) & (iy < cfg.cells))[None]
    moved = m.logodds_NxN[jnp.clip(ix, 0, cfg.cells - 1)][:, jnp.clip(iy, 0, cfg.cells - 1)]
    return Map(jnp.where(ok, moved, 0.0), new)


def depth_points(depth_HxW, pos_x3, quat_x4, cam: camera.CameraConfig):
    """World points of every pixel, (H*W, 3), and their validity (a return), (H*W,)."""
    cam_pos, cam_R = camera.camera_pose(pos_x3, quat_x4, cam)
    d = depth_HxW.reshape(-1)
    pts = cam_pos + jnp.matmul(
        d[:, None] * jnp.asarray(camera.pixel_dirs(cam)).reshape(-1, 3), cam_R.T, precision=bz.HIGHEST
    )
    return pts, d > 0


def fuse(m: Map, depth_HxW, pos_x3, quat_x4, cam: camera.CameraConfig, cfg: EgoConfig) -> Map:
    """Re-centre on the drone, then add one frame's returns in the altitude band."""
    m = recenter(m, pos_x3, cfg)
    pts, valid = depth_points(depth_HxW, pos_x3, quat_x4, cam)
    idx = jnp.floor(pts[:, :2] / cfg.cell).astype(jnp.int32) - m.origin_x2
    lo, hi = cfg.band
    if cfg.band_about_drone > 0:
        lo = jnp.maximum(lo, pos_x3[2] - cfg.band_about_drone)
        hi = jnp.minimum(hi, pos_x3[2] + cfg.band_about_drone)
    keep = valid & (pts[:, 2] >= lo) & (pts[:, 2] <= hi) & jnp.all((idx >= 0) & (idx < cfg.cells), -1)
    flat = jnp.where(keep, idx[:, 0] * cfg.cells + idx[:, 1], cfg.cells * cfg.cells)  # out of range: dropped
    # A cell counts once per frame however many pixels land in it, so log-odds measure frames, not area.
    hit = jnp.zeros(cfg.cells * cfg.cells, jnp.float32).at[flat].max(1.0, mode="drop")
    lo_new = jnp.clip(m.logodds_NxN + cfg.l_hit * hit.reshape(cfg.cells, cfg.cells), 0.0, cfg.l_max)
    return Map(lo_new, m.origin_x2)


def occupied(m: Map, cfg: EgoConfig):
    return m.logodds_NxN > cfg.l_occ


def _edt_sq(seed_NxN):
    """Squared distance (cells) from every cell to the nearest True cell; >= BIG if there is none."""
    n = seed_NxN.shape[0]
    k = jnp.arange(n, dtype=jnp.float32)
    sq_NxN = (k[:, None] - k[None]) ** 2
    f = jnp.where(seed_NxN, 0.0, BIG)
    g = jnp.min(sq_NxN[:, :, None] + f[None], axis=1)  # along x: g[i, j] = min_k (i - k)^2 + f[k, j]
    return jnp.min(g[:, None, :] + sq_NxN[None], axis=2)  # along y: min_k g[i, k] + (j - k)^2


def distance_field(occ_NxN, cfg: EgoConfig):
    """Signed distance between cell centres in metres: to the nearest occupied cell outside obstacles,
    minus the distance to the nearest free cell inside; capped at the grid size."""
    cap = float(cfg.cells)
    out = jnp.sqrt(jnp.minimum(_edt_sq(occ_NxN), cap * cap))
    inside = jnp.sqrt(jnp.minimum(_edt_sq(~occ_NxN), cap * cap))
    return (out - inside) * cfg.cell


def sample_field(field_NxN, origin_x2, xy_Px2, cfg: EgoConfig):
    """Bilinear interpolation of the field at world points, (P,); outside the grid: the cap (free)."""
    g = xy_Px2 / cfg.cell - origin_x2 - 0.5  # continuous index, cell centres at integers
    g0 = jnp.floor(g)
    w = g - g0
    i0 = g0.astype(jnp.int32)
    n = cfg.cells

    def at(di, dj):
        i, j = i0[:, 0] + di, i0[:, 1] + dj
        ok = (i >= 0) & (i < n) & (j >= 0) & (j < n)
        return jnp.where(ok, field_NxN[jnp.clip(i, 0, n - 1), jnp.clip(j, 0, n - 1)], n * cfg.cell)

    wx, wy = w[:, 0], w[:, 1]
    return (1 - wx) * ((1 - wy) * at(0, 0) + wy * at(0, 1)) + wx * ((1 - wy) * at(1, 0) + wy * at(1, 1))


def _shifted_prev(prev_8x3, v0_x3, a0_x3, cfg: EgoConfig):
    """The previous plan advanced by one replan interval (extrapolated at its end velocity), refit."""
    T = cfg.horizon_s
    t_N = jnp.linspace(T / 8, T, 8)
    t_prev = t_N + cfg.replan_dt
    inside = jnp.minimum(t_prev, T)
    path = bz.position(prev_8x3, inside, T) + (t_prev - inside)[:, None] * bz.velocity(prev_8x3, T, T)
    return bz.fit_free_points(t_N, path, jnp.zeros(3), v0_x3, a0_x3, T)


def cost(free_5x3, ctx, cfg: EgoConfig):
    """(smooth cost, min clearance over the samples) of one trajectory; ctx = (field, origin, pos, yaw,
    v0, a0, goal_ego, speed)."""
    field, origin, pos, yaw, v0, a0, goal, speed = ctx
    T = cfg.horizon_s
    ctrl = bz.full_points(jnp.zeros(3), v0, a0, free_5x3, T)
    t_M = jnp.linspace(T / cfg.n_samples, T, cfg.n_samples)
    p = bz.position(ctrl, t_M, T)
    v = bz.velocity(ctrl, t_M, T)
    a = bz.acceleration(ctrl, t_M, T)
    j = bz.jerk(ctrl, t_M, T)
    pw = sv.ego_to_world_points(p, pos, yaw)
    clear = sample_field(field, origin, pw[:, :2], cfg)
    safe = cfg.drone_radius + cfg.margin + 0.5 * cfg.cell  # half a cell: obstacles anywhere in their cell
    c_col = jnp.mean(jnp.maximum(safe - clear, 0.0) ** 2) / cfg.margin**2
    vn, an = expertlib.safe_norm(v), expertlib.safe_norm(a)
    c_feas = jnp.mean(
        jnp.maximum(vn - cfg.v_max_factor * speed, 0.0) ** 2 + jnp.maximum(an - cfg.a_max, 0.0) ** 2
    )
    c_smooth = jnp.mean(jnp.sum(j**2, -1)) * (T**2 / speed) ** 2
    dist = jnp.linalg.norm(goal)
    target = goal * jnp.minimum(speed * T / jnp.maximum(dist, 1e-6), 1.0)
    c_goal = jnp.sum((p[-1] - target) ** 2) / (speed * T) ** 2
    v_des = jnp.minimum(speed, expertlib.safe_sqrt(2.0 * cfg.brake_acc * expertlib.safe_norm(goal - p)))
    c_speed = jnp.mean((vn - v_des) ** 2) / speed**2
    z = pw[:, 2]
    c_alt = jnp.mean(jnp.maximum(cfg.z_min - z, 0.0) ** 2 + jnp.maximum(z - cfg.z_max, 0.0) ** 2)
    total = (
        cfg.w_collision * c_col + cfg.w_feasible * c_feas + cfg.w_smooth * c_smooth
        + cfg.w_goal * c_goal + cfg.w_speed * c_speed + cfg.w_altitude * c_alt
    )  # fmt: skip
    return total, jnp.min(clear)


def optimize(free_Kx5x3, ctx, cfg: EgoConfig):
    """Adam on every start in parallel, then the best start -> (free_5x3, cost incl. hard penalty)."""
    grad = jax.vmap(jax.grad(lambda f: cost(f, ctx, cfg)[0]))
    b1, b2, eps = 0.9, 0.999, 1e-8

    def step(carry, i):
        x, m, v = carry
        g = grad(x)
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        t = i + 1.0
        x = x - cfg.lr * (m / (1 - b1**t)) / (jnp.sqrt(v / (1 - b2**t)) + eps)
        return (x, m, v), None

    z = jnp.zeros_like(free_Kx5x3)
    (x, _, _), _ = jax.lax.scan(step, (free_Kx5x3, z, z), jnp.arange(cfg.iters, dtype=jnp.float32))
    total, clear = jax.vmap(lambda f: cost(f, ctx, cfg))(x)
    total = total + cfg.w_infeasible * (clear < cfg.drone_radius + 0.5 * cfg.cell)
    # A start whose descent went non-finite never wins (argmin would pick a NaN); if every start did,
    # fly the first one unoptimized, which is finite whenever the inputs are.
    ok = jnp.isfinite(total) & jnp.all(jnp.isfinite(x), axis=(1, 2))
    best = jnp.argmin(jnp.where(ok, total, jnp.inf))
    return jnp.where(ok[best], x[best], free_Kx5x3[0]), jnp.where(ok[best], total[best], jnp.inf)


def plan_one(m: Map, obs, pos_x3, quat_x4, cam: camera.CameraConfig, cfg: EgoConfig):
    """Fuse this frame, then optimize -> (map, ctrl_8x3 ego frame)."""
    m = fuse(m, obs.depth_HxW, pos_x3, quat_x4, cam, cfg)
    field = distance_field(occupied(m, cfg), cfg)
    s = obs.state_goal_25
    v0, a0, goal = s[geo.V0], s[geo.A0], s[geo.PG]
    speed = jnp.maximum(jnp.asarray(obs.speed_cmd, jnp.float32), 0.5)
    fan = expertlib.ExpertConfig(
        horizon_s=cfg.horizon_s, n_yaw=cfg.n_fan, max_yaw_deg=cfg.fan_deg if cfg.n_fan > 1 else 0.0,
        dz=(0.0,), speed_fracs=(1.0,), z_min=-1.0e3, z_max=1.0e3,
    )  # fmt: skip
    starts = expertlib.candidates(jnp.zeros(3), v0, a0, goal, speed, fan)[:, 3:]
    warm = jnp.where(obs.prev_valid, _shifted_prev(obs.prev_ctrl_8x3, v0, a0, cfg), starts[cfg.n_fan // 2])
    starts = jnp.concatenate([starts, warm[None]], 0)
    ctx = (field, m.origin_x2, pos_x3, sv.yaw_of_quat(quat_x4), v0, a0, goal, speed)
    free, _ = optimize(starts, ctx, cfg)
    return m, bz.full_points(jnp.zeros(3), v0, a0, free, cfg.horizon_s)


def planner(cfg: EgoConfig = EgoConfig()) -> closed_loop.Planner:
    """Batched planner; memory is the fused map (`Map` with a leading B)."""

    def odometry(state):
        qs = jax.vmap(quadrotor.read_state)(state.data)
        return qs.pos_x3, qs.quat_x4

    def init(state):
        return jax.vmap(lambda p: empty_map(p, cfg))(odometry(state)[0])

    def plan(memory, state, key):
        del key  # deterministic
        pos, quat = odometry(state)

        def one(m, o, p, q):
            return plan_one(m, o, p, q, state.cfg.camera, cfg)

        return jax.vmap(one)(memory, state.obs, pos, quat)

    return closed_loop.Planner(init, plan)
