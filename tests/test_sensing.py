"""envs.sensing (noisy depth, drifting odometry) and envs.env's plan latency, against numpy, cv2 and
closed-form references."""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import closed_loop, controller, depth_noise, sensing
from envs import env as envlib
from fpjax import statevec as sv

_NO_DEPTH_NOISE = depth_noise.NoiseConfig(
    sigma_0=0.0, sigma_z2=0.0, edge_dropout=0.0, hole_rate=0.0, min_range=0.0
)
QUIET = sensing.SensingConfig(
    depth=_NO_DEPTH_NOISE, edge_fatten_px=0, scale_sigma=0.0, walk_sigma=0.0, vel_sigma=0.0,
    yaw_rate_sigma_deg=0.0, yaw_sigma_deg=0.0,
)  # fmt: skip


def _scene(rng):
    """A depth image with trunks (steps), a far invalid region and noise-free flat patches."""
    d = np.full((24, 40), 5.0, np.float32)
    d[:, 10:14] = 2.0
    d[5:20, 25:28] = 3.2
    d[:3, :] = 0.0  # sky: no return
    d[10:12, 33:36] = 5.2  # a jump below edge_jump: not an edge
    return d + rng.uniform(0, 0.01, d.shape).astype(np.float32)


@pytest.mark.parametrize("width", [1, 2])
def test_edge_mask_matches_the_host_model(width):
    cfg = depth_noise.NoiseConfig(edge_width=width)
    d = _scene(np.random.default_rng(0))
    np.testing.assert_array_equal(
        np.asarray(sensing.edge_mask(jnp.asarray(d), cfg)), depth_noise.edge_mask(d, cfg)
    )


def test_depth_noise_grows_with_the_square_of_depth_and_respects_range():
    n = depth_noise.NoiseConfig(edge_dropout=0.0, hole_rate=0.0)
    cfg = dataclasses.replace(QUIET, depth=n)
    for z in (1.0, 4.0):
        d = jnp.full((200, 200), z)
        out = np.asarray(sensing.noisy_depth(jax.random.key(1), d, cfg))
        assert np.all(out > 0)
        assert np.std(out - z) == pytest.approx(n.sigma_0 + n.sigma_z2 * z**2, rel=0.03)
        assert abs(np.mean(out - z)) < 0.01 * z
    near = np.asarray(sensing.noisy_depth(jax.random.key(1), jnp.full((8, 8), 0.5 * n.min_range), cfg))
    assert not near.any()  # nearer than the minimum range: no return


def test_holes_cover_the_expected_fraction():
    n = depth_noise.NoiseConfig(sigma_0=0.0, sigma_z2=0.0, edge_dropout=0.0, hole_rate=2e-3, hole_size=5)
    cfg = dataclasses.replace(QUIET, depth=n)
    out = np.asarray(sensing.noisy_depth(jax.random.key(2), jnp.full((400, 400), 3.0), cfg))
    expected = 1 - (1 - n.hole_rate) ** (n.hole_size**2)  # a pixel is lost if any seed within 2 px
    assert np.mean(out == 0) == pytest.approx(expected, rel=0.1)


def test_edges_drop_out_and_the_foreground_fattens():
    d = np.full((6, 12), 5.0, np.float32)
    d[:, :6] = 2.0
    fat = np.asarray(sensing.fatten(jnp.asarray(d), 2, 0.3))
    want = d.copy()
    want[:, 6:8] = 2.0  # two background columns take the foreground's depth
    np.testing.assert_array_equal(fat, want)
    n = depth_noise.NoiseConfig(sigma_0=0.0, sigma_z2=0.0, edge_dropout=1.0, hole_rate=0.0)
    out = np.asarray(
        sensing.noisy_depth(jax.random.key(0), jnp.asarray(d), dataclasses.replace(QUIET, depth=n))
    )
    lost = out == 0
    np.testing.assert_array_equal(lost, depth_noise.edge_mask(d, n))


@functools.lru_cache(maxsize=1)
def _state(speeds=(5.0, 6.0)):
    cfg = envlib.EnvConfig(world=envlib.forest.WorldConfig(sparsity=15.0))
    keys = jax.random.split(jax.random.key(3), len(speeds))
    state = closed_loop.reset_episodes(keys, jnp.asarray(speeds), cfg)
    ctrl = jnp.broadcast_to(jnp.linspace(0, 1, 8)[:, None] * jnp.array([2.0, 0.5, 0.0]), (len(speeds), 8, 3))
    step = jax.jit(envlib.step_batch)
    for _ in range(3):  # flying, with a previous plan and a nonzero time
        state = step(state, ctrl)
    return state


def _unbatch(state_B, b):
    return jax.tree.map(lambda a: a[b], state_B)


