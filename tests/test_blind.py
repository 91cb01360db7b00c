"""envs.baselines.blind: the camera-blind floor flies the YOPO-style lattice from the state alone, so
it reaches the goal of an empty route, hits a trunk on the route that the YOPO-style planner (same
lattice, the real image) flies around, and never reads a pixel of the depth image."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import closed_loop, forest
from envs import env as envlib
from envs.baselines import blind, yopo

START, GOAL = [2.0, 0.0, 1.5], [22.0, 0.0, 1.5]
TRUNK = forest.from_arrays(START, GOAL, trees_Nx3=[[10.0, 0.0, 0.3]])  # a trunk on the straight route
OPEN = forest.from_arrays(START, GOAL, trees_Nx3=[[10.0, 6.0, 0.3]])  # the same trunk 6 m aside


def _no_image(planner):
    """The planner fed a NaN depth image: any use of a pixel would make its plan NaN."""

    def plan(memory, state, key):
        obs = state.obs._replace(depth_HxW=jnp.full_like(state.obs.depth_HxW, jnp.nan))
        return planner.plan(memory, dataclasses.replace(state, obs=obs), key)

    return closed_loop.Planner(planner.init, plan)


def _fly(planner, world, speed=4.0, steps=90):
    ecfg = envlib.EnvConfig(world=forest.WorldConfig(length=24.0, route_length=20.0), max_time=steps / 10)
    state = jax.vmap(lambda k: envlib.reset(k, ecfg, world=world))(jax.random.split(jax.random.key(0), 1))
    state = dataclasses.replace(state, speed_cmd=jnp.full((1,), speed), obs=state.obs._replace(
        speed_cmd=jnp.full((1,), speed)))  # fmt: skip
    final, trace = jax.jit(lambda s, k: closed_loop.run(planner, s, k, steps, record=True))(
        state, jax.random.key(1)
    )
    return closed_loop.episode_metrics(final, np.full(1, speed)), trace


@pytest.mark.slow
def test_blind_reaches_an_open_goal_hits_the_trunk_yopo_avoids_and_never_reads_the_image():
    open_run, trace = _fly(_no_image(blind.planner()), OPEN)
    assert np.isfinite(np.asarray(trace["ctrl_ego"])).all()
    assert open_run["success"][0] and not open_run["collision"][0]
    hit, trace = _fly(_no_image(blind.planner()), TRUNK)
    assert hit["collision"][0] and not hit["success"][0]
    # It struck the trunk itself: the last position lies within trunk radius + arm of its axis.
    pos = np.asarray(trace["pos"])[:, 0]
    end = pos[np.argmax(np.asarray(trace["done"])[:, 0])]
    assert np.hypot(end[0] - 10.0, end[1]) < 0.3 + 0.5 and abs(end[1]) < 0.6
    seeing, _ = _fly(yopo.planner(), TRUNK)
    assert seeing["success"][0] and not seeing["collision"][0]


def test_blind_plan_is_yopo_on_an_empty_image():
    """One replan equals the YOPO-style planner's on an image with no return, whatever the real
    image holds; and differs from YOPO's on an image with a trunk straight ahead."""
    cam = envlib.EnvConfig().camera
    s = jnp.zeros(25).at[3].set(4.0).at[12].set(1.0).at[16].set(20.0)  # v0 = 4 m/s along x, q = 1, goal 20 m
    speed, prev, valid = jnp.float32(4.0), jnp.zeros((8, 3)), jnp.array(False)
    ctrl, _ = blind.plan_one(s, speed, prev, valid, yopo.YopoConfig(), cam)
    empty = jnp.zeros((cam.height, cam.width))
    ref, _ = yopo.plan_one(empty, s, speed, prev, valid, yopo.YopoConfig(), cam)
    np.testing.assert_array_equal(np.asarray(ctrl), np.asarray(ref))
    wall = empty.at[:, cam.width // 2 - 20 : cam.width // 2 + 20].set(3.0)  # a trunk 3 m ahead
    seen, _ = yopo.plan_one(wall, s, speed, prev, valid, yopo.YopoConfig(), cam)
    assert np.abs(np.asarray(seen) - np.asarray(ctrl)).max() > 0.3
    assert abs(float(ctrl[-1, 1])) < 1e-3  # blind ends on the axis toward the goal
