"""Privileged expert planner: knows every obstacle, plans in the model's action space.

At each replan it builds a fixed lattice of candidate degree-7 Bernstein trajectories (1.6 s) that
start from the measured (p0, v0, a0): end directions fanned around the goal bearing, several end
altitudes and speed fractions. Each candidate fixes b0..b2 by the state, b7 = end position,
b6 = b7 - T/7 v_end, and takes b3..b5 from the minimum-jerk solution (a 3x3 linear solve, the matrix
precomputed). Candidates are scored on clearance to every trunk and box with a safety margin,
ground and ceiling, velocity and acceleration limits, jerk, progress toward the goal, tracking of the
commanded cruise speed (slowing to stop at the goal), and consistency with the previous plan. The
best candidate is refined by a few projected gradient steps on the smooth part of the cost.

Multimodality: every candidate within `mode_tolerance` of the best cost is eligible and one is drawn
at random (Gumbel-max over the eligible set), so when passing left or right of a trunk score alike,
the data holds both; the consistency term then keeps the chosen side on later replans.

All arrays are world frame. Shapes: C candidates, M sample times, `ctrl_Cx8x3`.
`plan(world, p0, v0, a0, goal, speed, prev_ctrl, prev_valid, key, cfg) -> (ctrl_8x3, info)`
is per-world; vmap it over worlds.
"""

from __future__ import annotations

import dataclasses
from math import comb

import jax
import jax.numpy as jnp
import numpy as np

