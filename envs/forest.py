"""The world: procedural forests of vertical cylinders, or man-made box-and-wall layouts, on flat ground;
with `WorldConfig.rich`, forests of leaning and forked trunks, branches, bushes, rocks and mounds
(the "Rich forests" section at the end; envs.scenery names the scene kinds).

A world is data (padded arrays; envs.world defines it with its geometric queries and `to_mjcf`, and
this module re-exports them), so thousands of different worlds batch in one program.

Trees are placed by parallel Matern type-II thinning: candidates drawn uniformly, a candidate survives
if no earlier (lower index) eligible candidate is closer than the two radii plus ``min_gap``; the first
``n_target = area / sparsity`` survivors are kept. No sequential loop, so a reset costs O(C^2) vector
work and jit/vmaps cleanly (auto-reset in envs.env relies on that).

The rich layout's trunks, forks, branches and bushes are capsules, its uneven ground mounds (large
spheres buried in the ground plane, their caps showing).

Shape legend: N trees (max_trees), M boxes (max_boxes), K capsules, C candidates; ``trees_Nx3`` is
(x, y, radius); ``box_center_Mx3``, ``box_half_Mx3`` half extents in the box frame, ``box_yaw_M``
rotation about z; ``cap_a_Kx3``, ``cap_b_Kx3`` the capsules' segment ends, ``cap_r_K`` their radii.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from envs.world import (  # noqa: F401  (re-exported: callers find worlds in envs.forest)
    FAR,
    World,
    _capsule_distance,
    capsule_distance,
    clearance,
    collides,
    from_arrays,
    to_mjcf,
)


@dataclasses.dataclass(frozen=True)
class WorldConfig:
    """Layout parameters. Sparsity s means one tree per s square metres (the paper uses 10 and 15)."""

    layout: str = "forest"  # "forest" (cylinders) or "indoor" (boxes and walls)
    sparsity: float = 10.0  # m^2 per tree
    radius_min: float = 0.15  # m, trunk radius ~ U(radius_min, radius_max)
    radius_max: float = 0.30
    min_gap: float = 0.5  # m, free space between neighbouring trunk surfaces
    tree_height: float = 8.0  # m
    length: float = 50.0  # m, world extent along x (the route direction)
    width: float = 20.0  # m, world extent along y, centred on the route
    route_length: float = 40.0  # m, start to goal along x
    altitude: float = 1.5  # m, start and goal height
    clearance: float = 1.5  # m, obstacle-free radius around start and goal
    max_trees: int | None = None  # padding size; default: the target count
    # indoor layout
    box_sparsity: float = 10.0  # m^2 per clutter box; boxes are wider than trunks: denser clutter
    box_size: tuple[float, float] = (0.3, 1.2)  # m, clutter box side ~ U(a, b)
    box_height: float = 2.5  # m, clutter, partition and side-wall height
    wall_spacing: float = 8.0  # m between partition walls across the route
    door_width: float = 1.6  # m, one gap per partition wall
    wall_thickness: float = 0.2  # m
    # rich forest (envs.scenery; any of these non-zero makes `rich` true and every trunk a capsule)
    lean_max_deg: float = 0.0  # trunk lean from vertical ~ U(0, lean_max_deg), random azimuth
    fork_fraction: float = 0.0  # share of trunks that fork into two limbs
    branches_per_tree: int = 0  # thin branches per trunk, some at flight height
    branch_radius: tuple[float, float] = (0.03, 0.07)  # m
    branch_length: tuple[float, float] = (0.8, 2.2)  # m
    branch_height: tuple[float, float] = (0.6, 3.5)  # m, where a branch leaves its trunk
    bush_sparsity: float = 0.0  # m^2 per bush (a sphere at the ground); 0: none
    bush_radius: tuple[float, float] = (0.3, 0.8)  # m
    rock_sparsity: float = 0.0  # m^2 per rock (a low yawed box); 0: none
    rock_size: tuple[float, float] = (0.3, 1.0)  # m, side; height is 0.3-0.7 of it
    mound_sparsity: float = 0.0  # m^2 per mound (a buried sphere: uneven ground); 0: none
    mound_radius: tuple[float, float] = (3.0, 8.0)  # m
    mound_height: tuple[float, float] = (0.1, 0.5)  # m, how far its cap rises above z = 0

    def __post_init__(self):
        positive = ("sparsity", "length", "width", "route_length", "tree_height", "box_sparsity")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"WorldConfig.{name}={getattr(self, name)!r} must be > 0")
        for name in ("radius_min", "min_gap", "altitude", "clearance"):
            if getattr(self, name) < 0:
                raise ValueError(f"WorldConfig.{name}={getattr(self, name)!r} must be >= 0")
        if self.layout not in ("forest", "indoor"):
            raise ValueError(f"WorldConfig.layout={self.layout!r} must be 'forest' or 'indoor'")
        if self.radius_max < self.radius_min:
            raise ValueError(f"WorldConfig.radius_max={self.radius_max!r} is below radius_min")
        if self.route_length > self.length:
            raise ValueError(
                f"WorldConfig.route_length={self.route_length!r} is longer than the world "
                f"(length={self.length!r})"
            )
        for name in ("lean_max_deg", "fork_fraction", "branches_per_tree", "bush_sparsity",
                     "rock_sparsity", "mound_sparsity"):  # fmt: skip
            if getattr(self, name) < 0:
                raise ValueError(f"WorldConfig.{name}={getattr(self, name)!r} must be >= 0")
        if self.fork_fraction > 1 or self.lean_max_deg >= 60:
            raise ValueError(
                f"WorldConfig.fork_fraction={self.fork_fraction!r} must be <= 1 and "
                f"lean_max_deg={self.lean_max_deg!r} below 60"
            )
        for name in ("branch_radius", "branch_length", "branch_height", "bush_radius", "rock_size",
                     "mound_radius", "mound_height"):  # fmt: skip
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"WorldConfig.{name}={getattr(self, name)!r} must be 0 < lo <= hi")
        if self.rich and self.layout != "forest":
            raise ValueError("WorldConfig: the rich knobs (lean, forks, branches, ...) need layout='forest'")
        if self.max_trees is not None and self.max_trees < 1:
            raise ValueError(f"WorldConfig.max_trees={self.max_trees!r} must be >= 1")
        if not 0 < self.door_width < self.width:
            raise ValueError(f"WorldConfig.door_width={self.door_width!r} must be in (0, width)")

    @property
    def n_target(self) -> int:
        """Trees (forest) or clutter boxes (indoor) asked for."""
        per = self.sparsity if self.layout == "forest" else self.box_sparsity
        return max(1, round(self.length * self.width / per))

    @property
    def n_walls(self) -> int:
        """Partition walls across the route (indoor)."""
        free = self.route_length - 2 * self.clearance
        return max(0, math.floor(free / self.wall_spacing)) if self.layout == "indoor" else 0

    @property
    def rich(self) -> bool:
        """Whether this is a rich forest (envs.scenery): trunks as capsules, with the extras."""
        knobs = (self.lean_max_deg, self.fork_fraction, self.branches_per_tree, self.bush_sparsity,
                 self.rock_sparsity, self.mound_sparsity)  # fmt: skip
        return any(k > 0 for k in knobs)

    @property
    def n_slot_trees(self) -> int:
        """Trunks placed (a forest's tree slots, also a rich forest's trunk count)."""
        return self.max_trees or self.n_target

    def _per_area(self, sparsity: float) -> int:
        return round(self.length * self.width / sparsity) if sparsity > 0 else 0

    @property
    def n_bushes(self) -> int:
        return self._per_area(self.bush_sparsity)

    @property
    def n_rocks(self) -> int:
        return self._per_area(self.rock_sparsity)

    @property
    def n_mounds(self) -> int:
        return self._per_area(self.mound_sparsity)

    @property
    def caps_per_tree(self) -> int:
        """Capsule slots per trunk: stem, two fork limbs, its branches."""
        return 3 + self.branches_per_tree

    @property
    def n_trees(self) -> int:
        if self.layout != "forest" or self.rich:
            return 1  # one padding slot keeps shapes non-empty
        return self.n_slot_trees

    @property
    def n_boxes(self) -> int:
        if self.layout == "forest":
            return max(1, self.n_rocks)
        return 2 + 2 * self.n_walls + self.n_target

    @property
    def n_caps(self) -> int:
        if not self.rich:
            return 1
        return max(1, self.n_slot_trees * self.caps_per_tree + self.n_bushes + self.n_mounds)


def _endpoints(cfg: WorldConfig):
    x0 = 0.5 * (cfg.length - cfg.route_length)
    start = jnp.array([x0, 0.0, cfg.altitude])
    goal = jnp.array([x0 + cfg.route_length, 0.0, cfg.altitude])
    return start, goal


def _thin(key, n_cand, n_keep, n_slots, cfg, radius_lo, radius_hi, banned_fn):
    """Matern-II thinning: (xy_Sx2, radius_S, valid_S) of up to n_keep survivors padded to n_slots."""
    kx, ky, kr = jax.random.split(key, 3)
    x = jax.random.uniform(kx, (n_cand,), minval=0.0, maxval=cfg.length)
    y = jax.random.uniform(ky, (n_cand,), minval=-cfg.width / 2, maxval=cfg.width / 2)
    r = jax.random.uniform(kr, (n_cand,), minval=radius_lo, maxval=radius_hi)
    xy = jnp.stack([x, y], -1)
    eligible = ~banned_fn(xy, r)
    dist_CxC = jnp.linalg.norm(xy[:, None] - xy[None], axis=-1)
    earlier_CxC = jnp.tril(jnp.ones((n_cand, n_cand), bool), k=-1)
    conflict = earlier_CxC & eligible[None] & (dist_CxC < r[:, None] + r[None] + cfg.min_gap)
    keep = eligible & ~conflict.any(axis=1)
    keep &= jnp.cumsum(keep) <= n_keep
    order = jnp.argsort(~keep, stable=True)[:n_slots]  # survivors first, in index order
    valid = keep[order]
    xy = jnp.where(valid[:, None], xy[order], FAR)
    return xy, jnp.where(valid, r[order], 0.0), valid


def _near_endpoints(cfg):
    start, goal = _endpoints(cfg)

    def banned(xy_Cx2, r_C):
        d_s = jnp.linalg.norm(xy_Cx2 - start[:2], axis=-1)
        d_g = jnp.linalg.norm(xy_Cx2 - goal[:2], axis=-1)
        return jnp.minimum(d_s, d_g) < cfg.clearance + r_C

    return banned


def _forest(key, cfg: WorldConfig) -> World:
    n = cfg.n_target
    xy, r, valid = _thin(
        key, 3 * n, n, cfg.n_trees, cfg, cfg.radius_min, cfg.radius_max, _near_endpoints(cfg)
    )
    start, goal = _endpoints(cfg)
    return World(
        jnp.concatenate([xy, r[:, None]], -1),
        valid,
        jnp.asarray(cfg.tree_height, jnp.float32),
        jnp.full((1, 3), FAR),
        jnp.zeros((1, 3)),
        jnp.zeros(1),
        jnp.zeros(1, bool),
        start,
        goal,
    )


def _indoor(key, cfg: WorldConfig) -> World:
    start, goal = _endpoints(cfg)
    k_door, k_clutter, k_yaw, k_h = jax.random.split(key, 4)
    hh, t, w = cfg.box_height / 2, cfg.wall_thickness / 2, cfg.width / 2
    centers, halves = [], []
    for side in (-1.0, 1.0):  # side walls bounding the corridor
        centers.append(jnp.array([[cfg.length / 2, side * (w + t), hh]]))
        halves.append(jnp.array([[cfg.length / 2, t, hh]]))
    walls_x = start[0] + cfg.clearance + cfg.wall_spacing * (jnp.arange(cfg.n_walls) + 0.5)
    door_lo, door_hi = -w + 0.5, w - 0.5 - cfg.door_width
    door_y = jax.random.uniform(k_door, (cfg.n_walls,), minval=door_lo, maxval=door_hi)
    for lo, hi in ((jnp.full_like(door_y, -w), door_y), (door_y + cfg.door_width, jnp.full_like(door_y, w))):
        centers.append(jnp.stack([walls_x, 0.5 * (lo + hi), jnp.full_like(lo, hh)], -1))
        halves.append(jnp.stack([jnp.full_like(lo, t), 0.5 * (hi - lo), jnp.full_like(lo, hh)], -1))
    near_end = _near_endpoints(cfg)

    def banned(xy_Cx2, r_C):  # keep doorways passable: no clutter within reach of a partition wall
        d_wall = jnp.min(jnp.abs(xy_Cx2[:, :1] - walls_x[None]), axis=1, initial=jnp.inf)
        return near_end(xy_Cx2, r_C) | (d_wall < r_C + cfg.min_gap + t)

    n = cfg.n_target
    lo, hi = cfg.box_size
    # A box of side a has bounding radius a / sqrt(2): thin on that, then inscribe the box.
    xy, r, valid = _thin(k_clutter, 4 * n, n, n, cfg, lo / math.sqrt(2), hi / math.sqrt(2), banned)
    side = r * math.sqrt(0.5)
    height = jax.random.uniform(k_h, (n,), minval=0.5, maxval=cfg.box_height)
    centers.append(jnp.concatenate([xy, jnp.where(valid, height / 2, FAR)[:, None]], -1))
    halves.append(jnp.stack([side, side, jnp.where(valid, height / 2, 0.0)], -1))
    center, half = jnp.concatenate(centers), jnp.concatenate(halves)
    yaw = jnp.zeros(center.shape[0]).at[-n:].set(jax.random.uniform(k_yaw, (n,), maxval=np.pi))
    box_valid = jnp.concatenate([jnp.ones(center.shape[0] - n, bool), valid])
    return World(
        jnp.full((1, 3), FAR).at[:, 2].set(0.0),
        jnp.zeros(1, bool),
        jnp.asarray(cfg.box_height, jnp.float32),
        center,
        half,
        yaw,
        box_valid,
        start,
        goal,
    )


def generate(key, cfg: WorldConfig) -> World:
    """One world from a PRNG key (jit/vmap over keys for a batch of worlds)."""
    if cfg.rich:
        return _rich_forest(key, cfg)
    return _forest(key, cfg) if cfg.layout == "forest" else _indoor(key, cfg)


# --- Rich forests --------------------------------------------------------------------------------
# The trunk sites come from the same Matern-II thinning as the cylinders (`_thin`), so a
# rich forest of sparsity s keeps one trunk per s square metres; everything else is added to them:
#
#   trunk    a capsule from just below the ground to ``tree_height``, leaning by U(0, lean_max_deg)
#            toward a uniform azimuth (a stem slot; its two limb slots are padding)
#   fork     with probability fork_fraction the stem ends at U(1.8, 4) m and two limbs of 0.7 x its
#            radius diverge by U(12, 30) deg either side of its axis, in a random plane, up to the height
#   branch   branches_per_tree thin capsules leaving the stem at U(branch_height), toward a uniform
#            azimuth, elevation U(-15, 40) deg, length U(branch_length), radius U(branch_radius):
#            thin obstacles at flight height, the hard case for a 160x96 depth image
#   bush     a sphere of radius U(bush_radius), its centre U(0, 0.5) r above the ground
#   rock     a low yawed box (side U(rock_size), height 0.3-0.7 of it, half buried)
#   mound    uneven ground: a sphere of radius R ~ U(mound_radius) buried so that its cap rises
#            U(mound_height) above z = 0
#
# Capsules, spheres (capsules with a == b) and boxes render in the batched camera (envs.depth,
# envs.depth_pallas), collide through `clearance`, and the expert plans around them with the same
# clearance. No capsule comes within ``min(clearance, 0.6 altitude)`` of the start or goal point (those
# are padded instead), so every episode starts free. K = n_caps.


def _unit(azimuth, elevation):
    """Unit vectors from azimuth (about z from +x) and elevation (from the horizontal plane), (..., 3)."""
    ce = jnp.cos(elevation)
    return jnp.stack([ce * jnp.cos(azimuth), ce * jnp.sin(azimuth), jnp.sin(elevation)], -1)


def _on_stem(base_Nx3, axis_Nx3, r_N, height_N):
    """The point of each stem's axis at about `height_N` m above the ground (the base lies r below)."""
    return base_Nx3 + ((height_N + r_N) / axis_Nx3[:, 2])[:, None] * axis_Nx3


