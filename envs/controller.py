"""Geometric SE(3) tracking controller (Lee, Leok, McClamroch 2010) at 100 Hz over 500 Hz physics.

The reference is a flat output (position, velocity, acceleration, jerk, yaw, yaw rate). From a
Bernstein plan it comes in closed form (fpjax.bernstein), yaw along the reference velocity. Force:
``F = -kp e_p - kv e_v + m (a_d + g e3) + drag_lin v_d`` (the known linear drag as feedforward),
tilt-limited; desired attitude from F and the yaw; desired body rates from the jerk (differential
flatness, Mellinger & Kumar 2011). Moment: ``-kR e_R - kW e_W + W x J W``. The wrench is mixed to
rotor thrusts and clipped (envs.quadrotor.mix); the command is held for the physics substeps of one
control tick (zero-order hold, as a real flight controller's output).

Shape legend: ``x3`` vector, ``x4`` quaternion or rotor thrusts, ``3x3`` rotation, ``Tx3`` per control tick.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs import quadrotor
from envs.quadrotor import QuadConfig, QuadState
from fpjax import bernstein as bz
from fpjax.statevec import quat_to_mat


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    kp: float = 25.0  # 1/s^2, position gain per unit mass (omega_n = 5 rad/s)
    kv: float = 9.0  # 1/s, velocity gain per unit mass
    kr: float = 300.0  # 1/s^2, attitude gain per unit inertia
    kw: float = 30.0  # 1/s, body-rate gain per unit inertia
    max_tilt_deg: float = 60.0  # limit on the commanded thrust direction
    ctrl_dt: float = 0.01  # s, 100 Hz
    yaw_speed_min: float = 0.5  # m/s, below this the yaw is held rather than along the velocity

    def __post_init__(self):
        for name in ("kp", "kv", "kr", "kw", "ctrl_dt", "max_tilt_deg"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ControllerConfig.{name}={getattr(self, name)!r} must be > 0")


class FlatRef(NamedTuple):
    pos_x3: jnp.ndarray
    vel_x3: jnp.ndarray
    acc_x3: jnp.ndarray
    jerk_x3: jnp.ndarray
    yaw: jnp.ndarray
    yaw_rate: jnp.ndarray


def _unit(v_x3):
    return v_x3 / jnp.maximum(jnp.linalg.norm(v_x3), 1e-9)


def _vee(m_3x3):
    return jnp.array([m_3x3[2, 1], m_3x3[0, 2], m_3x3[1, 0]])


def control(state: QuadState, ref: FlatRef, qcfg: QuadConfig, ccfg: ControllerConfig):
    """Rotor thrust command (x4, N) for one control tick."""
    m, g = qcfg.mass, quadrotor.GRAVITY
    e3 = jnp.array([0.0, 0.0, 1.0])
    r_wb = quat_to_mat(state.quat_x4)
    e_p, e_v = state.pos_x3 - ref.pos_x3, state.vel_x3 - ref.vel_x3
    ff = m * (ref.acc_x3 + g * e3) + qcfg.drag_lin * ref.vel_x3
    f_des = -m * (ccfg.kp * e_p + ccfg.kv * e_v) + ff
    # Tilt limit: keep the vertical component, shrink the horizontal one so the thrust axis stays
    # within max_tilt of vertical (altitude authority first).
    fz = jnp.maximum(f_des[2], 0.1 * m * g)
    h_max = fz * math.tan(math.radians(ccfg.max_tilt_deg))
    h = jnp.linalg.norm(f_des[:2])
    f_des = jnp.concatenate([f_des[:2] * jnp.minimum(1.0, h_max / jnp.maximum(h, 1e-9)), fz[None]])
    thrust = jnp.dot(f_des, r_wb[:, 2], precision=bz.HIGHEST)

    b3 = _unit(f_des)
    b1c = jnp.array([jnp.cos(ref.yaw), jnp.sin(ref.yaw), 0.0])
    b2 = _unit(jnp.cross(b3, b1c))
    b1 = jnp.cross(b2, b3)
    r_d = jnp.stack([b1, b2, b3], axis=1)
    # Desired body rates from the jerk: the thrust direction turns with the jerk's normal part.
    hw = (m / jnp.linalg.norm(f_des)) * (ref.jerk_x3 - jnp.dot(b3, ref.jerk_x3, precision=bz.HIGHEST) * b3)
    w_d = jnp.array(
        [-jnp.dot(hw, b2, precision=bz.HIGHEST), jnp.dot(hw, b1, precision=bz.HIGHEST), ref.yaw_rate * b3[2]]
    )

    inertia = jnp.asarray(qcfg.inertia)
    e_r = 0.5 * _vee(
        jnp.matmul(r_d.T, r_wb, precision=bz.HIGHEST) - jnp.matmul(r_wb.T, r_d, precision=bz.HIGHEST)
    )
    e_w = state.omega_x3 - jnp.matmul(
        jnp.matmul(r_wb.T, r_d, precision=bz.HIGHEST), w_d, precision=bz.HIGHEST
    )
    w = state.omega_x3
    moment = -inertia * (ccfg.kr * e_r + ccfg.kw * e_w) + jnp.cross(w, inertia * w)
    return quadrotor.mix(jnp.concatenate([thrust[None], moment]), qcfg)


def bernstein_ref(ctrl_8x3, t, yaw_hold, ccfg: ControllerConfig, horizon_s=bz.HORIZON_S) -> FlatRef:
    """Flat output of a world-frame Bernstein plan at time t, yaw along the velocity (held when slow)."""
    p = bz.position(ctrl_8x3, t, horizon_s)
    v = bz.velocity(ctrl_8x3, t, horizon_s)
    a = bz.acceleration(ctrl_8x3, t, horizon_s)
    j = bz.jerk(ctrl_8x3, t, horizon_s)
    s2 = v[0] ** 2 + v[1] ** 2
    fast = s2 > ccfg.yaw_speed_min**2
    yaw = jnp.where(fast, jnp.arctan2(v[1], v[0]), yaw_hold)
    yaw_rate = jnp.where(fast, (v[0] * a[1] - v[1] * a[0]) / jnp.maximum(s2, 1e-9), 0.0)
    return FlatRef(p, v, a, j, yaw, yaw_rate)


class Trace(NamedTuple):
    """Per control tick, at the tick's end."""

    pos_Tx3: jnp.ndarray
    ref_pos_Tx3: jnp.ndarray  # reference at the tick's end
    speed_T: jnp.ndarray


