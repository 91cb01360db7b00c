"""envs.guide: the navigation function against scipy's Dijkstra on the same grid graph; it leads
through a door; the guided expert flies through a door that the plain expert's fan misses."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from envs import closed_loop, forest, guide
from envs import env as envlib
from envs import expert as expertlib

CFG = guide.GuideConfig(cell=0.5, size=(22.0, 10.0))


def walled_world(door_y=(3.0, 4.6)):
    """Start (2, 0), goal (18, 0), side walls at y = +-5 and one partition wall at x = 10 whose 1.6 m
    door lies 3-4.6 m off the straight line; 5 m tall, above the expert's 4 m ceiling, so the only
    way is the door."""
    lo, hi = door_y
    centers = [
        [10.0, 5.1, 2.5],
        [10.0, -5.1, 2.5],
        [10.0, 0.5 * (-5.0 + lo), 2.5],
        [10.0, 0.5 * (hi + 5.0), 2.5],
    ]
    halves = [
        [10.0, 0.1, 2.5],
        [10.0, 0.1, 2.5],
        [0.1, 0.5 * (lo + 5.0), 2.5],
        [0.1, 0.5 * (5.0 - hi), 2.5],
    ]
    boxes = (np.array(centers), np.array(halves), np.zeros(4))
    return forest.from_arrays([2.0, 0.0, 1.5], [18.0, 0.0, 1.5], boxes=boxes, tree_h=5.0)


def reference_distances(free, goal_ij, cell):
    """float64 Dijkstra over the 8-connected graph of free cells (scipy)."""
    nx, ny = free.shape
    idx = np.arange(nx * ny).reshape(nx, ny)
    rows, cols, w = [], [], []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            if dx == dy == 0:
                continue
            here = (slice(max(0, -dx), nx - max(0, dx)), slice(max(0, -dy), ny - max(0, dy)))
            there = (slice(max(0, dx), nx + min(0, dx)), slice(max(0, dy), ny + min(0, dy)))
            src, dst = idx[here], idx[there]
            ok = free[here] & free[there]
            rows += list(src[ok])
            cols += list(dst[ok])
            w += [cell * np.hypot(dx, dy)] * int(ok.sum())
    graph = coo_matrix((w, (rows, cols)), shape=(nx * ny, nx * ny)).tocsr()
    return dijkstra(graph, indices=idx[goal_ij]).reshape(nx, ny)


def test_field_equals_dijkstra_on_the_same_grid():
    wcfg = forest.WorldConfig(layout="indoor", length=20.0, width=8.0, route_length=16.0, clearance=1.0)
    world = forest.generate(jax.random.key(2), wcfg)
    cfg = guide.GuideConfig(cell=0.5, size=(22.0, 8.0))
    field = jax.jit(guide.build, static_argnums=1)(world, cfg)
    free = np.asarray(field.free_XxY)
    assert 0.3 < free.mean() < 0.95  # walls and clutter block some cells, not all
    goal_ij = tuple(
        np.round((np.asarray(world.goal_x3[:2]) - np.asarray(field.origin_x2)) / cfg.cell).astype(int)
    )
    want = reference_distances(free, goal_ij, cfg.cell)
    got = np.asarray(field.dist_XxY, np.float64)
    reach = np.isfinite(want)
    assert reach.sum() > 100
    np.testing.assert_allclose(got[reach], want[reach], rtol=1e-5, atol=1e-4)
    # Blocked or unreachable cells: the largest reachable distance plus the fixed extra.
    np.testing.assert_allclose(got[~reach], want[reach].max() + guide.BLOCKED_EXTRA, rtol=1e-5)


def test_field_leads_through_the_door():
    world = walled_world()
    field = guide.build(world, CFG)
    p = jnp.array([7.0, 0.0])
    d = float(guide.cost_at(field, p[None], CFG)[0])
    via_door = np.hypot(10.0 - 7.0, 3.8) + np.hypot(18.0 - 10.0, 3.8)  # through the door's middle
    assert via_door - 0.5 < d < 1.1 * via_door  # 8-connected paths are at most 8 % longer
    down = np.asarray(guide.downhill(field, p, CFG))
    assert down[1] > 0.5  # toward the door's side, not straight at the wall
    beyond = float(guide.cost_at(field, jnp.array([[13.0, 0.0]]), CFG)[0])
    np.testing.assert_allclose(beyond, 5.0, atol=CFG.cell)  # past the wall the way is straight (to a cell)


def test_guided_plan_needs_its_field():
    world = walled_world()
    z = jnp.zeros(3)
    with pytest.raises(ValueError, match="guide"):
        expertlib.plan(world, world.start_x3, z, z, world.goal_x3, 3.0, jnp.zeros((8, 3)), False,
                       jax.random.key(0), expertlib.ExpertConfig(guide=True))  # fmt: skip


@pytest.mark.slow
def test_guided_expert_flies_through_the_door_the_plain_one_misses():
    world = walled_world()
    cfg = envlib.EnvConfig(max_time=20.0)
    s = envlib.reset(jax.random.key(0), cfg, world=world)
    v = jnp.asarray(3.0, jnp.float32)
    s = dataclasses.replace(s, speed_cmd=v, obs=s.obs._replace(speed_cmd=v))
    state = jax.tree.map(lambda a: a[None], s)
    outcome = {}
    for g in (False, True):
        planner = closed_loop.expert_planner(expertlib.ExpertConfig(guide=g))
        final, _ = closed_loop.jit_run(planner, 200)(planner.consts, state, jax.random.key(1))
        outcome[g] = closed_loop.episode_metrics(final, np.full(1, 3.0))
    assert not outcome[False]["success"][0]  # the fan around the goal bearing meets the wall
    assert outcome[True]["success"][0]
