"""A privileged navigation function for the expert: shortest-path distance to the goal on a grid.

The expert's lattice (envs.expert) looks 1.6 s ahead and scores progress by straight-line distance to
the goal. In the indoor layout a partition wall whose door lies several metres to the side defeats
that: every candidate toward the goal meets the wall, and none reaches the door. With a guide, the
expert scores progress by this field instead, and fans its candidates around the field's downhill
direction instead of the goal bearing, so it heads for the door and around dead ends.

The field is the 8-connected grid distance (edges of one and sqrt(2) cells) from the goal's cell over
the cells whose centre, at the goal's altitude, is farther than ``inflate`` from every obstacle
(envs.forest.clearance, the true geometry), computed by Bellman-Ford relaxation until nothing changes.
The grid is centred on the route (start-goal midpoint) with a static size. Blocked and unreachable
cells hold the largest reachable value plus ``BLOCKED_EXTRA`` m, so the field stays finite and its
bilinear interpolation stays differentiable for the expert's gradient refinement.

API: ``build(world, cfg) -> Field`` once per world (vmap over worlds); ``cost_at(field, xy_x2, cfg)``
and ``downhill(field, xy_2, cfg)`` per query; ``relax``, one sweep of the grid distance, also serves
envs.baselines.ego_guide. Shapes: X, Y grid cells along x and y.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs import forest

BLOCKED_EXTRA = 20.0  # m added to the largest reachable distance for blocked or unreachable cells
_STEPS = ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1))


@dataclasses.dataclass(frozen=True)
class GuideConfig:
    cell: float = 0.5  # m; a 1.6 m door less 2 x inflate still holds a cell centre
    size: tuple[float, float] = (52.0, 20.0)  # m along x and y, centred on the route (the corridor)
    inflate: float = 0.35  # m of clearance a cell centre needs (drone radius 0.2 plus margin)

    def __post_init__(self):
        if not self.cell > 0 or min(self.size) <= self.cell:
            raise ValueError(f"GuideConfig.cell={self.cell!r}, size={self.size!r}: need 0 < cell < size")
        if self.inflate < 0:
            raise ValueError(f"GuideConfig.inflate={self.inflate!r} must be >= 0")

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(int(math.ceil(s / self.cell)) for s in self.size)


class Field(NamedTuple):
    origin_x2: jax.Array  # world xy of cell (0, 0)'s centre
    dist_XxY: jax.Array  # m to the goal along the grid, blocked cells filled (module docstring)
    free_XxY: jax.Array  # bool, the cell centre has the clearance


def _centres(world: forest.World, cfg: GuideConfig):
    nx, ny = cfg.shape
    mid = 0.5 * (world.start_x3[:2] + world.goal_x3[:2])
    origin = mid - 0.5 * cfg.cell * jnp.asarray([nx - 1, ny - 1], jnp.float32)
    ix, iy = jnp.meshgrid(jnp.arange(nx), jnp.arange(ny), indexing="ij")
    return origin, origin[0] + cfg.cell * ix, origin[1] + cfg.cell * iy


def _shift(d_XxY, dx: int, dy: int):
    """out[i, j] = d[i + dx, j + dy], inf outside the grid."""
    p = jnp.pad(d_XxY, 1, constant_values=jnp.inf)
    nx, ny = d_XxY.shape
    return p[1 + dx : 1 + dx + nx, 1 + dy : 1 + dy + ny]


def relax(d_XxY, cell: float, weight_XxY=1.0):
    """One Bellman-Ford sweep of an 8-connected grid distance: each cell's value or, if lower, a
    neighbour's plus the step (one or sqrt(2) cells of `cell` m) times the cell's weight."""
    best = d_XxY
    for dx, dy in _STEPS:
        best = jnp.minimum(best, _shift(d_XxY, dx, dy) + weight_XxY * (cell * math.hypot(dx, dy)))
    return best


def build(world: forest.World, cfg: GuideConfig) -> Field:
    """The field of one world (see the module docstring)."""
    nx, ny = cfg.shape
    origin, x, y = _centres(world, cfg)
    z = jnp.full_like(x, world.goal_x3[2])
    pts = jnp.stack([x, y, z], -1).reshape(-1, 3)
    clear = jax.vmap(lambda p: forest.clearance(world, p))(pts).reshape(nx, ny)
    free = clear > cfg.inflate
    g = jnp.clip(
        jnp.round((world.goal_x3[:2] - origin) / cfg.cell).astype(jnp.int32), 0, jnp.asarray([nx - 1, ny - 1])
    )
    d0 = jnp.full((nx, ny), jnp.inf).at[g[0], g[1]].set(0.0)
    free = free.at[g[0], g[1]].set(True)  # the goal is where the path ends, whatever its cell holds

    def body(carry):
        d, _ = carry
        new = jnp.where(free, relax(d, cfg.cell), jnp.inf)
        return new, jnp.any(new < d)

    d, _ = jax.lax.while_loop(lambda c: c[1], body, (d0, jnp.array(True)))
    reach = jnp.isfinite(d)
    fill = jnp.max(jnp.where(reach, d, 0.0)) + BLOCKED_EXTRA
    return Field(origin, jnp.where(reach, d, fill), free)


def cost_at(field: Field, xy_Nx2, cfg: GuideConfig):
    """Bilinear interpolation of the field at points (N, 2) -> (N,), clamped to the grid."""
    nx, ny = cfg.shape
    u = (xy_Nx2 - field.origin_x2) / cfg.cell
    u = jnp.clip(u, 0.0, jnp.asarray([nx - 1, ny - 1], jnp.float32) - 1e-4)
    i0 = jnp.floor(u).astype(jnp.int32)
    f = u - i0
    d = field.dist_XxY

    def at(di, dj):
        return d[i0[:, 0] + di, i0[:, 1] + dj]

    fx, fy = f[:, 0], f[:, 1]
    return (1 - fx) * ((1 - fy) * at(0, 0) + fy * at(0, 1)) + fx * ((1 - fy) * at(1, 0) + fy * at(1, 1))


def downhill(field: Field, xy_2, cfg: GuideConfig):
    """Unit direction of steepest descent of the field at a point (2,); central differences over one
    cell, so a drone on a plateau edge still sees the slope."""
    h = cfg.cell
    offs = jnp.asarray([[h, 0.0], [-h, 0.0], [0.0, h], [0.0, -h]])
    c = cost_at(field, xy_2[None] + offs, cfg)
    g = jnp.stack([c[0] - c[1], c[2] - c[3]])
    return -g / (jnp.linalg.norm(g) + 1e-9)