def track(mx, d, ctrl_8x3, t0, yaw_hold, n_ticks: int, qcfg: QuadConfig, ccfg: ControllerConfig):
    """Follow a world-frame Bernstein plan from plan time t0 for n_ticks control ticks.

    Returns the new mjx.Data and a Trace; physics runs ctrl_dt / qcfg.dt substeps per tick.
    """
    n_sub = round(ccfg.ctrl_dt / qcfg.dt)
    if abs(n_sub * qcfg.dt - ccfg.ctrl_dt) > 1e-9:
        raise ValueError(f"ControllerConfig.ctrl_dt={ccfg.ctrl_dt} is not a multiple of dt={qcfg.dt}")

    def tick(d, k):
        t = t0 + k * ccfg.ctrl_dt
        cmd_x4 = control(quadrotor.read_state(d), bernstein_ref(ctrl_8x3, t, yaw_hold, ccfg), qcfg, ccfg)
        d = jax.lax.fori_loop(0, n_sub, lambda _, dd: quadrotor.step(mx, dd, cmd_x4), d)
        ref_end = bz.position(ctrl_8x3, t + ccfg.ctrl_dt)
        return d, Trace(d.qpos[0:3], ref_end, jnp.linalg.norm(d.qvel[0:3]))

    return jax.lax.scan(tick, d, jnp.arange(n_ticks))
