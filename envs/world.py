"""A world as data: padded arrays of vertical cylinders (trunks), yawed boxes and capsules, on flat
ground, with the geometric queries everything else asks of it (`clearance`, `collides`,
`capsule_distance`) and `to_mjcf`, the same scene as MuJoCo geoms for reference ray casting and viewing.
envs.forest generates worlds (and re-exports these names: callers find worlds there).

The depth renderer (envs.depth) and the collision check read the arrays directly, so thousands of
different worlds batch in one program. Padding slots sit far away (`FAR`) with zero size and
``valid`` False. A capsule is a segment a-b swept by a radius; a sphere when a == b.

Shape legend: N trees, M boxes, K capsules; ``trees_Nx3`` is (x, y, radius); ``box_center_Mx3``,
``box_half_Mx3`` half extents in the box frame, ``box_yaw_M`` rotation about z; ``cap_a_Kx3``,
``cap_b_Kx3`` the capsules' segment ends, ``cap_r_K`` their radii.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

FAR = 1.0e4  # where padding slots live: beyond any culling range

# A world without capsules holds one padding slot (numpy: no device work at import).
_NO_CAP_X3 = np.full((1, 3), FAR, np.float32)
_NO_CAP_R = np.zeros(1, np.float32)
_NO_CAP_VALID = np.zeros(1, bool)


class World(NamedTuple):
    trees_Nx3: jnp.ndarray  # (x, y, radius), m
    tree_valid_N: jnp.ndarray  # bool
    tree_h: jnp.ndarray  # () trunk height, m
    box_center_Mx3: jnp.ndarray
    box_half_Mx3: jnp.ndarray
    box_yaw_M: jnp.ndarray
    box_valid_M: jnp.ndarray
    start_x3: jnp.ndarray
    goal_x3: jnp.ndarray
    cap_a_Kx3: jnp.ndarray = _NO_CAP_X3  # segment start, m
    cap_b_Kx3: jnp.ndarray = _NO_CAP_X3  # segment end (== start: a sphere), m
    cap_r_K: jnp.ndarray = _NO_CAP_R  # radius, m
    cap_valid_K: jnp.ndarray = _NO_CAP_VALID


def from_arrays(start_x3, goal_x3, trees_Nx3=None, boxes=None, tree_h=8.0, caps=None) -> World:
    """A hand-made world: trees (x, y, r) rows, boxes (center_Mx3, half_Mx3, yaw_M) and capsules
    (a_Kx3, b_Kx3, r_K); None = none."""
    f32 = functools.partial(jnp.asarray, dtype=jnp.float32)
    if trees_Nx3 is None:
        trees, tree_valid = jnp.array([[FAR, FAR, 0.0]]), jnp.zeros(1, bool)
    else:
        trees = f32(trees_Nx3)
        tree_valid = jnp.ones(trees.shape[0], bool)
    if boxes is None:
        center, half, yaw, box_valid = (
            jnp.full((1, 3), FAR),
            jnp.zeros((1, 3)),
            jnp.zeros(1),
            jnp.zeros(1, bool),
        )
    else:
        center, half, yaw = (f32(b) for b in boxes)
        box_valid = jnp.ones(center.shape[0], bool)
    if caps is None:
        cap_a = cap_b = jnp.asarray(_NO_CAP_X3)
        cap_r, cap_valid = jnp.asarray(_NO_CAP_R), jnp.asarray(_NO_CAP_VALID)
    else:
        cap_a, cap_b, cap_r = (f32(c) for c in caps)
        cap_valid = jnp.ones(cap_r.shape[0], bool)
    return World(trees, tree_valid, f32(tree_h), center, half, yaw, box_valid, f32(start_x3), f32(goal_x3),
                 cap_a, cap_b, cap_r, cap_valid)  # fmt: skip


def _box_local(world: World, p_x3):
    """Points in each box's frame, Mx3."""
    d = p_x3 - world.box_center_Mx3
    c, s = jnp.cos(world.box_yaw_M), jnp.sin(world.box_yaw_M)
    return jnp.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], -1)