def _trunks(key, xy_Nx2, r_N, cfg: WorldConfig):
    """Stem and limb capsules of every trunk: (a, b, r, valid) each of shape (N, 3, ...)."""
    n = r_N.shape[0]
    k_lean, k_az, k_fork, k_fh, k_spread, k_plane = jax.random.split(key, 6)
    lean = jnp.radians(cfg.lean_max_deg) * jax.random.uniform(k_lean, (n,))
    az = jax.random.uniform(k_az, (n,), maxval=2 * math.pi)
    axis_Nx3 = _unit(az, 0.5 * math.pi - lean)
    base = jnp.concatenate([xy_Nx2, jnp.zeros((n, 1))], -1) - r_N[:, None] * axis_Nx3  # reaches below z = 0
    h = cfg.tree_height
    top = _on_stem(base, axis_Nx3, r_N, jnp.full(n, h))
    forked = jax.random.uniform(k_fork, (n,)) < cfg.fork_fraction
    fork_h = jax.random.uniform(k_fh, (n,), minval=1.8, maxval=4.0)
    fork = _on_stem(base, axis_Nx3, r_N, fork_h)
    stem_end = jnp.where(forked[:, None], fork, top)
    # Limbs: the axis turned by +-spread in the plane of the axis and a random horizontal direction.
    spread = jnp.radians(jax.random.uniform(k_spread, (n,), minval=12.0, maxval=30.0))
    side = _unit(jax.random.uniform(k_plane, (n,), maxval=2 * math.pi), jnp.zeros(n))
    side = side - jnp.sum(side * axis_Nx3, -1, keepdims=True) * axis_Nx3
    side = side / jnp.maximum(jnp.linalg.norm(side, axis=-1, keepdims=True), 1e-6)
    limbs_a, limbs_b = [], []
    for sign in (1.0, -1.0):
        d = jnp.cos(spread)[:, None] * axis_Nx3 + sign * jnp.sin(spread)[:, None] * side
        reach = (h - fork[:, 2]) / jnp.maximum(d[:, 2], 0.2)
        limbs_a.append(fork)
        limbs_b.append(fork + reach[:, None] * d)
    a = jnp.stack([base, *limbs_a], 1)
    b = jnp.stack([stem_end, *limbs_b], 1)
    r = jnp.stack([r_N, 0.7 * r_N, 0.7 * r_N], 1)
    valid = jnp.stack([jnp.ones(n, bool), forked, forked], 1)
    return a, b, r, valid, base, axis_Nx3


