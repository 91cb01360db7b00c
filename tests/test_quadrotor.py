"""Vehicle physics against closed forms and MuJoCo's C mj_step."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs import quadrotor as q

G = q.GRAVITY


@jax.jit
def _rollout(mx, d, ctrl_Nx4):
    """qpos, qvel, act after every step (mx is an argument: one compile serves every config)."""

    def body(d, c):
        d = q.step(mx, d, c)
        return d, (d.qpos, d.qvel, d.act)

    return jax.lax.scan(body, d, ctrl_Nx4)[1]


def test_default_vehicle_matches_spec():
    cfg = q.QuadConfig()
    model = q.build_model(cfg)
    assert cfg.mass == pytest.approx(1.3)
    assert cfg.thrust_to_weight >= 3.0
    assert model.body_mass[1] == pytest.approx(cfg.mass)
    np.testing.assert_allclose(model.body_inertia[1], cfg.inertia)
    np.testing.assert_allclose(model.actuator_ctrlrange, [[0, cfg.thrust_max]] * 4)
    np.testing.assert_allclose(model.dof_damping, [cfg.drag_lin] * 3 + [cfg.drag_ang] * 3)
    assert model.opt.timestep == pytest.approx(0.002)


@pytest.mark.parametrize(
    "field,value", [("mass", -1.0), ("motor_tau", 0.0), ("thrust_max", 2.0), ("drag_lin", -0.1)]
)
def test_bad_config_names_field_and_value(field, value):
    with pytest.raises(ValueError, match=rf"{field}={value}"):
        q.QuadConfig(**{field: value})


def test_mix_inverts_allocation_and_clips():
    cfg = q.QuadConfig()
    a = q.allocation(cfg)
    wrench = np.array([14.0, 0.1, -0.2, 0.03])
    np.testing.assert_allclose(a @ np.asarray(q.mix(jnp.asarray(wrench), cfg)), wrench, atol=1e-5)
    big = np.asarray(q.mix(jnp.array([100.0, 5.0, 0.0, 0.0]), cfg))
    assert big.max() == pytest.approx(cfg.thrust_max) and big.min() >= 0.0


def test_hover_holds_altitude_over_2s():
    cfg = q.QuadConfig()
    mx = q.put_model(cfg)
    d = q.init_data(mx, [0.0, 0.0, 1.5])
    qpos, _, _ = _rollout(mx, d, jnp.full((1000, 4), cfg.hover_thrust))
    assert np.max(np.abs(np.asarray(qpos[:, 2]) - 1.5)) < 0.01
    assert np.max(np.abs(np.asarray(qpos[:, :2]))) < 0.01


def test_free_fall_follows_g_t2_over_2():
    cfg = q.QuadConfig(drag_lin=0.0)
    mx = q.put_model(cfg)
    d = q.init_data(mx, [0.0, 0.0, 10.0], thrust_x4=jnp.zeros(4))
    qpos, qvel, _ = _rollout(mx, d, jnp.zeros((1000, 4)))
    t = cfg.dt * np.arange(1, 1001)
    # Semi-implicit Euler is O(dt): bound the gap by g t dt (it is exactly g t dt / 2 here).
    drop = 10.0 - np.asarray(qpos[:, 2])
    assert np.all(np.abs(drop - 0.5 * G * t**2) <= G * t * cfg.dt + 1e-4)
    np.testing.assert_allclose(np.asarray(qvel[:, 2]), -G * t, rtol=1e-4)


def test_linear_drag_decays_velocity_exponentially():
    cfg = q.QuadConfig()  # default drag
    mx = q.put_model(cfg)
    d = q.init_data(mx, [0.0, 0.0, 1.5], vel_x3=[6.0, 0.0, 0.0])
    _, qvel, _ = _rollout(mx, d, jnp.full((1000, 4), cfg.hover_thrust))
    t = cfg.dt * np.arange(1, 1001)
    expected = 6.0 * np.exp(-cfg.drag_lin / cfg.mass * t)
    np.testing.assert_allclose(np.asarray(qvel[:, 0]), expected, rtol=2e-3)


def test_torque_step_gives_inverse_inertia_times_torque():
    cfg = q.QuadConfig()
    mx = q.put_model(cfg)
    tau = np.array([0.05, -0.08, 0.02])
    thrust = np.asarray(q.mix(jnp.array([cfg.mass * G, *tau]), cfg))
    assert thrust.min() > 0 and thrust.max() < cfg.thrust_max  # unclipped, so the wrench is exact
    d = q.init_data(mx, [0.0, 0.0, 1.5], thrust_x4=jnp.asarray(thrust))
    _, qvel, _ = _rollout(mx, d, jnp.tile(jnp.asarray(thrust), (1000, 1)))
    omega_dot = np.asarray(qvel[0, 3:]) / cfg.dt
    # Implicit damping divides by (1 + dt drag_ang / I): a 1e-3 relative effect.
    np.testing.assert_allclose(omega_dot, tau / np.asarray(cfg.inertia), rtol=2e-3)
    np.testing.assert_allclose(np.asarray(qvel[0, :3]), 0.0, atol=1e-5)  # thrust balances gravity


def test_motor_lag_is_first_order():
    cfg = q.QuadConfig()
    mx = q.put_model(cfg)
    d = q.init_data(mx, [0.0, 0.0, 50.0], thrust_x4=jnp.zeros(4))
    cmd = jnp.array([6.0, 6.0, 6.0, 6.0])
    _, _, act = _rollout(mx, d, jnp.tile(cmd, (1000, 1)))
    t = cfg.dt * np.arange(1, 1001)
    np.testing.assert_allclose(
        np.asarray(act[:, 0]), 6.0 * (1 - np.exp(-t / cfg.motor_tau)), rtol=1e-4, atol=1e-5
    )
    _, _, act = _rollout(mx, d, jnp.tile(jnp.array([50.0, -3.0, 6.0, 6.0]), (1000, 1)))
    assert float(act[-1, 0]) == pytest.approx(cfg.thrust_max, rel=1e-4)  # clipped to ctrlrange
    assert float(act[-1, 1]) == pytest.approx(0.0, abs=1e-6)


def test_mjx_matches_mujoco_c_over_100_steps():
    cfg = q.QuadConfig()
    model = q.build_model(cfg)
    mx = q.put_model(cfg)
    rng = np.random.default_rng(3)
    quat = rng.normal(size=4)
    quat /= np.linalg.norm(quat)
    vel, omega = rng.normal(size=3), rng.normal(size=3) * 2
    thrust0 = rng.uniform(1, 8, 4)
    ctrl = rng.uniform(-1.0, cfg.thrust_max + 1.0, (1000, 4))  # outside the range too: clipping
    d_c = mujoco.MjData(model)
    d_c.qpos[:] = [0.3, -0.2, 1.5, *quat]
    d_c.qvel[:] = [*vel, *omega]
    d_c.act[:] = thrust0
    d = q.init_data(mx, d_c.qpos[:3], quat, vel, omega, thrust0)
    qpos, qvel, act = (np.asarray(x) for x in _rollout(mx, d, jnp.asarray(ctrl, jnp.float32)))
    ref = []
    for i in range(100):
        d_c.ctrl[:] = ctrl[i]
        mujoco.mj_step(model, d_c)
        ref.append(np.concatenate([d_c.qpos, d_c.qvel, d_c.act]))
    ours = np.concatenate([qpos, qvel, act], axis=1)[:100]
    assert np.abs(np.asarray(ref)[-1, 7:10]).max() > 1.0  # it moved: the check is not vacuous
    np.testing.assert_allclose(ours, np.asarray(ref), atol=1e-5)
