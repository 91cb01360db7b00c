"""Quaternions and the yaw-only ego frame in numpy, float64: the host-side twin of fpjax.statevec.

Quaternions are (w, x, y, z), body to world; the ego frame and the 25-d state-goal vector are those of
DESIGN.md and fpjax.statevec (traced code uses that module, host code this one).

Shape legend: ``...`` leading dims, ``x3`` vector, ``x4`` quaternion, ``3x3`` rotation, N points.
"""

from __future__ import annotations

import numpy as np

# The state-goal vector's layout (DESIGN.md): [p0, v0, a0, j0, q (wxyz), pg, vg, ag], ego frame.
P0 = slice(0, 3)
V0 = slice(3, 6)
A0 = slice(6, 9)
J0 = slice(9, 12)
Q = slice(12, 16)
PG = slice(16, 19)
VG = slice(19, 22)
AG = slice(22, 25)
DIM = 25
FIELDS = ("p0", "v0", "a0", "j0", "q", "pg", "vg", "ag")


def quat_to_rot(q_wxyz) -> np.ndarray:
    """Unit quaternions (..., 4) wxyz -> rotation matrices (..., 3, 3), float64."""
    w, x, y, z = np.moveaxis(np.asarray(q_wxyz, np.float64), -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(r, -1) for r in rows], -2)


def yaw_of_quat(q_x4) -> np.ndarray:
    w, x, y, z = np.moveaxis(np.asarray(q_x4, np.float64), -1, 0)
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def quat_mul(a_x4, b_x4):
    aw, ax, ay, az = np.moveaxis(np.asarray(a_x4, np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b_x4, np.float64), -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def world_to_ego_vec(v_x3, yaw):
    """A free vector (velocity, acceleration) rotated from world into the yaw-only ego frame."""
    v = np.asarray(v_x3, np.float64)
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    return np.concatenate(
        [c * v[..., :1] + s * v[..., 1:2], -s * v[..., :1] + c * v[..., 1:2], v[..., 2:]], -1
    )


def world_to_ego_points(pts_Nx3, origin_x3, yaw):
    return world_to_ego_vec(
        np.asarray(pts_Nx3, np.float64) - np.asarray(origin_x3)[..., None, :], yaw[..., None]
    )


def ego_to_world_points(pts_Nx3, origin_x3, yaw):
    return world_to_ego_vec(pts_Nx3, -np.asarray(yaw)[..., None]) + np.asarray(origin_x3)[..., None, :]


def yaw_quat(yaw) -> np.ndarray:
    """Quaternion of a pure rotation by yaw about z, ...x4."""
    h = 0.5 * np.asarray(yaw, np.float64)
    zero = np.zeros_like(h)
    return np.stack([np.cos(h), zero, zero, np.sin(h)], -1)


def ego_quat(q_x4):
    """Attitude relative to the ego frame: yaw removed, roll and pitch kept, w >= 0."""
    q_rel = quat_mul(yaw_quat(-yaw_of_quat(q_x4)), q_x4)
    return q_rel * np.where(q_rel[..., :1] < 0, -1.0, 1.0)


def state_goal(p_x3, v_x3, a_x3, j_x3, q_x4, pg_x3, vg_x3=None, ag_x3=None) -> np.ndarray:
    """The 25-d state-goal vector s in the ego frame from world-frame quantities (fpjax.statevec.build).

    q is the attitude (body to world, unit); goal velocity and acceleration default to zero."""
    q = np.asarray(q_x4, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    yaw = yaw_of_quat(q)
    p = np.asarray(p_x3, np.float64)
    vg = np.zeros_like(p) if vg_x3 is None else vg_x3
    ag = np.zeros_like(p) if ag_x3 is None else ag_x3
    parts = [np.zeros_like(p), world_to_ego_vec(v_x3, yaw), world_to_ego_vec(a_x3, yaw)]
    parts += [world_to_ego_vec(j_x3, yaw), ego_quat(q), world_to_ego_vec(np.asarray(pg_x3) - p, yaw)]
    parts += [world_to_ego_vec(vg, yaw), world_to_ego_vec(ag, yaw)]
    return np.concatenate(parts, -1)