from envs import forest
from envs import guide as guidelib
from fpjax import bernstein as bz


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    horizon_s: float = bz.HORIZON_S
    replan_dt: float = 0.1  # s, used by the consistency term to shift the previous plan
    n_yaw: int = 21  # end directions
    max_yaw_deg: float = 75.0
    dz: tuple[float, ...] = (-0.6, 0.0, 0.6)  # end altitude offsets, m
    speed_fracs: tuple[float, ...] = (0.35, 0.7, 1.0)
    n_samples: int = 24  # points per candidate for scoring
    drone_radius: float = 0.2  # m, as the collision check
    margin: float = 0.45  # m of extra clearance asked for
    z_min: float = 0.6
    z_max: float = 4.0
    v_max_factor: float = 1.25  # of the commanded speed
    a_max: float = 14.0  # m/s^2
    brake_acc: float = 4.0  # m/s^2, for the speed profile that stops at the goal
    w_collision: float = 400.0
    w_infeasible: float = 1.0e4
    w_progress: float = 4.0
    w_speed: float = 1.0
    w_limits: float = 10.0
    w_jerk: float = 2.0e-5
    w_altitude: float = 0.3
    w_consistency: float = 3.0
    mode_tolerance: float = 0.05
    refine_steps: int = 3
    refine_lr: float = 0.02
    # Privileged navigation function (envs.guide): progress by path distance, the fan around its
    # downhill direction. Off by default: the forest grid and the data generator use the plain
    # expert; train.evaluate turns it on for the indoor expert row.
    guide: bool = False
    guide_grid: guidelib.GuideConfig = guidelib.GuideConfig()
    # Plan against only the obstacles the drone's depth camera could see from the replan pose, or
    # within near_m of it (envs.visibility): labels a student of that frame could learn. Applied by
    # envs.closed_loop.expert_plan_batch, which knows the camera; off: every obstacle.
    sensing_limited: bool = False
    near_m: float = 1.0

    def __post_init__(self):
        for name in ("horizon_s", "replan_dt", "drone_radius", "a_max", "brake_acc"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ExpertConfig.{name}={getattr(self, name)!r} must be > 0")
        if self.near_m < 0:
            raise ValueError(f"ExpertConfig.near_m={self.near_m!r} must be >= 0")
        if self.n_yaw < 1 or self.n_samples < 4:
            raise ValueError(f"ExpertConfig.n_yaw={self.n_yaw}, n_samples={self.n_samples} are too small")

    @property
    def n_candidates(self) -> int:
        return self.n_yaw * len(self.dz) * len(self.speed_fracs)


def _jerk_gram(horizon_s: float) -> np.ndarray:
    """Q with  integral_0^T |p'''|^2 dt = sum_ij Q_ij b_i . b_j  for degree-7 control points (8x8)."""
    n = 4  # jerk is degree 4
    G = np.array([[comb(n, i) * comb(n, j) / comb(2 * n, i + j) for j in range(5)] for i in range(5)])
    G /= 2 * n + 1  # integral over u in [0, 1] of B_i,4 B_j,4
    D = np.zeros((5, 8))
    for k in range(5):
        D[k, k : k + 4] = [-1.0, 3.0, -3.0, 1.0]
    scale = (210.0 / horizon_s**3) ** 2 * horizon_s
    return scale * D.T @ G @ D


def _min_jerk_matrices(horizon_s: float):
    """b3..b5 = K @ [b0, b1, b2, b6, b7] minimises jerk with the others fixed."""
    Q = _jerk_gram(horizon_s)
    free, fixed = [3, 4, 5], [0, 1, 2, 6, 7]
    K = -np.linalg.solve(Q[np.ix_(free, free)], Q[np.ix_(free, fixed)])
    return K.astype(np.float32)


def candidates(p0_x3, v0_x3, a0_x3, goal_x3, speed, cfg: ExpertConfig, bearing=None):
    """The lattice of candidate trajectories -> ctrl_Cx8x3 (world frame), fanned around ``bearing``
    (default: the goal's)."""
    T = cfg.horizon_s
    to_goal = goal_x3 - p0_x3
    dist_xy = jnp.linalg.norm(to_goal[:2]) + 1e-6
    if bearing is None:
        bearing = jnp.arctan2(to_goal[1], to_goal[0])
    yaw = bearing + jnp.deg2rad(jnp.linspace(-cfg.max_yaw_deg, cfg.max_yaw_deg, cfg.n_yaw))
    frac = jnp.asarray(cfg.speed_fracs)
    dz = jnp.asarray(cfg.dz)
    Y, F, Z = jnp.meshgrid(yaw, frac, dz, indexing="ij")
    Y, F, Z = Y.ravel(), F.ravel(), Z.ravel()
    reach = jnp.minimum(F * speed * T, dist_xy)
    # End speed falls to zero when the end point reaches the goal.
    remaining = jnp.maximum(dist_xy - reach, 0.0)
    v_end = F * speed * jnp.clip(remaining / (0.5 * speed * T + 1e-6), 0.0, 1.0)
    heading_C2 = jnp.stack([jnp.cos(Y), jnp.sin(Y)], -1)
    z_end = jnp.clip(goal_x3[2] + Z, cfg.z_min + 0.2, cfg.z_max - 0.3)
    z_end = p0_x3[2] + jnp.clip(z_end - p0_x3[2], -1.0, 1.0)
    p_end_Cx3 = jnp.concatenate([p0_x3[:2] + reach[:, None] * heading_C2, z_end[:, None]], -1)
    v_end_Cx3 = jnp.concatenate([v_end[:, None] * heading_C2, jnp.zeros_like(v_end)[:, None]], -1)
    b012 = bz.constrained_points(p0_x3, v0_x3, a0_x3, T)
    b7 = p_end_Cx3
    b6 = b7 - T / 7.0 * v_end_Cx3
    fixed_Cx5x3 = jnp.concatenate([jnp.broadcast_to(b012, (b7.shape[0], 3, 3)), b6[:, None], b7[:, None]], 1)
    b345 = jnp.einsum("ij,cjd->cid", jnp.asarray(_min_jerk_matrices(T)), fixed_Cx5x3, precision=bz.HIGHEST)
    return jnp.concatenate([fixed_Cx5x3[:, :3], b345, fixed_Cx5x3[:, 3:]], 1)


def safe_norm(x_x3, axis=-1):
    """Euclidean norm with a zero gradient at x = 0, where jnp.linalg.norm's is NaN (0/0). Trajectory
    costs differentiate norms of sampled velocities and accelerations, which are exactly zero on a
    straight constant-speed guess whenever rounding lands that way (it does on a GPU)."""
    sq = jnp.sum(x_x3 * x_x3, axis)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def safe_sqrt(x):
    """sqrt with a finite gradient at 0 (the gradient of sqrt there is +inf)."""
    return jnp.sqrt(jnp.maximum(x, 1e-12))


def _sample_times(cfg: ExpertConfig):
    return jnp.linspace(cfg.horizon_s / cfg.n_samples, cfg.horizon_s, cfg.n_samples)


def cost_terms(ctrl_Cx8x3, world, goal_x3, speed, prev_ctrl_8x3, prev_valid, cfg: ExpertConfig, field=None):
    """Per-candidate (smooth cost, hard infeasibility, min clearance); progress along ``field``
    (envs.guide) when given, else straight toward the goal."""
    T = cfg.horizon_s
    t_M = _sample_times(cfg)
    pos = bz.position(ctrl_Cx8x3, t_M, T)  # CxMx3
    vel = bz.velocity(ctrl_Cx8x3, t_M, T)
    acc = bz.acceleration(ctrl_Cx8x3, t_M, T)
    jrk = bz.jerk(ctrl_Cx8x3, t_M, T)
    clear = jax.vmap(jax.vmap(lambda p: forest.clearance(world, p)))(pos)  # CxM
    safe = cfg.drone_radius + cfg.margin
    c_col = jnp.mean(jnp.maximum(safe - clear, 0.0) ** 2, -1) / cfg.margin**2
    ground = jnp.maximum(cfg.z_min - pos[..., 2], 0.0) + jnp.maximum(pos[..., 2] - cfg.z_max, 0.0)
    hard = (jnp.min(clear, -1) < cfg.drone_radius + 0.05) | (
        jnp.min(pos[..., 2], -1) < cfg.drone_radius + 0.1
    )
    speed_ = safe_norm(vel)
    c_lim = jnp.mean(
        jnp.maximum(speed_ - cfg.v_max_factor * speed, 0.0) ** 2
        + jnp.maximum(safe_norm(acc) - cfg.a_max, 0.0) ** 2,
        -1,
    )
    d_goal = safe_norm(goal_x3 - pos)  # CxM
    v_des = jnp.minimum(speed, safe_sqrt(2.0 * cfg.brake_acc * d_goal))
    c_speed = jnp.mean((speed_ - v_des) ** 2, -1) / speed**2
    if field is None:
        d0, d_end = jnp.linalg.norm(goal_x3 - ctrl_Cx8x3[:, 0], axis=-1), d_goal[:, -1]
    else:
        d0 = guidelib.cost_at(field, ctrl_Cx8x3[:, 0, :2], cfg.guide_grid)
        d_end = guidelib.cost_at(field, pos[:, -1, :2], cfg.guide_grid)
    c_prog = (d_end - d0) / (speed * T) + 1.0
    c_jerk = jnp.mean(jnp.sum(jrk**2, -1), -1)
    c_alt = jnp.mean(jnp.maximum(ground, 0.0) ** 2 + 0.1 * (pos[..., 2] - goal_x3[2]) ** 2, -1)
    t_prev = jnp.minimum(t_M + cfg.replan_dt, T)
    overlap = (t_M + cfg.replan_dt <= T).astype(pos.dtype)
    prev_pos = bz.position(prev_ctrl_8x3, t_prev, T)
    c_cons = jnp.sum(overlap * jnp.sum((pos - prev_pos) ** 2, -1), -1) / (jnp.sum(overlap) * (speed * T) ** 2)
    c_cons = jnp.where(prev_valid, c_cons, 0.0)
    smooth = (
        cfg.w_collision * c_col
        + cfg.w_progress * c_prog
        + cfg.w_speed * c_speed
        + cfg.w_limits * c_lim
        + cfg.w_jerk * c_jerk
        + cfg.w_altitude * c_alt
        + cfg.w_consistency * c_cons
    )
    return smooth, hard, jnp.min(clear, -1)


def plan(world, p0_x3, v0_x3, a0_x3, goal_x3, speed, prev_ctrl_8x3, prev_valid, key, cfg: ExpertConfig,
         field=None):  # fmt: skip
    """One replan for one world -> (ctrl_8x3 world frame, info dict). ``field``: the world's
    envs.guide field, needed when ``cfg.guide``."""
    if cfg.guide and field is None:
        raise ValueError("ExpertConfig.guide is set but no guide field was given (envs.guide.build)")
    field = field if cfg.guide else None
    speed = jnp.maximum(jnp.asarray(speed, jnp.float32), 0.5)
    bearing = None
    if field is not None:
        down = guidelib.downhill(field, p0_x3[:2], cfg.guide_grid)
        bearing = jnp.arctan2(down[1], down[0])
    ctrl = candidates(p0_x3, v0_x3, a0_x3, goal_x3, speed, cfg, bearing)
    smooth, hard, clear = cost_terms(ctrl, world, goal_x3, speed, prev_ctrl_8x3, prev_valid, cfg, field)
    total = smooth + cfg.w_infeasible * hard
    best = jnp.min(total)
    eligible = total <= best + cfg.mode_tolerance * (1.0 + jnp.abs(best))
    gumbel = jax.random.gumbel(key, total.shape)
    idx = jnp.argmax(jnp.where(eligible, gumbel, -jnp.inf))
    chosen = ctrl[idx]

    def f(free_5x3):
        c = jnp.concatenate([chosen[:3], free_5x3], 0)[None]
        s, h, _ = cost_terms(c, world, goal_x3, speed, prev_ctrl_8x3, prev_valid, cfg, field)
        return s[0] + cfg.w_infeasible * h[0]

    def refine(carry, _):
        free, val = carry
        g = jax.grad(f)(free)
        step = cfg.refine_lr * speed * cfg.horizon_s * g / (jnp.linalg.norm(g) + 1e-6)
        cand = free - step
        cval = f(cand)
        better = cval < val
        return (jnp.where(better, cand, free), jnp.where(better, cval, val)), None

    (free, val), _ = jax.lax.scan(refine, (chosen[3:], total[idx]), None, length=cfg.refine_steps)
    out = jnp.concatenate([chosen[:3], free], 0)
    info = {"cost": val, "n_eligible": jnp.sum(eligible), "min_clearance": clear[idx], "feasible": ~hard[idx]}
    return out, info
