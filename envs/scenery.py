"""Rich forests: leaning and forked trunks, branches, bushes, rocks and uneven ground, as padded arrays.

The trunk sites come from the same Matern-II thinning as envs.forest's cylinders (`forest._thin`), so a
rich forest of sparsity s keeps one trunk per s square metres; everything else is added to them:

  trunk    a capsule from just below the ground to ``tree_height``, leaning by U(0, lean_max_deg)
           toward a uniform azimuth (a stem slot; its two limb slots are padding)
  fork     with probability fork_fraction the stem ends at U(1.8, 4) m and two limbs of 0.7 x its
           radius diverge by U(12, 30) deg either side of its axis, in a random plane, up to the height
  branch   branches_per_tree thin capsules leaving the stem at U(branch_height), toward a uniform
           azimuth, elevation U(-15, 40) deg, length U(branch_length), radius U(branch_radius):
           thin obstacles at flight height, the hard case for a 160x96 depth image
  bush     a sphere of radius U(bush_radius), its centre U(0, 0.5) r above the ground
  rock     a low yawed box (side U(rock_size), height 0.3-0.7 of it, half buried)
  mound    uneven ground: a sphere of radius R ~ U(mound_radius) buried so that its cap rises
           U(mound_height) above z = 0

Capsules, spheres (capsules with a == b) and boxes render in the batched camera (envs.depth,
envs.depth_pallas), collide through `forest.clearance`, and the expert plans around them with the same
clearance. No capsule comes within ``min(clearance, 0.6 altitude)`` of the start or goal point (those
are padded instead), so every episode starts free. Shapes as in envs.forest; K = n_caps.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from envs import forest

# Named scene kinds: WorldConfig keyword sets added to a forest's sparsity. "rich" is the training and
# test mix of section 1 of the sim-to-real issue (its test grid: train.evaluate --rich).
SCENES = {
    "plain": {},
    "rich": {
        "lean_max_deg": 15.0,
        "fork_fraction": 0.3,
        "branches_per_tree": 2,
        "bush_sparsity": 40.0,
        "rock_sparsity": 60.0,
        "mound_sparsity": 80.0,
    },
}


def scene(name: str, field: str = "scene") -> dict:
    """The WorldConfig keywords of a named scene kind."""
    if name not in SCENES:
        raise ValueError(f"{field}={name!r} must be one of {tuple(SCENES)}")
    return dict(SCENES[name])


def _unit(azimuth, elevation):
    """Unit vectors from azimuth (about z from +x) and elevation (from the horizontal plane), (..., 3)."""
    ce = jnp.cos(elevation)
    return jnp.stack([ce * jnp.cos(azimuth), ce * jnp.sin(azimuth), jnp.sin(elevation)], -1)


def _trunks(key, xy_Nx2, r_N, cfg: forest.WorldConfig):
    """Stem and limb capsules of every trunk: (a, b, r, valid) each of shape (N, 3, ...)."""
    n = r_N.shape[0]
    k_lean, k_az, k_fork, k_fh, k_spread, k_plane = jax.random.split(key, 6)
    lean = jnp.radians(cfg.lean_max_deg) * jax.random.uniform(k_lean, (n,))
    az = jax.random.uniform(k_az, (n,), maxval=2 * math.pi)
    axis_Nx3 = _unit(az, 0.5 * math.pi - lean)
    base = jnp.concatenate([xy_Nx2, jnp.zeros((n, 1))], -1) - r_N[:, None] * axis_Nx3  # reaches below z = 0
    h = cfg.tree_height
    top = base + (h + r_N)[:, None] / axis_Nx3[:, 2:3] * axis_Nx3  # up to z = h
    forked = jax.random.uniform(k_fork, (n,)) < cfg.fork_fraction
    fork_h = jax.random.uniform(k_fh, (n,), minval=1.8, maxval=4.0)
    fork = base + (fork_h + r_N)[:, None] / axis_Nx3[:, 2:3] * axis_Nx3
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


def _branches(key, base_Nx3, axis_Nx3, r_N, cfg: forest.WorldConfig):
    """Branch capsules (N, branches_per_tree, ...) leaving each stem."""
    n, k = r_N.shape[0], cfg.branches_per_tree
    k_h, k_az, k_el, k_len, k_r = jax.random.split(key, 5)
    u = lambda kk, lohi: jax.random.uniform(kk, (n, k), minval=lohi[0], maxval=lohi[1])  # noqa: E731
    height = u(k_h, cfg.branch_height)
    start = (
        base_Nx3[:, None] + (height + r_N[:, None])[..., None] / axis_Nx3[:, None, 2:3] * axis_Nx3[:, None]
    )
    d = _unit(u(k_az, (0.0, 2 * math.pi)), jnp.radians(u(k_el, (-15.0, 40.0))))
    end = start + (u(k_len, cfg.branch_length) + r_N[:, None])[..., None] * d
    return start, end, u(k_r, cfg.branch_radius)


def _scatter(key, n: int, cfg: forest.WorldConfig):
    """n uniform ground points (x, y), (n, 2)."""
    kx, ky = jax.random.split(key)
    x = jax.random.uniform(kx, (n,), maxval=cfg.length)
    y = jax.random.uniform(ky, (n,), minval=-cfg.width / 2, maxval=cfg.width / 2)
    return jnp.stack([x, y], -1)


def rich_forest(key, cfg: forest.WorldConfig) -> forest.World:
    """One rich forest (see the module docstring) from a PRNG key; jit/vmap over keys."""
    k_site, k_trunk, k_branch, k_bush, k_rock, k_mound = jax.random.split(key, 6)
    n = cfg.n_slot_trees
    banned = forest._near_endpoints(cfg)
    xy, r, tree_ok = forest._thin(k_site, 3 * cfg.n_target, cfg.n_target, n, cfg, cfg.radius_min,
                                  cfg.radius_max, banned)  # fmt: skip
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
    start, goal = forest._endpoints(cfg)
    probe = forest.World(*forest.from_arrays(start, goal)[:9], cap_a, cap_b, cap_r, cap_valid)
    keep_out = min(cfg.clearance, 0.6 * cfg.altitude)
    for end in (start, goal):  # every episode starts and ends free
        cap_valid &= forest.capsule_distance(probe, end) >= keep_out
    cap_a = jnp.where(cap_valid[:, None], cap_a, forest.FAR)
    cap_b = jnp.where(cap_valid[:, None], cap_b, forest.FAR)
    cap_r = jnp.where(cap_valid, cap_r, 0.0)
    box = _rocks(k_rock, cfg, start, goal, keep_out)
    trees = jnp.full((1, 3), forest.FAR).at[:, 2].set(0.0)
    return forest.World(trees, jnp.zeros(1, bool), jnp.asarray(cfg.tree_height, jnp.float32), *box,
                        start, goal, cap_a, cap_b, cap_r, cap_valid)  # fmt: skip


def _rocks(key, cfg: forest.WorldConfig, start, goal, keep_out: float):
    """(center_Mx3, half_Mx3, yaw_M, valid_M) of the rocks, one padding slot when there are none."""
    m = cfg.n_rocks
    if not m:
        return jnp.full((1, 3), forest.FAR), jnp.zeros((1, 3)), jnp.zeros(1), jnp.zeros(1, bool)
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
    center = jnp.where(valid[:, None], center, forest.FAR)
    half = jnp.where(valid[:, None], half, 0.0)
    return center, half, jax.random.uniform(k_yaw, (m,), maxval=math.pi), valid
