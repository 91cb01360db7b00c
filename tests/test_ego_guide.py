"""envs.baselines.ego_guide: the EGO-style planner's guide field against scipy's Dijkstra on the same
weighted grid graph, its continuation beyond the grid, its downhill path through the one gap in a
wall, its blocked columns against scipy's distance transform (blind to noise at ground level), and the
guided planner flying around a row of trunks whose gaps are narrower than its margins."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.ndimage import distance_transform_edt
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from envs import closed_loop, forest
from envs import env as envlib
from envs.baselines import ego, ego_guide

GCFG = ego_guide.GuideConfig()
CELL = 0.2  # m, fine map cell


def _dijkstra(blocked_CxC, origin_x2, coarse, goal_x2, blocked_cost):
    """float64 reference: a virtual source joined to every border cell by its straight-line distance
    to the goal (and to the goal's cell by 0), edges n -> c of length x the weight of c."""
    c = blocked_CxC.shape[0]
    idx = np.arange(c * c).reshape(c, c)
    w = np.where(blocked_CxC, blocked_cost, 1.0)
    rows, cols, vals = [], [], []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            if dx == dy == 0:
                continue
            for i in range(c):
                for j in range(c):
                    a, b = i + dx, j + dy
                    if 0 <= a < c and 0 <= b < c:
                        rows.append(idx[a, b])
                        cols.append(idx[i, j])
                        vals.append(coarse * math.hypot(dx, dy) * w[i, j])
    src = c * c
    cx = origin_x2[0] + coarse * np.arange(c)[:, None] + 0 * np.arange(c)[None]
    cy = origin_x2[1] + coarse * np.arange(c)[None, :] + 0 * np.arange(c)[:, None]
    straight = np.hypot(cx - goal_x2[0], cy - goal_x2[1])
    for i in range(c):
        for j in range(c):
            if i in (0, c - 1) or j in (0, c - 1):
                rows.append(src)
                cols.append(idx[i, j])
                vals.append(straight[i, j] + 1e-12)  # csgraph drops explicit zeros
    g = np.round((np.asarray(goal_x2) - origin_x2) / coarse).astype(int)
    if np.all((g >= 0) & (g < c)):
        rows.append(src)
        cols.append(idx[g[0], g[1]])
        vals.append(1e-12)
    graph = coo_matrix((vals, (rows, cols)), shape=(src + 1, src + 1)).tocsr()
    return dijkstra(graph, directed=True, indices=src)[:src].reshape(c, c)


def test_field_matches_dijkstra_on_random_maps():
    rng = np.random.default_rng(0)
    n = 40  # fine columns: 20 x 20 coarse cells
    for goal in ([30.0, 1.0], [3.1, -2.3]):  # beyond the grid, then inside it
        fine = rng.random((n, n)) < 0.35
        origin_cells = jnp.array([-20, -20], jnp.int32)
        guide = jax.jit(lambda b, o, g: ego_guide.build(b, o, CELL, g, GCFG))(
            jnp.asarray(fine), origin_cells, jnp.asarray(goal, jnp.float32)
        )
        coarse = fine.reshape(20, 2, 20, 2).all(axis=(1, 3))
        origin = (np.asarray(origin_cells) + 1.0) * CELL
        np.testing.assert_allclose(np.asarray(guide.origin_x2), origin, atol=1e-6)
        want = _dijkstra(coarse, origin, 2 * CELL, goal, GCFG.blocked_cost)
        np.testing.assert_allclose(np.asarray(guide.dist_CxC), want, rtol=1e-5, atol=1e-4)


def test_value_is_bilinear_inside_and_straight_line_beyond():
    d = jnp.asarray(np.random.default_rng(1).random((5, 5)) * 3.0 + 10.0, jnp.float32)
    guide = ego_guide.Guide(d, jnp.array([0.0, 0.0]), jnp.array([30.0, 0.0]), jnp.float32(0.5))
    pts = np.array([[0.3, 0.7], [1.0, 1.5], [1.99, 0.01]])
    got = np.asarray(ego_guide.value(guide, jnp.asarray(pts, jnp.float32)))
    dd = np.asarray(d, np.float64)
    for k, (x, y) in enumerate(pts / 0.5):
        i, j = int(x), int(y)
        fx, fy = x - i, y - j
        lo = (1 - fy) * dd[i, j] + fy * dd[i, j + 1]
        hi = (1 - fy) * dd[i + 1, j] + fy * dd[i + 1, j + 1]
        ref = (1 - fx) * lo + fx * hi
        assert abs(got[k] - ref) < 1e-4
    # Beyond the border: the border's value plus the extra straight-line distance to the goal.
    edge, out = np.array([1.0, 2.0]), np.array([1.0, 7.0])  # the grid spans 0-2 m
    v_edge, v_out = np.asarray(ego_guide.value(guide, jnp.asarray(np.stack([edge, out]), jnp.float32)))
    extra = np.hypot(*(out - [30.0, 0.0])) - np.hypot(*(edge - [30.0, 0.0]))
    assert abs(v_out - (v_edge + extra)) < 1e-4


def test_blocked_columns_need_no_room_at_any_altitude_of_the_band():
    """A column is blocked only where every slab within band_m of the altitude is under the clearance,
    against scipy's exact Euclidean distance transform: full-height trunks block, a branch at the
    drone's altitude with room above it does not, and neither do depth-noise voxels just above the
    unmapped ground (slabs 0 and 1), as realistic sensing leaves them under every column it has seen."""
    cfg = ego.EgoConfig(cells=24)
    n, nl = cfg.cells, cfg.layers
    rng = np.random.default_rng(3)
    occ = np.zeros((n, n, nl), bool)
    occ[..., :2] = rng.random((n, n, 2)) < 0.15  # ground-level noise returns
    occ[4:6, 4:6, :] = True  # a trunk
    occ[14:16, 3:7, 10:] = True  # a high branch: nothing at the altitude
    occ[8:10, 16:20, 3:6] = True  # a branch at the altitude (z 0.85-1.6 m), room above it
    z = 1.5
    field = ego.distance_field(jnp.asarray(occ), cfg)
    got = np.asarray(ego_guide.blocked_columns(field, z, cfg.clearance, cfg.z0, cfg.layer_h, GCFG.band_m))
    sampling = (cfg.cell, cfg.cell, cfg.layer_h)
    lo = cfg.z0 + cfg.layer_h * np.arange(nl)
    band = (lo + cfg.layer_h > z - GCFG.band_m) & (lo < z + GCFG.band_m)
    dist = distance_transform_edt(~occ, sampling=sampling)[..., band]
    np.testing.assert_array_equal(got, ~np.any(dist >= cfg.clearance, axis=-1))
    assert got[4:6, 4:6].all() and not got[8:10, 16:20].any()
    # Columns the clearance keeps clear of the trunk and branches: open, whatever the noise under them.
    solid = occ.copy()
    solid[..., :2] = False
    clear = np.all(distance_transform_edt(~solid, sampling=sampling)[..., band] >= cfg.clearance, axis=-1)
    assert clear.sum() > n * n // 2 and occ[clear][:, :2].any(-1).mean() > 0.2 and not got[clear].any()


def _wall_blocked(n, gap_y):
    """Fine blocked columns (n x n, 0.2 m, column (0, 0) at world cell -n/2): a wall at x in [2, 2.4)
    across the whole grid but a gap at gap_y (world y range)."""
    c = (np.arange(n) - n // 2 + 0.5) * CELL
    wall_x = (c >= 2.0) & (c < 2.4)
    open_y = (c >= gap_y[0]) & (c < gap_y[1])
    return wall_x[:, None] & ~open_y[None, :]


def test_path_leads_through_the_gap_in_a_wall():
    n = 100
    blocked = _wall_blocked(n, (-4.0, -3.0))
    origin_cells = jnp.array([-n // 2, -n // 2], jnp.int32)
    guide = ego_guide.build(jnp.asarray(blocked), origin_cells, CELL, jnp.array([30.0, 0.0]), GCFG)
    pts = np.asarray(ego_guide.path(guide, jnp.array([0.0, 0.0]), GCFG))
    assert np.all(np.linalg.norm(np.diff(pts, axis=0), axis=1) <= GCFG.path_step_m + 1e-5)
    crossing = pts[(pts[:, 0] > 1.8) & (pts[:, 0] < 2.6)]
    assert len(crossing) and np.all((crossing[:, 1] > -4.1) & (crossing[:, 1] < -2.9))  # through the gap
    assert pts[-1, 0] > 4.0  # and on beyond the wall
    got = np.asarray(ego_guide.along(jnp.asarray(pts), jnp.array([0.0, 0.45, 1e3]), GCFG.path_step_m))
    np.testing.assert_allclose(got[0], pts[0], atol=1e-6)
    np.testing.assert_allclose(got[1], 0.5 * (pts[1] + pts[2]), atol=1e-5)
    np.testing.assert_allclose(got[2], pts[-1], atol=1e-6)


def _row_world(gap_m=1.0, open_y=4.0):
    """A row of trunks across the route 3 m ahead, gap_m apart surface to surface (narrower than the
    planner's 1.45 m), from far right to open_y on the left; open beyond it."""
    r = 0.15
    ys = np.arange(open_y, -14.0, -(gap_m + 2 * r))[::-1]
    trees = np.stack([np.full_like(ys, 6.0), ys, np.full_like(ys, r)], -1)
    return forest.from_arrays([0.0, 0.0, 1.5], [30.0, 0.0, 1.5], trees)


def _fly(world, speed=3.0, replans=200):
    """One closed-loop episode of the EGO-style planner -> (episode metrics, positions)."""
    ecfg = envlib.EnvConfig(max_time=20.0)
    s = envlib.reset(jax.random.key(0), ecfg, world=world)
    v = jnp.asarray(speed, jnp.float32)
    s = dataclasses.replace(s, speed_cmd=v, obs=s.obs._replace(speed_cmd=v))
    state = jax.tree.map(lambda a: a[None], s)
    planner = ego.planner(ego.EgoConfig())
    final, trace = closed_loop.jit_run(planner, replans, True)(planner.consts, state, jax.random.key(1))
    return closed_loop.episode_metrics(final, np.full(1, speed)), np.asarray(trace["pos"])[:, 0]


@pytest.mark.slow
def test_guided_planner_goes_around_a_row_of_gaps_too_narrow_for_it():
    open_y, r = 4.0, 0.15
    metrics, path = _fly(_row_world(open_y=open_y))
    assert metrics["success"][0]
    # It crosses the row's line beyond the last trunk, around its open end, not through a gap.
    k = np.argmax(path[:, 0] > 6.0)
    assert path[k, 1] > open_y + r + ego.EgoConfig().drone_radius