def _branches(key, base_Nx3, axis_Nx3, r_N, cfg: WorldConfig):
    """Branch capsules (N, branches_per_tree, ...) leaving each stem."""
    n, k = r_N.shape[0], cfg.branches_per_tree
    k_h, k_az, k_el, k_len, k_r = jax.random.split(key, 5)
    u = lambda kk, lohi: jax.random.uniform(kk, (n, k), minval=lohi[0], maxval=lohi[1])  # noqa: E731
    height = u(k_h, cfg.branch_height)
    start = jax.vmap(_on_stem, (None, None, None, 1), 1)(base_Nx3, axis_Nx3, r_N, height)  # (N, k, 3)
    d = _unit(u(k_az, (0.0, 2 * math.pi)), jnp.radians(u(k_el, (-15.0, 40.0))))
    end = start + (u(k_len, cfg.branch_length) + r_N[:, None])[..., None] * d
    return start, end, u(k_r, cfg.branch_radius)


def _scatter(key, n: int, cfg: WorldConfig):
    """n uniform ground points (x, y), (n, 2)."""
    kx, ky = jax.random.split(key)
    x = jax.random.uniform(kx, (n,), maxval=cfg.length)
    y = jax.random.uniform(ky, (n,), minval=-cfg.width / 2, maxval=cfg.width / 2)
    return jnp.stack([x, y], -1)


