"""The 25-d state-goal vector s of the paper's eq. (1) and the yaw-only ego frame (DESIGN.md).

Layout: ``[p0(3), v0(3), a0(3), j0(3), q(4, wxyz), pg(3), vg(3), ag(3)]``, all in the ego frame: origin at
the drone, rotated by the drone's yaw only (x forward, y left, z up). Roll and pitch stay in q.

Shape legend: ``...`` any leading batch dims; ``x3`` a 3-vector; ``x4`` a (w, x, y, z) quaternion;
``3x3`` a rotation matrix; ``Nx3`` N points; ``x25`` the state-goal vector.
Every function broadcasts over leading dims and is jit/vmap-safe.
"""

from __future__ import annotations

import jax.numpy as jnp

# The layout (P0, ..., AG, DIM) has its one home in the JAX-free fpjax.base.geometry, whose numpy twin
# builds the same vector; `split` below reads it from there.
from fpjax.base.geometry import A0, AG, FIELDS, J0, P0, PG, V0, VG, Q


def quat_mul(a_x4, b_x4):
    """Hamilton product a * b of (w, x, y, z) quaternions."""
    aw, ax, ay, az = jnp.moveaxis(a_x4, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b_x4, -1, 0)
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_to_mat(q_x4):
    """Rotation matrix R (body to world) of a unit quaternion, ...x3x3."""
    w, x, y, z = jnp.moveaxis(q_x4, -1, 0)
    r = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(row, axis=-1) for row in r], axis=-2)


def yaw_of_quat(q_x4):
    """Heading angle (rotation about world z) of the body x axis, radians."""
    w, x, y, z = jnp.moveaxis(q_x4, -1, 0)
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def yaw_quat(yaw):
    """Quaternion of a pure rotation by yaw about z, ...x4."""
    h = 0.5 * jnp.asarray(yaw)
    zero = jnp.zeros_like(h)
    return jnp.stack([jnp.cos(h), zero, zero, jnp.sin(h)], axis=-1)


def world_to_ego_vec(v_x3, yaw):
    """Rotate a free vector (velocity, acceleration) from world into the ego frame."""
    yaw = jnp.asarray(yaw)
    c, s = jnp.cos(yaw)[..., None], jnp.sin(yaw)[..., None]
    vx, vy, vz = v_x3[..., 0:1], v_x3[..., 1:2], v_x3[..., 2:3]
    return jnp.concatenate([c * vx + s * vy, -s * vx + c * vy, vz], axis=-1)


def ego_to_world_vec(v_x3, yaw):
    """Inverse of `world_to_ego_vec`."""
    return world_to_ego_vec(v_x3, -yaw)


def world_to_ego_points(pts_Nx3, origin_x3, yaw):
    """Points from world into the ego frame at origin with heading yaw (origin/yaw broadcast over N)."""
    yaw = jnp.asarray(yaw)
    return world_to_ego_vec(pts_Nx3 - origin_x3[..., None, :], yaw[..., None])


def ego_to_world_points(pts_Nx3, origin_x3, yaw):
    """Inverse of `world_to_ego_points`."""
    yaw = jnp.asarray(yaw)
    return ego_to_world_vec(pts_Nx3, yaw[..., None]) + origin_x3[..., None, :]


def ego_quat(q_x4):
    """Attitude relative to the ego frame: yaw removed, roll and pitch kept, w >= 0."""
    q_rel = quat_mul(yaw_quat(-yaw_of_quat(q_x4)), q_x4)
    return q_rel * jnp.where(q_rel[..., :1] < 0, -1.0, 1.0)


def build(p_x3, v_x3, a_x3, j_x3, q_x4, pg_x3, vg_x3=None, ag_x3=None):
    """State-goal vector s (...x25) in the ego frame from world-frame quantities.

    p, v, a, j: drone position and derivatives; q: attitude (body to world); pg, vg, ag: goal
    position, velocity and acceleration (vg, ag default to zero, a goal to stop at).
    """
    yaw = yaw_of_quat(q_x4)
    vg_x3 = jnp.zeros_like(pg_x3) if vg_x3 is None else vg_x3
    ag_x3 = jnp.zeros_like(pg_x3) if ag_x3 is None else ag_x3
    parts = [
        jnp.zeros_like(p_x3),
        world_to_ego_vec(v_x3, yaw),
        world_to_ego_vec(a_x3, yaw),
        world_to_ego_vec(j_x3, yaw),
        ego_quat(q_x4),
        world_to_ego_vec(pg_x3 - p_x3, yaw),
        world_to_ego_vec(vg_x3, yaw),
        world_to_ego_vec(ag_x3, yaw),
    ]
    return jnp.concatenate(parts, axis=-1)


def split(s_x25):
    """Dict of the named fields of s (views, no copies)."""
    return {name: s_x25[..., sl] for name, sl in zip(FIELDS, (P0, V0, A0, J0, Q, PG, VG, AG), strict=True)}
