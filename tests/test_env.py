"""The batched environment: observation layout, ego-frame plans, collision, success, timeout, resets."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import depth, env, forest
from fpjax import bernstein as bz
from fpjax import statevec as sv
from fpjax.base import geometry as geo

CFG = env.EnvConfig()
AUTO = env.EnvConfig(auto_reset=True, max_time=0.2)
STEP = jax.jit(env.step)
RESET = jax.jit(env.reset, static_argnums=1)


def _goto(obs: env.Obs, speed=3.0):
    """Plan (ego frame) toward the goal at `speed`, stopping on it: a constrained least-squares fit."""
    s = obs.state_goal_25
    v0, a0, pg = s[geo.V0], s[geo.A0], s[geo.PG]
    t = jnp.linspace(0.05, bz.HORIZON_S, 32)
    dist = jnp.linalg.norm(pg)
    path = (pg / dist)[None] * jnp.minimum(speed * t, dist)[:, None]
    zero = jnp.zeros(3)
    return bz.full_points(zero, v0, a0, bz.fit_free_points(t, path, zero, v0, a0))


def _world(goal, trees=None):
    return forest.from_arrays([0.0, 0.0, 1.5], goal, trees_Nx3=trees or [[1e4, 1e4, 0.1]])


def test_reset_observation_layout_and_batch():
    states = env.reset_batch(jax.random.split(jax.random.PRNGKey(0), 2), CFG)
    obs = states.obs
    assert obs.depth_HxW.shape == (2, 96, 160) and obs.depth_HxW.dtype == jnp.float32
    assert obs.state_goal_25.shape == (2, geo.DIM)
    s = np.asarray(obs.state_goal_25)
    np.testing.assert_allclose(s[:, geo.P0], 0.0)
    np.testing.assert_allclose(s[:, geo.V0], 0.0, atol=1e-6)
    np.testing.assert_allclose(s[:, geo.Q], [[1, 0, 0, 0]] * 2, atol=1e-6)
    np.testing.assert_allclose(s[:, geo.PG], [[CFG.world.route_length, 0, 0]] * 2, atol=1e-4)
    assert np.all((obs.speed_cmd >= 3.0) & (obs.speed_cmd <= 8.0))
    assert not np.any(obs.prev_valid) and not np.any(states.status.done)
    assert not np.allclose(states.world.trees_Nx3[0], states.world.trees_Nx3[1])
    w0 = jax.tree.map(lambda x: x[0], states.world)
    render = jax.jit(depth.render_body, static_argnums=3)
    img = render(w0, w0.start_x3, jnp.array([1.0, 0, 0, 0]), CFG.camera)
    np.testing.assert_allclose(np.asarray(obs.depth_HxW[0]), np.asarray(img), atol=1e-5)
    assert (np.asarray(img) > 0).mean() > 0.3  # ground and trunks in view


def test_ego_frame_plan_reaches_goal_with_success():
    # Goal along +y, so the start heading is +90 deg: ego-frame plans must come out rotated.
    state = RESET(jax.random.PRNGKey(1), CFG, world=_world([0.0, 6.0, 1.5]))
    assert float(sv.yaw_of_quat(state.data.qpos[3:7])) == pytest.approx(np.pi / 2, abs=1e-5)
    for _ in range(40):
        state = STEP(state, _goto(state.obs))
        if bool(state.status.done):
            break
    pos = np.asarray(state.data.qpos[:3])
    assert bool(state.status.success) and not bool(state.status.collision)
    assert np.linalg.norm(pos - [0.0, 6.0, 1.5]) < CFG.goal_radius and abs(pos[0]) < 0.2
    m = state.metrics
    assert float(m.path_length) == pytest.approx(5.0, abs=0.6)  # 6 m less the 1 m goal radius
    assert float(m.progress) > 0.8 and float(m.max_speed) > 2.0
    # The observed velocity is in the ego frame: forward, not along world y.
    s = np.asarray(state.obs.state_goal_25)
    assert s[geo.V0][0] > 0.5 and abs(s[geo.V0][1]) < 0.2
    np.testing.assert_allclose(s[geo.PG], [6.0 - pos[1], pos[0], 0.0], atol=0.1)
    assert bool(state.obs.prev_valid)


def test_trunk_collision_flags_and_freezes_the_world():
    state = RESET(jax.random.PRNGKey(2), CFG, world=_world([10.0, 0.0, 1.5], [[4.0, 0.0, 0.3]]))
    for _ in range(40):
        state = STEP(state, _goto(state.obs, speed=5.0))
        if bool(state.status.done):
            break
    assert bool(state.status.collision) and not bool(state.status.success)
    x = float(state.data.qpos[0])
    assert 3.2 < x < 4.0  # stopped being simulated near the trunk surface less the drone radius
    assert float(state.metrics.min_clearance) < CFG.drone_radius
    assert not bool(state.status.ground_hit)  # the trunk, not the ground
    frozen = STEP(state, _goto(state.obs, speed=5.0))
    for a, b in zip(jax.tree.leaves(frozen), jax.tree.leaves(state), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_flying_into_the_ground_is_a_ground_hit():
    # A goal 2 m below the ground, 6 m ahead: the drone descends into the ground plane, no trunk near.
    state = RESET(jax.random.PRNGKey(5), CFG, world=_world([6.0, 0.0, -2.0]))
    for _ in range(40):
        state = STEP(state, _goto(state.obs, speed=4.0))
        if bool(state.status.done):
            break
    st = state.status
    assert bool(st.collision) and bool(st.ground_hit) and not bool(st.success)
    assert float(state.data.qpos[2]) < CFG.drone_radius + 0.05  # stopped at the ground, not above it
    assert float(state.metrics.min_clearance) > 1.0  # the lone trunk is far away


def test_leaving_the_world_ends_the_episode_as_a_failure():
    # The goal lies 20 m behind the world's x = 0 edge: flying to it crosses the 5 m margin first.
    state = RESET(jax.random.PRNGKey(4), CFG, world=_world([-20.0, 0.0, 1.5]))
    for _ in range(60):
        state = STEP(state, _goto(state.obs, speed=5.0))
        if bool(state.status.done):
            break
    st = state.status
    assert bool(st.out_of_bounds) and bool(st.done) and not bool(st.success | st.collision | st.timeout)
    assert float(state.data.qpos[0]) < -CFG.bounds_margin


def test_receding_horizon_tracking_at_5ms():
    """Closed loop through env.step: a fresh plan every 0.1 s, fitted to a 5 m/s S-curve."""
    state = RESET(jax.random.PRNGKey(3), CFG, world=_world([40.0, 0.0, 1.5]))

    def ref(t):  # world frame; speed ramps to 5 m/s, then a lateral weave
        x = 5.0 * (t - 0.5 * (1 - jnp.exp(-t / 0.5)))
        return jnp.stack([x, 0.8 * jnp.sin(0.8 * t) ** 2, 1.5 + 0.0 * t], -1)

    @jax.jit
    def plan(state, t_now):
        s, qs = state.obs.state_goal_25, state.data.qpos
        tt = jnp.linspace(0.05, bz.HORIZON_S, 32)
        path = sv.world_to_ego_points(ref(t_now + tt), qs[:3], sv.yaw_of_quat(qs[3:7]))
        zero = jnp.zeros(3)
        v0, a0 = s[geo.V0], s[geo.A0]
        return bz.full_points(zero, v0, a0, bz.fit_free_points(tt, path, zero, v0, a0))

    errs, speeds = [], []
    for k in range(40):
        state = STEP(state, plan(state, 0.1 * k))
        errs.append(np.linalg.norm(np.asarray(state.data.qpos[:3]) - np.asarray(ref(0.1 * (k + 1)))))
        speeds.append(np.linalg.norm(np.asarray(state.data.qvel[:3])))
    assert max(speeds) > 4.5 and not bool(state.status.done)
    assert np.sqrt(np.mean(np.square(errs))) < 0.15


def test_auto_reset_and_timeout():
    keys = jax.random.split(jax.random.PRNGKey(4), 2)
    state = env.reset_batch(keys, AUTO)
    hold = jnp.zeros((2, 8, 3))
    s1 = env.step_batch(state, hold)
    assert not np.any(s1.status.done)
    s2 = env.step_batch(s1, hold)  # 0.2 s: time is up
    assert np.all(s2.status.timeout & s2.status.done) and not np.any(s2.status.collision)
    np.testing.assert_allclose(np.asarray(s2.metrics.time), 0.2, atol=1e-5)  # the finished episode's
    np.testing.assert_array_equal(np.asarray(s2.episode), [1, 1])
    assert not np.allclose(s2.world.trees_Nx3, state.world.trees_Nx3)  # a new forest
    np.testing.assert_allclose(np.asarray(s2.data.qpos[:, :3]), np.asarray(s2.world.start_x3), atol=1e-6)
    assert not np.any(s2.obs.prev_valid)
    s3 = env.step_batch(s2, hold)  # bookkeeping restarts with the new episode
    assert not np.any(s3.status.done)
    np.testing.assert_allclose(np.asarray(s3.metrics.time), 0.1, atol=1e-5)


def test_auto_reset_draws_from_the_states_speed_range_in_one_program():
    """A state's speed range is data: auto-reset's new episodes draw from it, and states of another
    range step in the program already compiled (the aggregation rounds' shared chunk)."""
    keys = jax.random.split(jax.random.PRNGKey(5), 64)
    step = jax.jit(jax.vmap(env.step))
    hold = jnp.zeros((64, 8, 3))
    for lo, hi in ((3.0, 4.0), (7.0, 9.0)):
        state = env.reset_batch(keys, AUTO, (lo, hi))
        speeds = [np.asarray(state.speed_cmd)]
        for _ in range(4):  # two episodes end (0.2 s each): two fresh draws per slot
            state = step(state, hold)
            speeds.append(np.asarray(state.speed_cmd))
        v = np.concatenate(speeds)
        assert lo <= v.min() and v.max() <= hi and v.max() - v.min() > 0.5 * (hi - lo)
        np.testing.assert_array_equal(np.asarray(state.episode), 2)
    assert step._cache_size() == 1
    default = np.asarray(env.reset_batch(keys, AUTO).speed_cmd)  # the config's 3-8 m/s
    assert 3.0 <= default.min() and default.max() <= 8.0 and default.max() > 6.0


def test_bad_config_names_field_and_value():
    with pytest.raises(ValueError, match="replan_dt=0.105"):
        env.EnvConfig(replan_dt=0.105)
    with pytest.raises(ValueError, match=r"speed_range=\(5.0, 3.0\)"):
        env.EnvConfig(speed_range=(5.0, 3.0))
    with pytest.raises(ValueError, match="sparsity=-1"):
        dataclasses.replace(CFG, world=forest.WorldConfig(sparsity=-1))


def test_state_goal_vector_is_in_the_yaw_only_ego_frame():
    from scipy.spatial.transform import Rotation

    yaw, pitch, roll = 2.0, 0.3, -0.2
    xyzw = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_quat()
    q = jnp.asarray(np.roll(xyzw, 1), jnp.float32)  # wxyz
    p, v, goal = jnp.array([1.0, 2.0, 1.5]), jnp.array([3.0, -1.0, 0.5]), jnp.array([10.0, 5.0, 2.0])
    s = np.asarray(sv.build(p, v, v * 0.5, v * 0.1, q, goal))
    rz = Rotation.from_euler("Z", yaw)
    np.testing.assert_allclose(s[geo.V0], rz.inv().apply(np.asarray(v)), atol=1e-5)
    np.testing.assert_allclose(s[geo.PG], rz.inv().apply(np.asarray(goal - p)), atol=1e-5)
    w, x, y, z = s[geo.Q]
    np.testing.assert_allclose(
        Rotation.from_quat([x, y, z, w]).as_euler("ZYX"), [0.0, pitch, roll], atol=1e-5
    )
    # Points agree with fpjax.bernstein's ego transform and round-trip.
    pts = jnp.asarray(np.random.default_rng(0).normal(size=(8, 3)), jnp.float32)
    ego = sv.world_to_ego_points(pts, p, jnp.float32(yaw))
    np.testing.assert_allclose(ego, bz.to_ego_frame(pts, p, yaw), atol=1e-5)
    np.testing.assert_allclose(sv.ego_to_world_points(ego, p, jnp.float32(yaw)), pts, atol=1e-5)


def test_a_batch_of_one_world_observes_what_its_camera_sees():
    """vmap(step) over a single world, jitted, renders the depth of the pose it reached (XLA's CPU
    compiler once fused the render into the physics step there and dropped obstacles from it)."""
    state = env.reset_batch(jax.random.split(jax.random.PRNGKey(3), 1), CFG)
    step = jax.jit(jax.vmap(env.step))
    render = jax.jit(depth.render_body, static_argnums=3)
    w0 = jax.tree.map(lambda x: x[0], state.world)
    for _ in range(3):
        state = step(state, jax.vmap(_goto)(state.obs))
        qpos = np.asarray(state.data.qpos[0])
        want = np.asarray(render(w0, jnp.asarray(qpos[:3]), jnp.asarray(qpos[3:7]), CFG.camera))
        got = np.asarray(state.obs.depth_HxW[0])
        assert (want > 0).mean() > 0.3
        assert np.mean(np.abs(got - want) > 1e-2) < 1e-3  # rounding may move a silhouette pixel
