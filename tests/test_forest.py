"""Procedural worlds: density, spacing, free start/goal, indoor layout, collision geometry."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import forest


@functools.cache
def _batch(cfg: forest.WorldConfig, n: int = 16, seed: int = 0):
    gen = jax.jit(jax.vmap(lambda k: forest.generate(k, cfg)))
    return jax.tree.map(np.asarray, gen(jax.random.split(jax.random.PRNGKey(seed), n)))


@pytest.mark.parametrize(
    "kwargs,field,value",
    [
        ({"sparsity": -10.0}, "sparsity", -10.0),
        ({"route_length": 80.0}, "route_length", 80.0),
        ({"radius_min": -0.1}, "radius_min", -0.1),
        ({"layout": "city"}, "layout", "'city'"),
    ],
)
def test_bad_config_names_field_and_value(kwargs, field, value):
    with pytest.raises(ValueError, match=rf"{field}={value}"):
        forest.WorldConfig(**kwargs)


@pytest.mark.parametrize("sparsity", [10.0, 15.0])
def test_forest_density_spacing_and_bounds(sparsity):
    cfg = forest.WorldConfig(sparsity=sparsity)
    w = _batch(cfg)
    area = cfg.length * cfg.width
    counts = w.tree_valid_N.sum(axis=1)
    # One tree per `sparsity` m^2: Matern thinning from 3x candidates reaches the target count.
    assert counts.min() >= 0.95 * area / sparsity
    for b in range(counts.shape[0]):
        trees = w.trees_Nx3[b][w.tree_valid_N[b]]
        x, y, r = trees.T
        assert np.all((x >= 0) & (x <= cfg.length) & (np.abs(y) <= cfg.width / 2))
        assert np.all((r >= cfg.radius_min) & (r <= cfg.radius_max))
        centre_dist = np.linalg.norm(trees[:, None, :2] - trees[None, :, :2], axis=-1)
        gap = centre_dist - r[:, None] - r[None]
        np.fill_diagonal(gap, np.inf)
        assert gap.min() >= cfg.min_gap - 1e-5
        for end in (w.start_x3[b], w.goal_x3[b]):
            assert np.min(np.linalg.norm(trees[:, :2] - end[:2], axis=1) - r) >= cfg.clearance - 1e-5
    np.testing.assert_allclose(w.goal_x3[0] - w.start_x3[0], [cfg.route_length, 0, 0], atol=1e-5)
    assert not np.allclose(w.trees_Nx3[0], w.trees_Nx3[1])  # seeds differ, so do worlds


def test_forest_radius_distribution_and_determinism():
    cfg = forest.WorldConfig()
    w = _batch(cfg)
    r = w.trees_Nx3[..., 2][w.tree_valid_N]
    # Uniform(0.15, 0.30) thinned by spacing: mean near the middle, both ends populated.
    assert 0.2 < r.mean() < 0.235 and r.min() < 0.16 and r.max() > 0.29
    again = forest.generate(jax.random.PRNGKey(0), cfg)
    first = forest.generate(jax.random.PRNGKey(0), cfg)
    np.testing.assert_array_equal(np.asarray(again.trees_Nx3), np.asarray(first.trees_Nx3))


def test_indoor_layout_is_walled_with_doors_and_denser_than_forest():
    cfg = forest.WorldConfig(layout="indoor")
    w = _batch(cfg, n=8)
    n_fixed = 2 + 2 * cfg.n_walls
    assert cfg.n_walls >= 3
    for b in range(8):
        c, h = w.box_center_Mx3[b], w.box_half_Mx3[b]
        walls_l, walls_r = slice(2, 2 + cfg.n_walls), slice(2 + cfg.n_walls, n_fixed)
        # Each partition wall spans the corridor except one door of door_width.
        door = (c[walls_r, 1] - h[walls_r, 1]) - (c[walls_l, 1] + h[walls_l, 1])
        np.testing.assert_allclose(door, cfg.door_width, atol=1e-5)
        span = (c[walls_r, 1] + h[walls_r, 1]) - (c[walls_l, 1] - h[walls_l, 1])
        np.testing.assert_allclose(span, cfg.width, atol=1e-4)
        clutter = w.box_valid_M[b, n_fixed:]
        assert clutter.sum() >= 0.9 * cfg.n_target
        # Clutter keeps clear of the walls (doors stay open) and of start and goal.
        cx = c[n_fixed:][clutter]
        wall_x = c[walls_l, 0]
        assert np.min(np.abs(cx[:, None, 0] - wall_x[None])) > cfg.min_gap
        for end in (w.start_x3[b], w.goal_x3[b]):
            assert np.min(np.linalg.norm(cx[:, :2] - end[:2], axis=1)) > cfg.clearance
    boxes = w.box_valid_M[:, n_fixed:]
    box_area = (4 * w.box_half_Mx3[:, n_fixed:, 0] * w.box_half_Mx3[:, n_fixed:, 1] * boxes).sum(1)
    f = _batch(forest.WorldConfig(sparsity=10.0))
    tree_area = (np.pi * f.trees_Nx3[..., 2] ** 2 * f.tree_valid_N).sum(1)
    assert box_area.mean() > 3 * tree_area.mean()  # packed tighter than the densest forest


def _np_clearance(world, p):
    """Independent reference: distance to each trunk surface and box, by plain geometry."""
    best = np.inf
    for (x, y, r), ok in zip(world.trees_Nx3, world.tree_valid_N, strict=True):
        if ok:
            radial = max(np.hypot(p[0] - x, p[1] - y) - r, 0.0)
            best = min(best, np.hypot(radial, max(p[2] - world.tree_h, 0.0)))
    for c, h, yaw, ok in zip(
        world.box_center_Mx3, world.box_half_Mx3, world.box_yaw_M, world.box_valid_M, strict=True
    ):
        if ok:
            rot = np.array([[np.cos(yaw), np.sin(yaw), 0], [-np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
            local = rot @ (p - c)
            nearest = np.clip(local, -h, h)
            inside = np.all(np.abs(local) <= h)
            d = -np.min(h - np.abs(local)) if inside else np.linalg.norm(local - nearest)
            best = min(best, d)
    return best


@pytest.mark.parametrize("layout", ["forest", "indoor"])
def test_clearance_and_collision_match_plain_geometry(layout):
    cfg = forest.WorldConfig(layout=layout)
    world = jax.tree.map(lambda x: x[0], _batch(cfg, n=8 if layout == "indoor" else 16))
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(5, 45, 300), rng.uniform(-9, 9, 300), rng.uniform(0, 3, 300)])
    jw = jax.tree.map(jnp.asarray, world)
    ours = np.asarray(jax.jit(jax.vmap(lambda p: forest.clearance(jw, p)))(jnp.asarray(pts)))
    ref = np.array([_np_clearance(world, p) for p in pts])
    np.testing.assert_allclose(ours, ref, atol=1e-4)
    hits = np.asarray(jax.vmap(lambda p: forest.collides(jw, p, 0.2))(jnp.asarray(pts)))
    np.testing.assert_array_equal(hits, (ref < 0.2) | (pts[:, 2] < 0.2))
    assert 0 < hits.sum() < len(pts)


def test_from_arrays_and_mjcf_round_trip():
    import mujoco

    world = forest.from_arrays(
        [0.0, 0.0, 1.5],
        [10.0, 0.0, 1.5],
        trees_Nx3=[[5.0, 0.0, 0.3], [6.0, 2.0, 0.2]],
        boxes=([[8.0, -2.0, 1.0]], [[0.5, 0.3, 1.0]], [0.4]),
    )
    model = mujoco.MjModel.from_xml_string(forest.to_mjcf(world))
    assert model.ngeom == 1 + 2 + 1  # ground, two trunks, one box
    np.testing.assert_allclose(model.geom_size[1], [0.3, 4.0, 0.0])
    np.testing.assert_allclose(model.geom_pos[3], [8.0, -2.0, 1.0])
