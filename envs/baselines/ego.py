"""Map-based trajectory optimization in the style of EGO-Planner (Zhou et al. 2021), re-implemented.

Sees only the depth image, the state-goal vector, the commanded speed and odometry (the vehicle pose,
read from the simulator state as a VIO would report it); never the world.

Map: a robot-centric 3-D occupancy grid, as EGO-Planner's: ``cells`` x ``cells`` columns of ``cell``
metres (world-axis aligned) by ``layers`` slabs of ``layer_h`` metres from world z = ``z0``. Every
replan it is re-centred on the drone by a whole-cell horizontal shift (so re-expressing it loses
nothing), and the current depth frame is fused: each valid pixel is back-projected with the odometry
pose, and a return inside the grid adds ``l_hit`` log-odds to its voxel, clamped to [0, l_max]. A voxel
is occupied above ``l_occ``. The flat ground lies below z0 and is not mapped (the altitude bounds keep
the drone off it); mounds, rocks, bushes and branches are voxels like trunks, so the planner may pass
over or under what a column map would block. No free-space carving: the scene is static and the pose
exact, so hits never need retracting.

Distance field: the Euclidean distance transform of the voxel grid in metres (anisotropic voxels),
separable (x, y, then z), each pass a min-plus over offsets, truncated at ``trunc_m``: exact wherever
the true distance is within it, which covers every distance the collision cost reads. Signed:
positive outside obstacles, negative inside; it jits and vmaps.

Optimization: the five free control points b3..b7 (ego frame) minimise smoothness (jerk) + collision
(hinge on the trilinearly interpolated signed distance) + feasibility (speed and acceleration limits)
+ goal + altitude bounds, by Adam on `jax.grad`. The goal term asks the end point to progress one
horizon at the commanded speed along a guide field, the path distance to the goal over the fused map
(``envs.baselines.ego_guide``, standing in for EGO-Planner's A* guide paths), and toward the goal's
altitude; the speed term tracks the commanded speed. Several starts run in parallel: the straight
goal-directed min-jerk guess, guesses fanned a few degrees off it and up or down, the guide path
traced downhill from the drone, and the previous plan shifted by one replan interval (EGO's warm
start); the lowest final cost wins. With ``guide=None`` the goal term is the straight-line distance
to a local target toward the goal, and no guide start runs.

Shape legend: B worlds, N grid side, L layers, ``logodds_NxNxL`` indexed [x, y, z], P points, K starts,
I iterations, M samples, ``free_5x3`` b3..b7, ``ctrl_8x3`` ego-frame control points, H x W image.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs import camera, closed_loop, quadrotor
from envs import expert as expertlib
from envs.baselines import ego_guide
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
    layers: int = 14  # voxel slabs from z0: 0.1 to 3.6 m
    layer_h: float = 0.25  # m
    z0: float = 0.1  # m, world z of the lowest slab's bottom: the flat ground stays unmapped
    # m, the distance field's truncation: exact below it, and the collision hinge reads only distances
    # under drone_radius + margin + half a voxel (0.725 m), whose neighbours (1-Lipschitz) are < 1 m
    trunc_m: float = 1.0
    l_hit: float = 0.85
    l_occ: float = 0.5
    l_max: float = 3.5
    n_fan: int = 5  # goal-directed starts: the straight guess and fanned ones
    fan_deg: float = 40.0  # widest start bearing off the goal
    fan_dz: tuple[float, ...] = (-0.6, 0.0, 0.6)  # m, each bearing's end point also this far up or down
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
    guide: ego_guide.GuideConfig | None = ego_guide.GuideConfig()  # None: straight-line goal term

    def __post_init__(self):
        for name in ("horizon_s", "cell", "layer_h", "trunc_m", "lr", "drone_radius", "a_max", "brake_acc"):
            if not getattr(self, name) > 0:
                raise ValueError(f"EgoConfig.{name}={getattr(self, name)!r} must be > 0")
        if self.cells < 4 or self.layers < 2 or self.n_fan < 1 or self.iters < 1 or self.n_samples < 2:
            raise ValueError(f"EgoConfig: cells, layers, n_fan, iters or n_samples too small in {self!r}")

    @property
    def half_voxel(self) -> float:
        """m an obstacle may lie from its voxel's centre along the coarser axis."""
        return 0.5 * max(self.cell, self.layer_h)

    @property
    def clearance(self) -> float:
        """m of distance field under which the collision cost is active."""
        return self.drone_radius + self.margin + self.half_voxel  # an obstacle lies anywhere in its voxel