def _rich_forest(key, cfg: WorldConfig) -> World:
    """One rich forest (this section's elements) from a PRNG key; jit/vmap over keys."""
    k_site, k_trunk, k_branch, k_bush, k_rock, k_mound = jax.random.split(key, 6)
    n = cfg.n_slot_trees
    banned = _near_endpoints(cfg)
    xy, r, tree_ok = _thin(k_site, 3 * cfg.n_target, cfg.n_target, n, cfg, cfg.radius_min, cfg.radius_max,
                           banned)  # fmt: skip
    xy = jnp.where(tree_ok[:, None], xy, 0.0)  # padding sites get a finite pose, then stay invalid
    r = jnp.where(tree_ok, r, cfg.radius_min)
    a, b, rad, valid, base, axis = _trunks(k_trunk, xy, r, cfg)
    parts = [(a.reshape(-1, 3), b.reshape(-1, 3), rad.reshape(-1), (valid & tree_ok[:, None]).reshape(-1))]
    if cfg.branches_per_tree:
        ba, bb, br = _branches(k_branch, base, axis, r, cfg)
        ok = jnp.broadcast_to(tree_ok[:, None], br.shape)
        parts.append((ba.reshape(-1, 3), bb.reshape(-1, 3), br.reshape(-1), ok.reshape(-1)))
    if cfg.n_bushes:
        k_xy, k_r, k_z = jax.random.split(k_bush, 3)
        m = cfg.n_bushes
        br = jax.random.uniform(k_r, (m,), minval=cfg.bush_radius[0], maxval=cfg.bush_radius[1])
        c = jnp.concatenate([_scatter(k_xy, m, cfg), (0.5 * br * jax.random.uniform(k_z, (m,)))[:, None]], -1)
        parts.append((c, c, br, jnp.ones(m, bool)))
    if cfg.n_mounds:
        k_xy, k_r, k_h = jax.random.split(k_mound, 3)
        m = cfg.n_mounds
        big = jax.random.uniform(k_r, (m,), minval=cfg.mound_radius[0], maxval=cfg.mound_radius[1])
        rise = jax.random.uniform(k_h, (m,), minval=cfg.mound_height[0], maxval=cfg.mound_height[1])
        c = jnp.concatenate([_scatter(k_xy, m, cfg), (rise - big)[:, None]], -1)
        parts.append((c, c, big, jnp.ones(m, bool)))
    cap_a, cap_b, cap_r, cap_valid = (jnp.concatenate(p) for p in zip(*parts, strict=True))
    start, goal = _endpoints(cfg)
    keep_out = min(cfg.clearance, 0.6 * cfg.altitude)
    for end in (start, goal):  # every episode starts and ends free
        cap_valid &= _capsule_distance(cap_a, cap_b, cap_r, end) >= keep_out
    cap_a = jnp.where(cap_valid[:, None], cap_a, FAR)
    cap_b = jnp.where(cap_valid[:, None], cap_b, FAR)
    cap_r = jnp.where(cap_valid, cap_r, 0.0)
    box = _rocks(k_rock, cfg, start, goal, keep_out)
    trees = jnp.full((1, 3), FAR).at[:, 2].set(0.0)
    return World(trees, jnp.zeros(1, bool), jnp.asarray(cfg.tree_height, jnp.float32), *box,
                 start, goal, cap_a, cap_b, cap_r, cap_valid)  # fmt: skip


