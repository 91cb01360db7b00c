"""Guide paths for the EGO-style planner: shortest-path distance to the goal over its own fused map.

Gradient-based trajectory optimisation has local minima: from a near hover in front of a pair of
trunks narrower than its margins, every start runs into the pair, a wide detour scores worse on
straight-line goal distance than hovering, and the drone hovers until it times out. EGO-Planner
escapes them with A* guide paths through its map. This module gives the planner the same knowledge
in a batched, jittable form: a navigation field over the map it fused from depth (never the world).

Field: the planner's signed distance field (``envs.baselines.ego.distance_field``) is read at the
slabs within ``band_m`` of the drone's altitude; a column is blocked where its distance is under the
collision cost's clearance (drone radius + margin + half a voxel) at every one of them, so the guide
goes where the cost lets a trajectory go at some altitude of the band, over a rock or under a branch
where those leave room (EGO-Planner's A* searches in 3-D). The largest distance, not the smallest, is
read because the smallest reaches about 1.5 m below the drone, to the ground that the map does not
hold: on realistic depth a few noisy ground returns land just above z0 every frame and would block
every column the camera has seen. Columns
are pooled ``pool`` x ``pool`` (a coarse cell is free if any of its columns is) and the 8-connected
path distance to the goal (edges of one and sqrt(2) cells) is relaxed by Bellman-Ford, seeded at the
goal's cell when it lies inside the grid and at every border cell with its straight-line distance to
the goal: space beyond the map is unknown, and EGO-Planner treats unknown as free. Blocked cells cost
``blocked_cost`` times their length, so a drone already inside an inflation still has a way out and
the field stays finite. Beyond the grid the field continues as straight-line distance from the border.

Uses: ``value`` scores a trajectory's progress (``ego.cost``), ``path`` traces the field downhill from
the drone and gives the guide start the optimiser refines (``ego.plan_one``).

Shape legend: N fine grid side (``EgoConfig.cells``), L slabs, C = N / pool coarse cells a side,
P query points, S path steps.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs import guide as navigation


@dataclasses.dataclass(frozen=True)
class GuideConfig:
    pool: int = 2  # fine columns per coarse cell side: 0.4 m cells on the default 0.2 m map
    band_m: float = 0.75  # m above and below the drone's altitude whose slabs block a column
    blocked_cost: float = 6.0  # path length multiplier through blocked cells
    max_iters: int = 160  # Bellman-Ford sweeps at most (a 50 x 50 grid settles in fewer)
    path_step_m: float = 0.3  # m per downhill step of the traced path
    path_steps: int = 48  # steps traced: 14.4 m, the horizon at 9 m/s

    def __post_init__(self):
        if self.pool < 1 or self.max_iters < 1 or self.path_steps < 2:
            raise ValueError(f"GuideConfig: pool, max_iters and path_steps must be >= 1, 1, 2 in {self!r}")
        for name in ("band_m", "path_step_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"GuideConfig.{name}={getattr(self, name)!r} must be > 0")
        if not self.blocked_cost >= 1:
            raise ValueError(f"GuideConfig.blocked_cost={self.blocked_cost!r} must be >= 1")


class Guide(NamedTuple):
    dist_CxC: jax.Array  # m to the goal along the grid (module docstring)
    origin_x2: jax.Array  # world xy of coarse cell (0, 0)'s centre
    goal_x2: jax.Array  # world xy of the goal
    cell: jax.Array  # m, coarse cell side (a scalar array, so a Guide is a pytree of arrays)


def blocked_columns(field_NxNxL, z_m, clearance_m: float, z0: float, layer_h: float, band_m: float):
    """Columns whose distance is under clearance_m at every slab within band_m of altitude z_m, (N, N):
    a column is open where a trajectory could pass it at some altitude of the band."""
    n_layers = field_NxNxL.shape[-1]
    lo = z0 + layer_h * jnp.arange(n_layers)
    in_band = (lo + layer_h > z_m - band_m) & (lo < z_m + band_m)
    roomiest = jnp.max(jnp.where(in_band, field_NxNxL, -jnp.inf), axis=-1)
    return (roomiest < clearance_m) & jnp.any(in_band)  # no slab in the band: nothing known, open


def build(blocked_NxN, origin_cells_x2, cell_m: float, goal_x2, cfg: GuideConfig) -> Guide:
    """The field over one map: blocked columns, the map's world cell index of column (0, 0) and its cell
    size, and the goal's world xy."""
    n = blocked_NxN.shape[0]
    c = n // cfg.pool
    blocked = blocked_NxN[: c * cfg.pool, : c * cfg.pool].reshape(c, cfg.pool, c, cfg.pool).all(axis=(1, 3))
    coarse = cell_m * cfg.pool
    origin = (origin_cells_x2.astype(jnp.float32) + 0.5 * cfg.pool) * cell_m
    ix, iy = jnp.meshgrid(jnp.arange(c), jnp.arange(c), indexing="ij")
    cx, cy = origin[0] + coarse * ix, origin[1] + coarse * iy
    straight = jnp.hypot(cx - goal_x2[0], cy - goal_x2[1])
    border = (ix == 0) | (iy == 0) | (ix == c - 1) | (iy == c - 1)
    g = jnp.round((goal_x2 - origin) / coarse).astype(jnp.int32)
    goal_inside = jnp.all((g >= 0) & (g < c))
    at_goal = goal_inside & (ix == g[0]) & (iy == g[1])
    d0 = jnp.where(border, straight, jnp.inf)
    d0 = jnp.where(at_goal, 0.0, d0)
    weight = jnp.where(blocked, cfg.blocked_cost, 1.0)

    def body(carry):
        d, _, i = carry
        new = navigation.relax(d, coarse, weight)
        return new, jnp.any(new < d), i + 1

    d, _, _ = jax.lax.while_loop(lambda s: s[1] & (s[2] < cfg.max_iters), body, (d0, jnp.array(True), 0))
    # Cells the sweeps did not reach (only if max_iters cut them short): straight-line distance.
    d = jnp.where(jnp.isfinite(d), d, straight)
    return Guide(d, origin, jnp.asarray(goal_x2, jnp.float32), jnp.asarray(coarse, jnp.float32))


