"""SE(3) tracking at 100 Hz over 500 Hz MJX physics: closed-form and Bernstein references."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import controller as ctl
from envs import quadrotor as q
from fpjax import bernstein as bz
from fpjax import statevec as sv

QCFG, CCFG = q.QuadConfig(), ctl.ControllerConfig()
MX = q.put_model(QCFG)


def _circle(t, radius=8.0, speed=5.0, z=1.5):
    """Flat outputs of a horizontal circle flown at constant speed, yaw along the velocity."""
    w = speed / radius
    c, s = jnp.cos(w * t), jnp.sin(w * t)
    zero = jnp.zeros_like(t)
    return ctl.FlatRef(
        jnp.stack([radius * c, radius * s, zero + z]),
        jnp.stack([-speed * s, speed * c, zero]),
        jnp.stack([-speed * w * c, -speed * w * s, zero]),
        jnp.stack([speed * w**2 * s, -speed * w**2 * c, zero]),
        w * t + jnp.pi / 2,
        zero + w,
    )


@jax.jit
def _fly_circle(d):
    n_sub = round(CCFG.ctrl_dt / QCFG.dt)

    def tick(d, k):
        cmd = ctl.control(q.read_state(d), _circle(k * CCFG.ctrl_dt), QCFG, CCFG)
        d = jax.lax.fori_loop(0, n_sub, lambda _, dd: q.step(MX, dd, cmd), d)
        return d, (d.qpos[:3], d.qpos[3:7], _circle((k + 1) * CCFG.ctrl_dt).pos_x3)

    return jax.lax.scan(tick, d, jnp.arange(600))[1]


def test_tracks_5ms_circle_under_015m_rms():
    r0 = _circle(jnp.float32(0.0))
    d = q.init_data(MX, r0.pos_x3, sv.yaw_quat(r0.yaw), r0.vel_x3, jnp.array([0.0, 0.0, 5.0 / 8.0]))
    pos, quat, ref = (np.asarray(x) for x in _fly_circle(d))
    err = np.linalg.norm(pos - ref, axis=1)
    assert np.sqrt(np.mean(err**2)) < 0.15
    assert err.max() < 0.3
    # Yaw follows the velocity: heading is tangent to the circle.
    yaw = np.asarray(sv.yaw_of_quat(jnp.asarray(quat)))
    t = CCFG.ctrl_dt * np.arange(1, 601)
    yaw_err = np.angle(np.exp(1j * (yaw - (5.0 / 8.0 * t + np.pi / 2))))
    assert np.max(np.abs(yaw_err[100:])) < np.radians(5)


def _accelerating_plan(p0, yaw0):
    """World-frame Bernstein plan from hover to 5 m/s along a curve: a least-squares fit."""
    t = jnp.linspace(0.05, bz.HORIZON_S, 32)
    fwd = 5.0 * (t - 0.6 * (1 - jnp.exp(-t / 0.6)))  # speed ramps 0 -> 5 m/s, continuous accel
    path_ego = jnp.stack([fwd, 0.4 * jnp.sin(1.5 * t) * t, 0.2 * t**2], -1)
    zero = jnp.zeros(3)
    free = bz.fit_free_points(t, path_ego, zero, zero, zero)
    return sv.ego_to_world_points(bz.full_points(zero, zero, zero, free), p0, yaw0)


def test_tracks_bernstein_plan_with_jerk_feedforward():
    p0, yaw0 = jnp.array([2.0, -1.0, 1.5]), jnp.float32(0.7)
    plan = _accelerating_plan(p0, yaw0)
    d = q.init_data(MX, p0, sv.yaw_quat(yaw0))
    track = jax.jit(lambda d, plan: ctl.track(MX, d, plan, 0.0, yaw0, 160, QCFG, CCFG))
    d_end, trace = track(d, plan)
    err = np.linalg.norm(np.asarray(trace.pos_Tx3 - trace.ref_pos_Tx3), axis=1)
    speed = np.asarray(trace.speed_T)
    assert speed.max() > 4.0  # it does reach cruise speed
    assert np.sqrt(np.mean(err**2)) < 0.15
    np.testing.assert_allclose(np.asarray(d_end.qpos[:3]), np.asarray(plan[-1]), atol=0.15)


def test_bernstein_ref_matches_finite_differences():
    plan = _accelerating_plan(jnp.zeros(3), jnp.float32(0.0))
    h = 1e-3
    ref = ctl.bernstein_ref(plan, 0.8, 0.0, CCFG)
    fd = lambda f: (f(0.8 + h) - f(0.8 - h)) / (2 * h)  # noqa: E731
    np.testing.assert_allclose(ref.vel_x3, fd(lambda t: bz.position(plan, t)), rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(ref.jerk_x3, fd(lambda t: bz.acceleration(plan, t)), rtol=1e-2, atol=2e-2)
    assert float(ref.yaw) == pytest.approx(float(jnp.arctan2(ref.vel_x3[1], ref.vel_x3[0])))
    yaw_fd = fd(lambda t: ctl.bernstein_ref(plan, t, 0.0, CCFG).yaw)
    assert float(ref.yaw_rate) == pytest.approx(float(yaw_fd), rel=1e-2, abs=1e-3)
    slow = ctl.bernstein_ref(plan, 0.0, 1.234, CCFG)  # at rest the yaw is held
    assert float(slow.yaw) == pytest.approx(1.234) and float(slow.yaw_rate) == 0.0


def test_bad_config_names_field_and_value():
    with pytest.raises(ValueError, match="kp=-1.0"):
        ctl.ControllerConfig(kp=-1.0)
    with pytest.raises(ValueError, match="ctrl_dt=0.003"):
        ctl.track(MX, q.init_data(MX, jnp.zeros(3)), jnp.zeros((8, 3)), 0.0, 0.0, 1, QCFG,
                  ctl.ControllerConfig(ctrl_dt=0.003))  # fmt: skip
