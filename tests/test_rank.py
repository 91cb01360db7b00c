"""train.rank: K FlowPilot plans ranked on the depth image, against float64 geometry of the scene."""

import jax
import jax.numpy as jnp
import numpy as np

from envs import camera, depth, forest
from envs import env as envlib
from fpjax import bernstein as bz
from fpjax.base import geometry as geo
from train import rank

CAM = camera.CameraConfig()
T = bz.HORIZON_S
LEVEL = jnp.array([1.0, 0.0, 0.0, 0.0])
TRUNK = np.array([3.0, 0.0, 0.25])  # x, y, radius in the ego frame; the drone at the origin, 1.5 m up


def _line(end_x3):
    """Control points evenly spaced from the origin to `end`: constant velocity end / T."""
    return np.linspace(np.zeros(3), np.asarray(end_x3, np.float64), 8)


def _state_goal(v_x3):
    s = np.zeros(25, np.float32)
    s[geo.V0], s[geo.Q], s[geo.PG] = v_x3, [1.0, 0.0, 0.0, 0.0], [30.0, 0.0, 0.0]
    return s


def _clearance(ctrl_8x3):
    """Least float64 distance of the plan's path (dense samples) to the trunk's surface, m."""
    t = np.linspace(0.0, T, 400)
    n = 7
    k = np.arange(n + 1)
    binom = np.array([1, 7, 21, 35, 35, 21, 7, 1], np.float64)
    u = (t / T)[:, None]
    basis = binom * u**k * (1 - u) ** (n - k)
    path = basis @ np.asarray(ctrl_8x3, np.float64)
    return float(np.min(np.hypot(path[:, 0] - TRUNK[0], path[:, 1] - TRUNK[1]) - TRUNK[2]))


def test_rank_flies_the_sample_the_image_clears():
    straight, left, right = _line([6.4, 0.0, 0.0]), _line([5.6, 2.4, 0.0]), _line([5.6, -2.4, 0.0])
    # The geometry itself: the straight plan passes through the trunk, the others clear it by > 0.4 m.
    assert _clearance(straight) < 0.0 and min(_clearance(left), _clearance(right)) > 0.4
    trunk_world = forest.from_arrays([0, 0, 1.5], [40, 0, 1.5], trees_Nx3=[TRUNK])
    empty_world = forest.from_arrays([0, 0, 1.5], [40, 0, 1.5], trees_Nx3=[[30.0, 30.0, 0.1]])
    render = jax.jit(lambda w: depth.render_body(w, jnp.array([0.0, 0.0, 1.5]), LEVEL, CAM))
    img = np.stack([np.asarray(render(trunk_world)), np.asarray(render(empty_world))])
    # World 0 sees the trunk; world 1 sees nothing, so the straight plan (most progress) is best there.
    # Orders differ between the worlds so that a mixed-up sample or world axis picks the wrong one.
    ctrl = np.stack([[straight, left, right], [left, straight, right]]).astype(np.float32)
    v = np.array([4.0, 0.0, 0.0], np.float32)
    obs = envlib.Obs(
        depth_HxW=jnp.asarray(img),
        state_goal_25=jnp.asarray(np.stack([_state_goal(v)] * 2)),
        speed_cmd=jnp.full((2,), 4.0),
        prev_ctrl_8x3=jnp.zeros((2, 8, 3)),
        prev_valid=jnp.zeros((2,), bool),
    )
    chosen, best, cost = jax.jit(lambda c, o: rank.rank(c, o, CAM))(jnp.asarray(ctrl), obs)
    best = np.asarray(best)
    assert best[0] in (1, 2) and best[1] == 1, (best, np.asarray(cost))
    np.testing.assert_array_equal(np.asarray(chosen), ctrl[np.arange(2), best])
    assert _clearance(np.asarray(chosen)[0]) > 0.4