def value(guide: Guide, xy_Px2):
    """The field at world points, (P,): bilinear inside the grid; beyond it, the value at the nearest
    grid point plus how much farther from the goal the point lies (continuous at the border)."""
    c = guide.dist_CxC.shape[0]
    u = (xy_Px2 - guide.origin_x2) / guide.cell
    uc = jnp.clip(u, 0.0, c - 1.0)
    i0 = jnp.minimum(jnp.floor(uc).astype(jnp.int32), c - 2)
    f = uc - i0
    d = guide.dist_CxC

    def at(di, dj):
        return d[i0[:, 0] + di, i0[:, 1] + dj]

    fx, fy = f[:, 0], f[:, 1]
    inside = (1 - fx) * ((1 - fy) * at(0, 0) + fy * at(0, 1)) + fx * ((1 - fy) * at(1, 0) + fy * at(1, 1))
    edge_xy = guide.origin_x2 + uc * guide.cell
    to_goal = jnp.linalg.norm(xy_Px2 - guide.goal_x2, axis=-1)
    beyond = to_goal - jnp.linalg.norm(edge_xy - guide.goal_x2, axis=-1)
    return inside + jnp.where(jnp.any(u != uc, axis=-1), beyond, 0.0)


def downhill(guide: Guide, xy_2):
    """Unit direction of steepest descent at a point (2,): central differences over one cell."""
    h = guide.cell
    offs = jnp.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    v = value(guide, xy_2[None] + h * offs)
    g = jnp.stack([v[0] - v[1], v[2] - v[3]])
    norm = jnp.linalg.norm(g)
    to_goal = guide.goal_x2 - xy_2
    # On a plateau (no slope within a cell) head for the goal.
    return jnp.where(norm > 1e-6, -g / jnp.maximum(norm, 1e-6), to_goal / (jnp.linalg.norm(to_goal) + 1e-9))


def path(guide: Guide, xy_2, cfg: GuideConfig):
    """Points every path_step_m along the field downhill from xy_2, (S + 1, 2), xy_2 first; the walk
    stops at the goal."""

    def step(p, _):
        to_goal = jnp.linalg.norm(guide.goal_x2 - p)
        nxt = p + jnp.minimum(cfg.path_step_m, to_goal) * downhill(guide, p)
        return nxt, nxt

    _, pts = jax.lax.scan(step, xy_2, None, length=cfg.path_steps)
    return jnp.concatenate([xy_2[None], pts], 0)


def along(path_Sx2, s_M, step_m: float):
    """Points at arc lengths s_M (m) along a path of equal steps, (M, 2); clamped to its end."""
    u = jnp.clip(s_M / step_m, 0.0, path_Sx2.shape[0] - 1.0)
    i0 = jnp.minimum(jnp.floor(u).astype(jnp.int32), path_Sx2.shape[0] - 2)
    f = (u - i0)[:, None]
    return (1 - f) * path_Sx2[i0] + f * path_Sx2[i0 + 1]