def test_odometry_errors_in_closed_form():
    state = _unbatch(_state(), 0)
    qs = sensing.quadrotor.read_state(state.data)
    start, goal = np.asarray(state.world.start_x3, np.float64), np.asarray(state.world.goal_x3, np.float64)
    odo = sensing.Odometry(jnp.array([0.02, -0.01, 0.0]), jnp.float32(math.radians(2.0)), jnp.zeros(3))
    seen, _, yaw_err = sensing.sensed_state(state, jax.random.key(0), odo, QUIET)
    t = float(state.metrics.time)
    assert float(yaw_err) == pytest.approx(math.radians(2.0) * t, rel=1e-5)
    pos = start + np.array([1.02, 0.99, 1.0]) * (np.asarray(qs.pos_x3, np.float64) - start)
    yaw = float(sv.yaw_of_quat(qs.quat_x4)) + float(yaw_err)
    c, s = math.cos(yaw), math.sin(yaw)
    to_goal = goal - pos
    pg = np.array([c * to_goal[0] + s * to_goal[1], -s * to_goal[0] + c * to_goal[1], to_goal[2]])
    np.testing.assert_allclose(np.asarray(seen.obs.state_goal_25[sv.PG]), pg, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(seen.data.qpos[0:3]), pos, rtol=1e-5, atol=1e-5)
    assert float(sv.yaw_of_quat(seen.data.qpos[3:7])) == pytest.approx(yaw, abs=1e-5)
    # The previous plan keeps its world meaning: rotated by the yaw error about the vehicle.
    e = float(yaw_err)
    prev = np.asarray(state.obs.prev_ctrl_8x3, np.float64)
    rot = np.array([[math.cos(e), math.sin(e), 0], [-math.sin(e), math.cos(e), 0], [0, 0, 1]])
    np.testing.assert_allclose(np.asarray(seen.obs.prev_ctrl_8x3), prev @ rot.T, rtol=1e-5, atol=1e-5)


def _toward_goal(state_B, key):
    """A probe planner: a straight plan towards the goal it is told of, 2 m long."""
    pg = state_B.obs.state_goal_25[:, sv.PG]
    unit = pg / jnp.linalg.norm(pg, axis=-1, keepdims=True)
    return jnp.linspace(0, 2.0, 8)[None, :, None] * unit[:, None, :]


def test_a_quiet_sensor_is_the_truth_and_a_heading_error_alone_changes_nothing_flown():
    state = _state()
    plain = closed_loop.stateless(_toward_goal)
    wrapped = sensing.realistic(plain, QUIET)
    mem = wrapped.init(state)
    _, got = wrapped.plan(mem, state, jax.random.key(5))
    _, want = plain.plan(plain.init(state), state, jax.random.key(5))
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-5)
    # A constant yaw error: the planner sees the goal turned, the plan is flown turned back.
    turned = (mem[0], mem[1]._replace(yaw_rate=jnp.full((2,), 0.05)))
    _, got = wrapped.plan(turned, state, jax.random.key(5))
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-4)
    # The default profile draws each episode's errors from its world key: the same for every planner.
    a = sensing.realistic(plain).init(state)[1]
    b = sensing.realistic(closed_loop.stateless(lambda s, k: jnp.zeros((2, 8, 3)))).init(state)[1]
    np.testing.assert_array_equal(np.asarray(a.scale_x3), np.asarray(b.scale_x3))
    assert np.all(np.abs(np.asarray(a.scale_x3)) > 0)


def test_realistic_planner_flies_in_the_closed_loop():
    state = _state()
    final, _ = jax.jit(
        lambda s, k: closed_loop.run(sensing.realistic(closed_loop.stateless(_toward_goal)), s, k, 4)
    )(state, jax.random.key(0))
    assert np.all(np.isfinite(np.asarray(final.data.qpos)))
    assert float(final.metrics.time[0]) == pytest.approx(float(state.metrics.time[0]) + 0.4, abs=1e-5)


def test_latency_follows_the_old_plan_until_the_new_one_takes_over():
    base = envlib.EnvConfig()
    assert [dataclasses.replace(base, latency_s=x).latency_ticks for x in (0.0, 0.01, 0.015, 0.02)] == [
        0,
        1,
        2,
        2,
    ]
    with pytest.raises(ValueError, match=r"EnvConfig.latency_s=0.1 must be in \[0, replan_dt=0.1\)"):
        envlib.EnvConfig(latency_s=0.1)
    state = _unbatch(_state(), 0)
    ctrl = jnp.linspace(0, 1, 8)[:, None] * jnp.array([0.0, 3.0, 1.0])  # a turn: a different plan
    lagged = dataclasses.replace(state, cfg=dataclasses.replace(state.cfg, latency_s=0.03))
    step = jax.jit(envlib.step)
    track = jax.jit(controller.track, static_argnums=(5, 6, 7))
    got = step(lagged, ctrl)
    # Reference: track the executing plan 3 ticks from one replan into it, then the new plan from 0.03 s.
    qs = sensing.quadrotor.read_state(state.data)
    yaw0 = sv.yaw_of_quat(qs.quat_x4)
    plan = sv.ego_to_world_points(ctrl, qs.pos_x3, yaw0)
    mx, c = envlib._model(state.cfg.quad), state.cfg
    d, _ = track(mx, state.data, state.plan_8x3, c.replan_dt, yaw0, 3, c.quad, c.control)
    d, _ = track(mx, d, plan, 0.03, yaw0, c.ticks - 3, c.quad, c.control)
    np.testing.assert_allclose(np.asarray(got.data.qpos), np.asarray(d.qpos), atol=1e-6)
    prompt = step(state, ctrl)
    assert float(jnp.linalg.norm(prompt.data.qpos[:3] - got.data.qpos[:3])) > 1e-3  # the lag shows
    d0, _ = track(mx, state.data, plan, 0.0, yaw0, c.ticks, c.quad, c.control)
    np.testing.assert_allclose(np.asarray(prompt.data.qpos), np.asarray(d0.qpos), atol=1e-6)
