"""envs.visibility: the obstacles the depth camera could see, against float64 ray casting in numpy;
the sensing-limited expert plans only around those."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import camera, closed_loop, expert, forest, label_gap, quadrotor, visibility
from envs import env as envlib
from fpjax import bernstein as bz
from fpjax import statevec as sv

CAM = camera.CameraConfig()


def _rays(cam: camera.CameraConfig, widen_deg: float, n_u: int, n_v: int) -> np.ndarray:
    """Camera-frame rays (1, -u, -v) over the field of view widened by widen_deg on each side."""
    tu = math.tan(math.radians(cam.hfov_deg / 2 + widen_deg))
    tv = math.tan(math.radians(cam.vfov_deg / 2 + widen_deg))
    u, v = np.meshgrid(np.linspace(-tu, tu, n_u), np.linspace(-tv, tv, n_v))
    return np.stack([np.ones_like(u), -u, -v], -1).reshape(-1, 3)


def _trees_hit(trees_Nx3, tree_h, cam_pos, cam_R, rays_Px3, max_depth) -> np.ndarray:
    """Which vertical cylinders some ray meets within z-depth max_depth, other trunks and the ground
    ignored (float64)."""
    d = rays_Px3 @ cam_R.T  # world frame; forward component 1 in the camera frame: t is z-depth
    hit = np.zeros(len(trees_Nx3), bool)
    for i, (x, y, r) in enumerate(trees_Nx3):
        ox, oy = cam_pos[0] - x, cam_pos[1] - y
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = 2 * (ox * d[:, 0] + oy * d[:, 1])
        c = ox**2 + oy**2 - r**2
        disc = b * b - 4 * a * c
        ok = disc >= 0
        t = (-b - np.sqrt(np.where(ok, disc, 0.0))) / (2 * a)
        z = cam_pos[2] + t * d[:, 2]
        hit[i] = np.any(ok & (t > 0) & (t <= max_depth) & (z >= 0) & (z <= tree_h))
    return hit


@pytest.mark.parametrize("yaw,pitch", [(0.0, 0.0), (0.7, 0.0), (-2.0, 0.25), (2.8, -0.2)])
def test_seen_trunks_are_the_ones_the_camera_can_hit(yaw, pitch):
    world = forest.generate(jax.random.key(3), forest.WorldConfig(sparsity=10.0))
    pos = np.array([20.0, 0.5, 1.5])
    # yaw, then pitch about the body y axis (positive: nose down)
    quat = sv.quat_mul(sv.yaw_quat(yaw), jnp.array([math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0]))
    near_m = 1.0
    trees_seen, _, _ = visibility.seen_masks(world, jnp.asarray(pos), quat, CAM, near_m)
    trees_seen = np.asarray(trees_seen)
    valid = np.asarray(world.tree_valid_N)
    trees = np.asarray(world.trees_Nx3, np.float64)
    cam_pos, cam_R = (np.asarray(a, np.float64) for a in camera.camera_pose(jnp.asarray(pos), quat, CAM))
    near = np.hypot(trees[:, 0] - pos[0], trees[:, 1] - pos[1]) - trees[:, 2] <= near_m
    h = float(world.tree_h)
    # Sound: every trunk some pixel ray meets within range is seen (4 rays per pixel each way).
    hit = _trees_hit(trees, h, cam_pos, cam_R, _rays(CAM, 0.0, 4 * CAM.width, 4 * CAM.height), CAM.max_range)
    missed = np.flatnonzero(valid & hit & ~trees_seen)
    assert missed.size == 0, trees[missed]
    # Tight: a trunk seen and not beside the drone is hit by a camera 1 degree wider and 0.3 m deeper.
    wide = _trees_hit(
        trees, h, cam_pos, cam_R, _rays(CAM, 1.0, 4 * CAM.width, 4 * CAM.height), CAM.max_range + 0.3
    )
    extra = np.flatnonzero(valid & trees_seen & ~near & ~wide)
    assert extra.size == 0, trees[extra]
    assert np.any(valid & ~trees_seen) and np.any(valid & hit)  # the scene holds both kinds
    assert np.all(trees_seen[valid & near])  # beside the drone: kept out of view too
    assert not np.any(trees_seen[~valid])  # padding stays padding


def _world(trees):
    far_box = jnp.full((1, 3), forest.FAR, jnp.float32)
    return forest.World(jnp.asarray(trees, jnp.float32), jnp.ones(len(trees), bool), jnp.float32(8.0),
                        far_box, jnp.zeros((1, 3)), jnp.zeros(1), jnp.zeros(1, bool),
                        jnp.array([0.0, 0.0, 1.5]), jnp.array([40.0, 0.0, 1.5]))  # fmt: skip


def _lateral_clearance(ctrl_8x3, tree):
    pos = np.asarray(bz.position(ctrl_8x3, np.linspace(0, bz.HORIZON_S, 200)))
    return float(np.min(np.hypot(pos[:, 0] - tree[0], pos[:, 1] - tree[1])) - tree[2])


def test_the_limited_expert_ignores_a_trunk_beyond_range_and_dodges_it_in_range():
    p0, v0, a0, level = jnp.array([0.0, 0.0, 1.5]), jnp.array([8.0, 0.0, 0.0]), jnp.zeros(3), sv.yaw_quat(0.0)

    cfg = expert.ExpertConfig()  # sensing_limited acts in expert_plan_batch: here seen_world does it

    @jax.jit
    def plan8(world):
        keys = jax.random.split(jax.random.key(1), 8)
        return jax.vmap(
            lambda k: expert.plan(world, p0, v0, a0, world.goal_x3, 8.0, jnp.zeros((8, 3)), False, k, cfg)
        )(keys)[0]

    def plans(tree, limited):
        world = _world([tree])
        return plan8(visibility.seen_world(world, p0, level, CAM, 1.0) if limited else world)

    far, close = (9.0, 0.0, 0.3), (4.5, 0.0, 0.3)
    safe = cfg.drone_radius
    # The privileged expert swerves around the trunk 9 m ahead, the limited one cannot know of it:
    # it keeps the straight line through the trunk. Both swerve once it is 4.5 m ahead, in view.
    assert min(_lateral_clearance(c, far) for c in plans(far, False)) > safe
    assert max(_lateral_clearance(c, far) for c in plans(far, True)) < 0.0
    for limited in (False, True):
        assert min(_lateral_clearance(c, close) for c in plans(close, limited)) > safe
    # Beside the drone, out of the field of view: kept within near_m, dropped beyond it.
    seen = lambda tree: bool(visibility.seen_masks(_world([tree]), p0, level, CAM, 1.0)[0][0])  # noqa: E731
    assert seen((0.0, 1.1, 0.2)) and not seen((0.0, 1.5, 0.2)) and not seen((-4.0, 0.0, 0.3))


def test_expert_plan_batch_plans_on_the_seen_world_only():
    cfg = envlib.EnvConfig(world=forest.WorldConfig(sparsity=10.0, route_length=12.0))
    state = closed_loop.reset_episodes(
        jax.random.split(jax.random.key(0), 3), jnp.array([4.0, 6.0, 8.0]), cfg
    )
    key, limited = jax.random.key(5), expert.ExpertConfig(sensing_limited=True)

    @jax.jit
    def both(state, key):
        got, _ = closed_loop.expert_plan_batch(state, key, limited)
        # The unlimited expert on worlds already reduced to what was seen plans the same.
        qs = jax.vmap(quadrotor.read_state)(state.data)
        seen = jax.vmap(lambda w, p, q: visibility.seen_world(w, p, q, cfg.camera, limited.near_m))(
            state.world, qs.pos_x3, qs.quat_x4
        )
        want, _ = closed_loop.expert_plan_batch(
            dataclasses.replace(state, world=seen), key, expert.ExpertConfig()
        )
        return got, want, seen.tree_valid_N

    got, want, seen_valid = both(state, key)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    assert np.all(np.isfinite(np.asarray(got)))
    n_seen, n_all = int(jnp.sum(seen_valid)), int(jnp.sum(state.world.tree_valid_N))
    assert 0 < n_seen < n_all


def test_label_gap_counts_the_replans_whose_label_dodges_an_unseen_trunk():
    cfg = envlib.EnvConfig()
    clear = _world([(30.0, 9.0, 0.3)])  # far off the route: neither plan cares
    hidden = _world([(7.5, 0.0, 0.3)])  # on the route, beyond the camera's range from the start
    states = [envlib.reset(jax.random.key(i), cfg, world=w) for i, w in enumerate((clear, hidden))]
    state = jax.tree.map(lambda *a: jnp.stack(a), *states)
    speeds = jnp.array([8.0, 8.0])
    state = dataclasses.replace(state, speed_cmd=speeds, obs=state.obs._replace(speed_cmd=speeds))
    gap, live = jax.jit(lambda s, k: label_gap.gaps(s, k, expert.ExpertConfig(), 8))(state, jax.random.key(0))
    gap, live = np.asarray(gap), np.asarray(live)
    assert live.all() and np.all(gap[:, 0] == 0.0) and gap[:, 1].max() > 0.3
    rows = label_gap.summary(gap, live, np.asarray(speeds), (8.0,), 0.3)
    differ = gap[:, 1] > 0.3
    assert rows["8"]["replans"] == 16 and rows["8"]["differ_fraction"] == pytest.approx(differ.sum() / 16)
    assert rows["8"]["mean_gap_m_where_differ"] == pytest.approx(float(gap[differ, 1].mean()))
