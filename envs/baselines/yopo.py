"""Reactive motion primitives scored on the current depth image, in the style of YOPO (Lu et al. 2023).

A re-implementation of the idea, not of the network: YOPO regresses offsets and scores for a fixed
lattice of primitives; here the lattice is scored directly, so the planner is the "teacher" that
YOPO's network approximates, restricted to what the drone sees (the current depth image, the
state-goal vector and the commanded speed; never the world).

Lattice: degree-7 Bernstein candidates built by `envs.expert.candidates` in the ego frame from the
current (p0, v0, a0), end directions fanned around the body x axis (the camera's heading, not the goal
bearing), end altitude offsets and speed fractions.

Collision from one depth image: a sample point p at camera depth z is in collision for radius r if some
pixel of its footprint (the image of the sphere of radius r around p, enlarged to a square window) has
an observed surface nearer than z + r, i.e. the sphere reaches behind the observed surface. Window
minima come from a sparse min table (four look-ups per query, any window size), so each point gets its
own exact footprint. Points outside the image or beyond the sensing range are unknown (penalized,
not forbidden); points nearer than `near_depth` are where the drone is now and are not checked.

Shape legend: H x W image, C candidates, M samples per candidate, P points, L table levels,
``table_LxHpxWp`` padded min table, ``ctrl_Cx8x3`` ego-frame control points, B worlds.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs import camera, closed_loop
from envs import expert as expertlib
from fpjax import bernstein as bz
from fpjax.base import geometry as geo

FREE = 1.0e3  # m, depth given to pixels without a return and to the padding: never nearer than a point


@dataclasses.dataclass(frozen=True)
class YopoConfig:
    horizon_s: float = bz.HORIZON_S
    replan_dt: float = 0.1  # s, to shift the previous plan for the consistency term
    n_yaw: int = 15
    max_yaw_deg: float = 60.0  # beyond the half FOV (43.5 deg): such primitives end in unknown space
    dz: tuple[float, ...] = (-0.5, 0.0, 0.5)  # end altitude offsets from the goal's, m
    speed_fracs: tuple[float, ...] = (0.25, 0.6, 1.0)
    n_samples: int = 16
    drone_radius: float = 0.2  # m
    hard_margin: float = 0.1  # m: radius + this must be free
    soft_margin: float = 0.4  # m: radius + this is preferred free
    near_depth: float = 0.4  # m of camera depth below which points are not checked
    max_window: int = 64  # px, largest footprint half-width (reached by a 0.3 m sphere at ~0.5 m)
    v_max_factor: float = 1.25
    a_max: float = 8.0  # m/s^2: caps the tilt (~39 deg) so the body-fixed camera keeps the path in view
    brake_acc: float = 4.0  # m/s^2, speed profile that slows toward the goal
    w_hard: float = 100.0
    w_soft: float = 2.0
    w_unknown: float = 10.0  # flying where the camera cannot see was the main cause of crashes
    w_progress: float = 4.0
    w_speed: float = 1.0
    w_limits: float = 10.0
    w_jerk: float = 2.0e-5
    w_altitude: float = 0.3
    w_consistency: float = 1.0

    def __post_init__(self):
        for name in ("horizon_s", "drone_radius", "near_depth", "a_max", "brake_acc"):
            if not getattr(self, name) > 0:
                raise ValueError(f"YopoConfig.{name}={getattr(self, name)!r} must be > 0")
        if self.n_yaw < 1 or self.n_samples < 2 or self.max_window < 1:
            raise ValueError(f"YopoConfig: n_yaw, n_samples, max_window too small in {self!r}")

    @property
    def lattice(self) -> expertlib.ExpertConfig:
        # The expert's candidate builder; huge altitude bounds since the ego frame has no ground reference.
        return expertlib.ExpertConfig(
            horizon_s=self.horizon_s, n_yaw=self.n_yaw, max_yaw_deg=self.max_yaw_deg, dz=self.dz,
            speed_fracs=self.speed_fracs, z_min=-1.0e3, z_max=1.0e3,
        )  # fmt: skip


def min_table(depth_HxW, max_window: int):
    """Sparse min table: level a holds the minimum over the 2^a x 2^a square at each (padded) pixel."""
    d = jnp.where(depth_HxW > 0, depth_HxW, FREE)
    d = jnp.pad(d, max_window, constant_values=FREE)
    levels = [d]
    for a in range(1, int(np.floor(np.log2(2 * max_window + 1))) + 1):
        h, prev = 2 ** (a - 1), levels[-1]
        down = jnp.pad(prev[h:], ((0, h), (0, 0)), constant_values=FREE)
        m = jnp.minimum(prev, down)
        right = jnp.pad(m[:, h:], ((0, 0), (0, h)), constant_values=FREE)
        levels.append(jnp.minimum(m, right))
    return jnp.stack(levels)


def window_min(table_LxHpxWp, row_P, col_P, k_P, max_window: int):
    """Minimum of the image over rows row-k..row+k, cols col-k..col+k (image coordinates), (P,)."""
    w = 2 * k_P + 1
    n_levels = table_LxHpxWp.shape[0]
    a = jnp.sum(w[:, None] >= 2 ** jnp.arange(1, n_levels), axis=-1)  # floor(log2 w), exact
    s = 2**a
    r0, c0 = row_P - k_P + max_window, col_P - k_P + max_window
    r1, c1 = r0 + w - s, c0 + w - s  # the four squares of side s cover the window exactly
    t = table_LxHpxWp
    return jnp.minimum(jnp.minimum(t[a, r0, c0], t[a, r0, c1]), jnp.minimum(t[a, r1, c0], t[a, r1, c1]))


def camera_in_ego(q_ego_x4, cam: camera.CameraConfig):
    """Camera position and rotation (camera to ego) from the ego attitude (roll and pitch only)."""
    return camera.camera_pose(jnp.zeros(3), q_ego_x4, cam)


def classify(table, pts_Px3, cam_pos_x3, cam_R_3x3, radius, cfg: YopoConfig, cam: camera.CameraConfig):
    """Per ego-frame point: (hit, unknown) booleans for a sphere of `radius`, (P,), (P,)."""
    pc = jnp.matmul(
        pts_Px3 - cam_pos_x3, cam_R_3x3, precision=bz.HIGHEST
    )  # (forward, left, up) camera coordinates
    z = pc[:, 0]
    zs = jnp.maximum(z, 1e-3)
    col_f = -pc[:, 1] / zs * cam.focal + cam.width / 2
    row_f = -pc[:, 2] / zs * cam.focal_y + cam.height / 2
    f = max(cam.focal, cam.focal_y)  # the square window covers the sphere along the longer focal
    checked = z >= cfg.near_depth
    in_img = checked & (col_f >= 0) & (col_f < cam.width) & (row_f >= 0) & (row_f < cam.height)
    col = jnp.clip(jnp.floor(col_f), 0, cam.width - 1).astype(jnp.int32)
    row = jnp.clip(jnp.floor(row_f), 0, cam.height - 1).astype(jnp.int32)
    # Outer image radius of the sphere: f sin(alpha) / (cos(theta) cos(theta + alpha)), alpha its
    # angular radius, theta its bearing off the axis; + 0.5 px so every pixel centre inside is covered.
    dist = jnp.linalg.norm(pc, axis=-1)
    alpha = jnp.arcsin(jnp.minimum(radius / jnp.maximum(dist, 1e-3), 1.0))
    theta = jnp.arccos(jnp.clip(zs / jnp.maximum(dist, 1e-3), -1.0, 1.0))
    rho = f * jnp.sin(alpha) / (jnp.cos(theta) * jnp.maximum(jnp.cos(theta + alpha), 1e-3))
    k = jnp.clip(jnp.ceil(rho + 0.5), 0, cfg.max_window).astype(jnp.int32)
    nearest = window_min(table, row, col, k, cfg.max_window)
    hit = in_img & (nearest < z + radius)
    unknown = checked & ~hit & (~in_img | (z + radius > cam.max_range))
    return hit, unknown


def _sample_times(cfg: YopoConfig):
    return jnp.linspace(cfg.horizon_s / cfg.n_samples, cfg.horizon_s, cfg.n_samples)


def score(ctrl_Cx8x3, depth_HxW, s_25, speed, prev_8x3, prev_valid, cfg: YopoConfig, cam):
    """Cost of every candidate, (C,): collision, unknown space, progress, speed, limits, smoothness."""
    T, t_M = cfg.horizon_s, _sample_times(cfg)
    pos = bz.position(ctrl_Cx8x3, t_M, T)  # CxMx3
    vel = bz.velocity(ctrl_Cx8x3, t_M, T)
    acc = bz.acceleration(ctrl_Cx8x3, t_M, T)
    jrk = bz.jerk(ctrl_Cx8x3, t_M, T)
    table = min_table(depth_HxW, cfg.max_window)
    cam_pos, cam_R = camera_in_ego(s_25[geo.Q], cam)
    pts = pos.reshape(-1, 3)
    r = cfg.drone_radius
    hard, unknown = classify(table, pts, cam_pos, cam_R, r + cfg.hard_margin, cfg, cam)
    soft, _ = classify(table, pts, cam_pos, cam_R, r + cfg.soft_margin, cfg, cam)
    hard, unknown, soft = (x.reshape(pos.shape[:2]).astype(pos.dtype) for x in (hard, unknown, soft))
    # Earlier trouble costs more (less time to react); when every candidate hits, the latest hit wins.
    urgency_M = 1.2 - t_M / T
    c_hard = jnp.max(hard * urgency_M, axis=-1)
    goal = s_25[geo.PG]
    d_goal = jnp.linalg.norm(goal - pos, axis=-1)
    c_prog = (d_goal[:, -1] - jnp.linalg.norm(goal)) / (speed * T) + 1.0
    speed_ = jnp.linalg.norm(vel, axis=-1)
    v_des = jnp.minimum(speed, jnp.sqrt(2.0 * cfg.brake_acc * d_goal))
    c_speed = jnp.mean((speed_ - v_des) ** 2, -1) / speed**2
    c_lim = jnp.mean(
        jnp.maximum(speed_ - cfg.v_max_factor * speed, 0.0) ** 2
        + jnp.maximum(jnp.linalg.norm(acc, axis=-1) - cfg.a_max, 0.0) ** 2,
        -1,
    )
    c_jerk = jnp.mean(jnp.sum(jrk**2, -1), -1)
    c_alt = jnp.mean((pos[..., 2] - goal[2]) ** 2, -1)
    overlap = (t_M + cfg.replan_dt <= T).astype(pos.dtype)
    prev_pos = bz.position(prev_8x3, jnp.minimum(t_M + cfg.replan_dt, T), T)
    c_cons = jnp.sum(overlap * jnp.sum((pos - prev_pos) ** 2, -1), -1) / (jnp.sum(overlap) * (speed * T) ** 2)
    return (
        cfg.w_hard * c_hard
        + cfg.w_soft * jnp.mean(soft * urgency_M, -1)
        + cfg.w_unknown * jnp.mean(unknown * urgency_M, -1)
        + cfg.w_progress * c_prog
        + cfg.w_speed * c_speed
        + cfg.w_limits * c_lim
        + cfg.w_jerk * c_jerk
        + cfg.w_altitude * c_alt
        + cfg.w_consistency * jnp.where(prev_valid, c_cons, 0.0)
    )


def plan_one(depth_HxW, s_25, speed, prev_8x3, prev_valid, cfg: YopoConfig, cam: camera.CameraConfig):
    """One replan of one world from its observation -> (ctrl_8x3 ego frame, cost)."""
    speed = jnp.maximum(jnp.asarray(speed, jnp.float32), 0.5)
    goal = s_25[geo.PG]
    aim = jnp.array([jnp.linalg.norm(goal[:2]), 0.0, goal[2]])  # fan around body x at the goal's range
    ctrl = expertlib.candidates(jnp.zeros(3), s_25[geo.V0], s_25[geo.A0], aim, speed, cfg.lattice)
    cost = score(ctrl, depth_HxW, s_25, speed, prev_8x3, prev_valid, cfg, cam)
    best = jnp.argmin(cost)
    return ctrl[best], cost[best]


def planner(cfg: YopoConfig = YopoConfig()) -> closed_loop.Planner:
    """Stateless batched planner reading only ``state_B.obs``."""

    def plan_fn(state, key):
        del key  # deterministic: the lowest-cost primitive
        o = state.obs

        def one(img, s, speed, prev, valid):
            return plan_one(img, s, speed, prev, valid, cfg, state.cfg.camera)[0]

        return jax.vmap(one)(o.depth_HxW, o.state_goal_25, o.speed_cmd, o.prev_ctrl_8x3, o.prev_valid)

    return closed_loop.stateless(plan_fn)
