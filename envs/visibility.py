"""What the onboard camera can know: a world reduced to the obstacles its depth camera could see.

The privileged expert plans against every obstacle within its 1.6 s horizon: at 8 m/s that reaches
12.8 m ahead and 75 degrees to either side, while the depth camera the student learns from sees 6 m
(z-depth) and 87 degrees. Labels that dodge a trunk the image does not show cannot be learned from
the image: the student averages over them. `seen_world` keeps only the obstacles inside the camera's
view, so an expert planning on it (`ExpertConfig.sensing_limited`) makes labels an observer of the
same frame could make.

An obstacle counts as seen when the renderer's own culling tests keep it for some image tile
(envs.camera: the tile frusta, the camera plane, the `max_range` far plane pulled in to the ground
where a tile looks down; trunks and capsules tested part by part, see `seen_masks`), or when its
surface is within `near_m` of the drone's centre (a trunk just passed, out of the field of view
beside the drone: the previous plan, which the student is conditioned on, was made while it was in
view). Occlusion is not modelled: a trunk hidden behind a nearer one within range counts as seen,
so the limited expert knows slightly more than the image shows, never less.

Shapes as in envs.world: N trees, M boxes, K capsules.
"""

from __future__ import annotations

import jax.numpy as jnp

from envs import camera as cameralib
from envs.world import World, capsule_distance


def _in_view(score_TxN):
    return jnp.any(jnp.isfinite(score_TxN), axis=0)  # some tile keeps it


def seen_masks(world: World, pos_x3, quat_x4, cam: cameralib.CameraConfig, near_m: float, pieces: int = 16):
    """(trees_N, boxes_M, capsules_K) bools: valid and seen from a drone at pos with attitude quat.

    Trunks and capsules are tested as `pieces` stacked parts each: the culling's tests are separate
    half-spaces, so a whole 8 m trunk passes the range test by its top (nearest to a pitched-down
    camera's plane) while only its foot lies in the field of view. Per part the slack is one part long.
    """
    cam_pos, cam_R = cameralib.camera_pose(pos_x3, quat_x4, cam)
    n, k, s = world.trees_Nx3.shape[0], world.cap_r_K.shape[0], pieces
    frac = jnp.arange(s + 1, dtype=jnp.float32) / s
    trees = world.trees_Nx3
    z = world.tree_h * frac  # part j spans z[j]..z[j+1]
    score_t = cameralib.score_cylinders(
        jnp.repeat(trees[:, :2], s, 0), jnp.repeat(trees[:, 2], s), jnp.tile(z[:-1], n), jnp.tile(z[1:], n),
        jnp.repeat(world.tree_valid_N, s), cam_pos, cam_R, cam,
    )  # fmt: skip
    a, ab = world.cap_a_Kx3[:, None], (world.cap_b_Kx3 - world.cap_a_Kx3)[:, None]
    ends = a + ab * frac[None, :, None]  # K x (s+1) x 3
    score_c = cameralib.score_capsules(
        ends[:, :-1].reshape(-1, 3), ends[:, 1:].reshape(-1, 3), jnp.repeat(world.cap_r_K, s),
        jnp.repeat(world.cap_valid_K, s), cam_pos, cam_R, cam,
    )  # fmt: skip
    score_b = cameralib.score_boxes(
        world.box_center_Mx3, world.box_half_Mx3, world.box_yaw_M, world.box_valid_M, cam_pos, cam_R, cam
    )
    # Distance from the drone to each obstacle's surface, for the ones beside it: horizontal for
    # trunks (they stand from the ground up), a lower bound for boxes (centre distance less the half
    # diagonal: no box within near_m is missed), exact for capsules.
    d_tree = jnp.linalg.norm(trees[:, :2] - pos_x3[:2], axis=-1) - trees[:, 2]
    d_box = jnp.linalg.norm(world.box_center_Mx3 - pos_x3, axis=-1) - jnp.linalg.norm(
        world.box_half_Mx3, axis=-1
    )
    d_cap = capsule_distance(world, pos_x3)
    seen_t = _in_view(score_t).reshape(n, s).any(-1) | (d_tree <= near_m)
    seen_c = _in_view(score_c).reshape(k, s).any(-1) | (d_cap <= near_m)
    return (
        world.tree_valid_N & seen_t,
        world.box_valid_M & (_in_view(score_b) | (d_box <= near_m)),
        world.cap_valid_K & seen_c,
    )


def seen_world(world: World, pos_x3, quat_x4, cam: cameralib.CameraConfig, near_m: float) -> World:
    """`world` with every obstacle the camera could not see marked invalid (per world; vmap it)."""
    trees, boxes, caps = seen_masks(world, pos_x3, quat_x4, cam, near_m)
    return world._replace(tree_valid_N=trees, box_valid_M=boxes, cap_valid_K=caps)