def _rocks(key, cfg: WorldConfig, start, goal, keep_out: float):
    """(center_Mx3, half_Mx3, yaw_M, valid_M) of the rocks, one padding slot when there are none."""
    m = cfg.n_rocks
    if not m:
        return jnp.full((1, 3), FAR), jnp.zeros((1, 3)), jnp.zeros(1), jnp.zeros(1, bool)
    k_xy, k_s, k_h, k_yaw = jax.random.split(key, 4)
    side = jax.random.uniform(k_s, (m, 2), minval=cfg.rock_size[0], maxval=cfg.rock_size[1])
    height = side.min(-1) * jax.random.uniform(k_h, (m,), minval=0.3, maxval=0.7)
    xy = _scatter(k_xy, m, cfg)
    center = jnp.concatenate([xy, (0.25 * height)[:, None]], -1)  # half buried
    half = jnp.concatenate([0.5 * side, 0.5 * height[:, None]], -1)
    reach = jnp.linalg.norm(half[:, :2], axis=-1)
    valid = jnp.ones(m, bool)
    for end in (start, goal):
        valid &= jnp.linalg.norm(xy - end[:2], axis=-1) - reach >= keep_out
    center = jnp.where(valid[:, None], center, FAR)
    half = jnp.where(valid[:, None], half, 0.0)
    return center, half, jax.random.uniform(k_yaw, (m,), maxval=math.pi), valid