class Context(NamedTuple):
    """What one replan's cost reads; ego frame unless named world."""

    field_NxNxL: jnp.ndarray
    origin_x2: jnp.ndarray  # the map's (Map.origin_x2)
    pos_x3: jnp.ndarray  # world
    yaw: jnp.ndarray
    v0_x3: jnp.ndarray
    a0_x3: jnp.ndarray
    goal_x3: jnp.ndarray
    speed: jnp.ndarray
    guide: ego_guide.Guide | None = None  # world frame; None: the straight-line goal term
    guide_here: jnp.ndarray | None = None  # the guide field at the drone, m (constant over a replan)


class Map(NamedTuple):
    # [ix, iy, iz]; voxel (ix, iy, iz) spans world x in [(origin + ix) cell, (origin + ix + 1) cell), y
    # likewise, z in [z0 + iz layer_h, z0 + (iz + 1) layer_h)
    logodds_NxNxL: jnp.ndarray
    origin_x2: jnp.ndarray  # int32, world cell index of column (0, 0)


def _origin(pos_x3, cfg: EgoConfig):
    return (jnp.floor(pos_x3[:2] / cfg.cell) - cfg.cells // 2).astype(jnp.int32)


def empty_map(pos_x3, cfg: EgoConfig) -> Map:
    return Map(jnp.zeros((cfg.cells, cfg.cells, cfg.layers), jnp.float32), _origin(pos_x3, cfg))


def recenter(m: Map, pos_x3, cfg: EgoConfig) -> Map:
    """Shift the grid by whole cells so the drone sits at its centre; cells shifted in are unknown (0)."""
    new = _origin(pos_x3, cfg)
    d = new - m.origin_x2
    ix, iy = jnp.arange(cfg.cells) + d[0], jnp.arange(cfg.cells) + d[1]
    ok = ((ix >= 0) & (ix < cfg.cells))[:, None] & ((iy >= 0) & (iy < cfg.cells))[None]
    moved = m.logodds_NxNxL[jnp.clip(ix, 0, cfg.cells - 1)][:, jnp.clip(iy, 0, cfg.cells - 1)]
    return Map(jnp.where(ok[..., None], moved, 0.0), new)


def depth_points(depth_HxW, pos_x3, quat_x4, cam: camera.CameraConfig):
    """World points of every pixel, (H*W, 3), and their validity (a return), (H*W,)."""
    cam_pos, cam_R = camera.camera_pose(pos_x3, quat_x4, cam)
    d = depth_HxW.reshape(-1)
    pts = cam_pos + jnp.matmul(
        d[:, None] * jnp.asarray(camera.pixel_dirs(cam)).reshape(-1, 3), cam_R.T, precision=bz.HIGHEST
    )
    return pts, d > 0


def voxel_index(pts_Px3, origin_x2, cfg: EgoConfig):
    """Grid index (ix, iy, iz) of world points, (P, 3) int32 (out of the grid where outside it)."""
    ixy = jnp.floor(pts_Px3[:, :2] / cfg.cell).astype(jnp.int32) - origin_x2
    iz = jnp.floor((pts_Px3[:, 2:] - cfg.z0) / cfg.layer_h).astype(jnp.int32)
    return jnp.concatenate([ixy, iz], -1)


def fuse(m: Map, depth_HxW, pos_x3, quat_x4, cam: camera.CameraConfig, cfg: EgoConfig) -> Map:
    """Re-centre on the drone, then add one frame's returns inside the grid."""
    m = recenter(m, pos_x3, cfg)
    pts, valid = depth_points(depth_HxW, pos_x3, quat_x4, cam)
    idx = voxel_index(pts, m.origin_x2, cfg)
    dims = jnp.array([cfg.cells, cfg.cells, cfg.layers])
    keep = valid & jnp.all((idx >= 0) & (idx < dims), -1)
    n_vox = cfg.cells * cfg.cells * cfg.layers
    flat = jnp.where(keep, (idx[:, 0] * cfg.cells + idx[:, 1]) * cfg.layers + idx[:, 2], n_vox)  # dropped
    # A voxel counts once per frame however many pixels land in it, so log-odds measure frames, not area.
    hit = jnp.zeros(n_vox, jnp.float32).at[flat].max(1.0, mode="drop")
    lo_new = jnp.clip(m.logodds_NxNxL + cfg.l_hit * hit.reshape(m.logodds_NxNxL.shape), 0.0, cfg.l_max)
    return Map(lo_new, m.origin_x2)


def occupied(m: Map, cfg: EgoConfig):
    return m.logodds_NxNxL > cfg.l_occ


def _min_plus(f, axis: int, step_m: float, reach: int):
    """min over |d| <= reach of f shifted by d along `axis` plus (d step_m)^2; beyond the grid: BIG.

    Static slices of one BIG-padded copy, so that the whole pass is one elementwise fusion."""
    n = f.shape[axis]
    r = min(reach, n - 1)
    pad = [(0, 0)] * f.ndim
    pad[axis] = (r, r)
    padded = jnp.pad(f, pad, constant_values=BIG)
    out = f
    for d in range(-r, r + 1):
        if d:
            shifted = jax.lax.slice_in_dim(padded, r + d, r + d + n, axis=axis)  # f[i + d] at i
            out = jnp.minimum(out, shifted + (d * step_m) ** 2)
    return out


def _edt_sq_m(seed_NxNxL, cfg: EgoConfig):
    """Squared distance (m^2) from every voxel centre to the nearest True one, exact where it is at
    most trunc_m (each axis's offset is then within its reach), >= trunc_m^2 elsewhere (or BIG)."""
    f = jnp.where(seed_NxNxL, 0.0, BIG)
    f = _min_plus(f, 0, cfg.cell, math.ceil(cfg.trunc_m / cfg.cell))
    f = _min_plus(f, 1, cfg.cell, math.ceil(cfg.trunc_m / cfg.cell))
    return _min_plus(f, 2, cfg.layer_h, math.ceil(cfg.trunc_m / cfg.layer_h))


def distance_field(occ_NxNxL, cfg: EgoConfig):
    """Signed distance between voxel centres in metres: to the nearest occupied voxel outside
    obstacles, minus the distance to the nearest free voxel inside; within +-trunc_m."""
    cap = cfg.trunc_m**2
    out = jnp.sqrt(jnp.minimum(_edt_sq_m(occ_NxNxL, cfg), cap))
    inside = jnp.sqrt(jnp.minimum(_edt_sq_m(~occ_NxNxL, cfg), cap))
    return out - inside


def sample_field(field_NxNxL, origin_x2, pts_Px3, cfg: EgoConfig):
    """Trilinear interpolation of the field at world points, (P,). Outside the grid's columns: the
    truncation (free); above or below its slabs: the top or bottom slab's value."""
    gxy = pts_Px3[:, :2] / cfg.cell - origin_x2 - 0.5  # continuous index, voxel centres at integers
    gz = jnp.clip((pts_Px3[:, 2] - cfg.z0) / cfg.layer_h - 0.5, 0.0, cfg.layers - 1.0)
    g = jnp.concatenate([gxy, gz[:, None]], -1)
    g0 = jnp.floor(g)
    w = g - g0
    i0 = g0.astype(jnp.int32)
    n, nz = cfg.cells, cfg.layers

    def at(di, dj, dk):
        i, j, k = i0[:, 0] + di, i0[:, 1] + dj, jnp.minimum(i0[:, 2] + dk, nz - 1)
        ok = (i >= 0) & (i < n) & (j >= 0) & (j < n)
        return jnp.where(ok, field_NxNxL[jnp.clip(i, 0, n - 1), jnp.clip(j, 0, n - 1), k], cfg.trunc_m)

    wx, wy, wz = w[:, 0], w[:, 1], w[:, 2]

    def plane(dk):
        return (1 - wx) * ((1 - wy) * at(0, 0, dk) + wy * at(0, 1, dk)) + wx * (
            (1 - wy) * at(1, 0, dk) + wy * at(1, 1, dk)
        )

    return (1 - wz) * plane(0) + wz * plane(1)


def _shifted_prev(prev_8x3, v0_x3, a0_x3, cfg: EgoConfig):
    """The previous plan advanced by one replan interval (extrapolated at its end velocity), refit."""
    T = cfg.horizon_s
    t_N = jnp.linspace(T / 8, T, 8)
    t_prev = t_N + cfg.replan_dt
    inside = jnp.minimum(t_prev, T)
    path = bz.position(prev_8x3, inside, T) + (t_prev - inside)[:, None] * bz.velocity(prev_8x3, T, T)
    return bz.fit_free_points(t_N, path, jnp.zeros(3), v0_x3, a0_x3, T)


def cost(free_5x3, ctx: Context, cfg: EgoConfig):
    """(smooth cost, min clearance over the samples) of one trajectory."""
    field, origin, pos, yaw = ctx.field_NxNxL, ctx.origin_x2, ctx.pos_x3, ctx.yaw
    v0, a0, goal, speed = ctx.v0_x3, ctx.a0_x3, ctx.goal_x3, ctx.speed
    T = cfg.horizon_s
    ctrl = bz.full_points(jnp.zeros(3), v0, a0, free_5x3, T)
    t_M = jnp.linspace(T / cfg.n_samples, T, cfg.n_samples)
    p = bz.position(ctrl, t_M, T)
    v = bz.velocity(ctrl, t_M, T)
    a = bz.acceleration(ctrl, t_M, T)
    j = bz.jerk(ctrl, t_M, T)
    pw = sv.ego_to_world_points(p, pos, yaw)
    clear = sample_field(field, origin, pw, cfg)
    c_col = jnp.mean(jnp.maximum(cfg.clearance - clear, 0.0) ** 2) / cfg.margin**2
    vn, an = expertlib.safe_norm(v), expertlib.safe_norm(a)
    c_feas = jnp.mean(
        jnp.maximum(vn - cfg.v_max_factor * speed, 0.0) ** 2 + jnp.maximum(an - cfg.a_max, 0.0) ** 2
    )
    c_smooth = jnp.mean(jnp.sum(j**2, -1)) * (T**2 / speed) ** 2
    dist = jnp.linalg.norm(goal)
    target = goal * jnp.minimum(speed * T / jnp.maximum(dist, 1e-6), 1.0)
    if ctx.guide is None:
        c_goal = jnp.sum((p[-1] - target) ** 2) / (speed * T) ** 2
    else:
        # Progress of one horizon at the commanded speed along the guide field (path distance to the
        # goal), so a detour around a blocked gap scores its progress and hovering scores none.
        g_end = ego_guide.value(ctx.guide, pw[-1:, :2])[0]
        want = jnp.maximum(ctx.guide_here - speed * T, 0.0)
        c_goal = ((g_end - want) ** 2 + (p[-1, 2] - target[2]) ** 2) / (speed * T) ** 2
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
    total = total + cfg.w_infeasible * (clear < cfg.drone_radius + cfg.half_voxel)
    # A start whose descent went non-finite never wins (argmin would pick a NaN); if every start did,
    # fly the first one unoptimized, which is finite whenever the inputs are.
    ok = jnp.isfinite(total) & jnp.all(jnp.isfinite(x), axis=(1, 2))
    best = jnp.argmin(jnp.where(ok, total, jnp.inf))
    return jnp.where(ok[best], x[best], free_Kx5x3[0]), jnp.where(ok[best], total[best], jnp.inf)


def _guide(field, m: Map, pos_x3, yaw, v0, a0, goal_x3, speed, straight_5x3, cfg: EgoConfig):
    """The guide field over this map and the start that follows its downhill path at the commanded
    speed (its altitude as the straight start's) -> (Guide, free_5x3)."""
    gcfg = cfg.guide
    blocked = ego_guide.blocked_columns(field, pos_x3[2], cfg.clearance, cfg.z0, cfg.layer_h, gcfg.band_m)
    goal_w = sv.ego_to_world_points(goal_x3[None], pos_x3, yaw)[0]
    guide = ego_guide.build(blocked, m.origin_x2, cfg.cell, goal_w[:2], gcfg)
    pts = ego_guide.path(guide, pos_x3[:2], gcfg)
    T = cfg.horizon_s
    t_N = jnp.linspace(T / 8, T, 8)
    xy = ego_guide.along(pts, speed * t_N, gcfg.path_step_m)
    z = pos_x3[2] + straight_5x3[-1, 2] * t_N / T
    path_ego = sv.world_to_ego_points(jnp.concatenate([xy, z[:, None]], -1), pos_x3, yaw)
    return guide, bz.fit_free_points(t_N, path_ego, jnp.zeros(3), v0, a0, T)


def plan_one(m: Map, obs, pos_x3, quat_x4, cam: camera.CameraConfig, cfg: EgoConfig):
    """Fuse this frame, then optimize -> (map, ctrl_8x3 ego frame)."""
    m = fuse(m, obs.depth_HxW, pos_x3, quat_x4, cam, cfg)
    field = distance_field(occupied(m, cfg), cfg)
    s = obs.state_goal_25
    v0, a0, goal = s[geo.V0], s[geo.A0], s[geo.PG]
    speed = jnp.maximum(jnp.asarray(obs.speed_cmd, jnp.float32), 0.5)
    fan = expertlib.ExpertConfig(
        horizon_s=cfg.horizon_s, n_yaw=cfg.n_fan, max_yaw_deg=cfg.fan_deg if cfg.n_fan > 1 else 0.0,
        dz=cfg.fan_dz, speed_fracs=(1.0,), z_min=-1.0e3, z_max=1.0e3,
    )  # fmt: skip
    starts = expertlib.candidates(jnp.zeros(3), v0, a0, goal, speed, fan)[:, 3:]
    straight = (cfg.n_fan // 2) * len(cfg.fan_dz) + len(cfg.fan_dz) // 2  # middle bearing, middle dz
    warm = jnp.where(obs.prev_valid, _shifted_prev(obs.prev_ctrl_8x3, v0, a0, cfg), starts[straight])
    starts = jnp.concatenate([starts, warm[None]], 0)
    yaw = sv.yaw_of_quat(quat_x4)
    guide = here = None
    if cfg.guide is not None:
        guide, guide_start = _guide(field, m, pos_x3, yaw, v0, a0, goal, speed, starts[straight], cfg)
        starts = jnp.concatenate([starts, guide_start[None]], 0)
        here = ego_guide.value(guide, pos_x3[None, :2])[0]
    ctx = Context(field, m.origin_x2, pos_x3, yaw, v0, a0, goal, speed, guide, here)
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