def clearance(world: World, p_x3):
    """Signed distance from a point to the nearest trunk surface, box or capsule (not the ground), m."""
    dxy = jnp.linalg.norm(world.trees_Nx3[:, :2] - p_x3[:2], axis=-1) - world.trees_Nx3[:, 2]
    above = jnp.maximum(p_x3[2] - world.tree_h, 0.0)
    d_tree = jnp.where(world.tree_valid_N, jnp.hypot(jnp.maximum(dxy, 0.0), above), jnp.inf)
    q = jnp.abs(_box_local(world, p_x3)) - world.box_half_Mx3
    outside = jnp.linalg.norm(jnp.maximum(q, 0.0), axis=-1)
    d_box = outside + jnp.minimum(jnp.max(q, axis=-1), 0.0)
    d_box = jnp.where(world.box_valid_M, d_box, jnp.inf)
    d_cap = jnp.where(world.cap_valid_K, capsule_distance(world, p_x3), jnp.inf)
    return jnp.minimum(jnp.minimum(jnp.min(d_tree), jnp.min(d_box)), jnp.min(d_cap))


def capsule_distance(world: World, p_x3):
    """Signed distance from a point to each capsule's surface, (K,) (padding slots included)."""
    return _capsule_distance(world.cap_a_Kx3, world.cap_b_Kx3, world.cap_r_K, p_x3)


def _capsule_distance(a_Kx3, b_Kx3, r_K, p_x3):
    ab = b_Kx3 - a_Kx3
    ap = p_x3 - a_Kx3
    len2 = jnp.sum(ab * ab, -1)
    s = jnp.clip(jnp.sum(ap * ab, -1) / jnp.where(len2 > 0, len2, 1.0), 0.0, 1.0)
    return jnp.linalg.norm(ap - s[:, None] * ab, axis=-1) - r_K


def collides(world: World, p_x3, radius):
    """The drone centre within trunk radius + radius of a trunk axis, within radius of a box, or
    within radius of the ground."""
    return (clearance(world, p_x3) < radius) | (p_x3[2] < radius)


def to_mjcf(world: World, trunk: str = "cylinder", material: bool = False) -> str:
    """MJCF of one (unbatched) world as static geoms with a ground plane. ``trunk='capsule'`` gives the
    brute-force mjx.ray baseline (mjx.ray ignores cylinders); ``material`` adds the material mjx.ray
    needs. Padding slots are omitted."""
    w = jax.tree.map(np.asarray, world)
    h = float(w.tree_h)
    mat = ' material="m"' if material else ""
    geoms = [f'<geom name="ground" type="plane" size="0 0 1"{mat}/>']
    for i in np.flatnonzero(w.tree_valid_N):
        x, y, r = w.trees_Nx3[i]
        if trunk == "capsule":  # same axis and radius; the hemispherical top is the only difference
            geoms.append(f'<geom type="capsule" size="{r}" fromto="{x} {y} 0 {x} {y} {h}"{mat}/>')
        else:
            geoms.append(f'<geom type="cylinder" size="{r} {h / 2}" pos="{x} {y} {h / 2}"{mat}/>')
    for i in np.flatnonzero(w.box_valid_M):
        (cx, cy, cz), (hx, hy, hz), yaw = w.box_center_Mx3[i], w.box_half_Mx3[i], w.box_yaw_M[i]
        geoms.append(f'<geom type="box" size="{hx} {hy} {hz}" pos="{cx} {cy} {cz}" euler="0 0 {yaw}"{mat}/>')
    for i in np.flatnonzero(w.cap_valid_K):
        a, b, r = w.cap_a_Kx3[i], w.cap_b_Kx3[i], w.cap_r_K[i]
        if np.linalg.norm(b - a) < 1e-6:
            geoms.append(f'<geom type="sphere" size="{r}" pos="{a[0]} {a[1]} {a[2]}"{mat}/>')
        else:
            ends = " ".join(f"{v}" for v in (*a, *b))
            geoms.append(f'<geom type="capsule" size="{r}" fromto="{ends}"{mat}/>')
    assets = '<asset><material name="m"/></asset>' if material else ""
    body = "\n    ".join(geoms)
    return f"""<mujoco model="world">
  <compiler angle="radian"/>
  {assets}
  <worldbody>
    {body}
  </worldbody>
</mujoco>
"""
