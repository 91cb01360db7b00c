"""envs.env.plan_future and envs.aggregate: the labelled plan's own future depth, the mixture's coin,
and the records' labels (the expert's plan from the visited state)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs import aggregate, camera, closed_loop, forest, quadrotor
from envs import env as envlib
from envs import expert as expertlib
from fpjax import bernstein as bz
from fpjax import statevec as sv
from tests.test_depth import _mj_depth

# A small forest keeps the expert's and the renderer's work (and the compile) small on a CPU.
WORLD = forest.WorldConfig(sparsity=12.0, length=24.0, width=10.0, route_length=20.0)
ENV = envlib.EnvConfig(world=WORLD, auto_reset=True, speed_range=(3.0, 5.0))
ECFG = expertlib.ExpertConfig()


def _hover(state, key):  # a "policy" unlike the expert: every control point at the current position
    return jnp.zeros(state.speed_cmd.shape + (8, 3))


@pytest.fixture(scope="module")
def states():
    return envlib.reset_batch(jax.random.split(jax.random.key(3), 2), ENV)


def test_plan_future_flies_the_plan_open_loop_and_renders_where_it_went(states):
    ctrl, _ = closed_loop.expert_plan_batch(states, jax.random.key(0), ECFG)
    s0 = jax.tree.map(lambda a: a[0], states)
    frames, pos, quat = jax.device_get(jax.jit(lambda s, c: envlib.plan_future(s, c, 8, 2))(s0, ctrl[0]))
    assert frames.shape == (8, *s0.obs.depth_HxW.shape) and pos.shape == (8, 3)
    qs = quadrotor.read_state(s0.data)
    plan_w = np.asarray(sv.ego_to_world_points(ctrl[0], qs.pos_x3, sv.yaw_of_quat(qs.quat_x4)))
    ref = np.asarray(bz.position(jnp.asarray(plan_w), 0.2 * np.arange(1, 9), ENV.horizon_s))
    # The controller tracks the plan from hover: within a few centimetres at 3-5 m/s.
    assert np.max(np.linalg.norm(pos - ref, axis=-1)) < 0.15, np.linalg.norm(pos - ref, axis=-1)
    assert np.linalg.norm(pos[-1] - pos[0]) > 1.0  # and it went somewhere
    # Frame k is the camera's view at the branch's pose k: MuJoCo's ray caster from that pose agrees.
    world = jax.device_get(s0.world)
    model = mujoco.MjModel.from_xml_string(forest.to_mjcf(world))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    for k in (3, 7):
        cam_p, cam_r = (
            np.asarray(a) for a in camera.camera_pose(jnp.asarray(pos[k]), jnp.asarray(quat[k]), ENV.camera)
        )
        ref, _ = _mj_depth(model, data, cam_p, cam_r, ENV.camera)
        assert np.mean((frames[k] > 0) == (ref > 0)) > 0.99
        both = (frames[k] > 0) & (ref > 0)
        assert np.abs(frames[k] - ref)[both].max() < 1e-2
    assert np.mean(np.abs(frames[-1] - np.asarray(s0.obs.depth_HxW)) > 0.05) > 0.05  # the view moved
    with pytest.raises(ValueError, match="past the plan"):
        envlib.plan_future(s0, ctrl[0], 9, 2)


_expert = jax.jit(closed_loop.expert_plan_batch, static_argnums=2)
_step = jax.jit(jax.vmap(envlib.step))
N, EVERY = 2, 2  # labelled states per chunk, replans between them: one compiled chunk for every test


@pytest.fixture(scope="module")
def chunk():
    planner = closed_loop.stateless(_hover)
    fn = aggregate.make_chunk_fn(planner, ECFG, EVERY, 2, N)
    return lambda state, key, beta: jax.device_get(fn(planner.consts, (), state, key, beta))


def _sample_keys(key):
    """(label key, keys of the replans after the first) of each sample, as envs.aggregate splits them."""
    out = []
    for k in jax.random.split(key, N):
        k_label, _, k_rest = jax.random.split(k, 3)
        out.append((k_label, [jax.random.split(r, 3)[0] for r in jax.random.split(k_rest, EVERY - 1)]))
    return out


def test_records_label_the_visited_state_with_the_experts_plan_and_its_future(states, chunk):
    key = jax.random.key(5)
    (_, end), rec = chunk(states, key, 0.0)
    # Sample 0 is the reset state: its label is the expert's plan there (the same key as the chunk's).
    ctrl, info = _expert(states, _sample_keys(key)[0][0], ECFG)
    np.testing.assert_allclose(rec["label_free"][0], np.asarray(ctrl[:, bz.NUM_FIXED :]), atol=1e-5)
    np.testing.assert_array_equal(rec["keep"][0], np.asarray(info["feasible"]))
    np.testing.assert_array_equal(rec["depth"][0][:, 0], np.asarray(states.obs.depth_HxW))
    np.testing.assert_array_equal(rec["state_goal"][0], np.asarray(states.obs.state_goal_25))
    future = jax.jit(jax.vmap(lambda s, c: envlib.plan_future(s, c, 8, 2)[0]))(states, ctrl)
    np.testing.assert_allclose(
        rec["depth"][0][:, 1:], np.asarray(future), atol=1e-3
    )  # jit vs jit, fused apart
    # beta = 0: the hovering policy flew every replan, so the vehicle barely moved: the future frames
    # are the expert plan's, not the path flown.
    assert rec["expert_replans"].sum() == 0
    moved = np.linalg.norm(np.asarray(end.data.qpos[:, :3] - states.data.qpos[:, :3]), axis=-1)
    assert np.all(moved < 0.5), moved
    assert np.mean(np.abs(rec["depth"][1][:, 0] - rec["depth"][0][:, 2]) > 0.05) > 0.05


def test_beta_sets_who_flies(states, chunk):
    key = jax.random.key(5)
    (_, end), rec = chunk(states, key, 1.0)
    assert int(rec["expert_replans"].sum()) == N * EVERY * 2  # every replan of both worlds
    ref = states
    for k_label, rest in _sample_keys(key):  # beta = 1 is the expert's own flight, replan for replan
        for k in [k_label, *rest]:
            ref = _step(ref, _expert(ref, k, ECFG)[0])
    np.testing.assert_allclose(np.asarray(end.data.qpos), np.asarray(ref.data.qpos), atol=1e-4)
    (_, _), rec_half = chunk(states, jax.random.key(0), 0.5)
    assert 0 < int(rec_half["expert_replans"].sum()) < N * EVERY * 2
