"""The depth camera of envs.depth as one Pallas kernel per tile: work in proportion to what is in view.

envs.depth ray-casts every pixel against a fixed K = 16 trunk slots per tile, because XLA needs static
shapes; in forests a tile holds 2.4 culling survivors on average, so most of that work is on empty
slots. Here the culling and the compaction of the survivors stay in XLA (``envs.camera.cull``, then a
cumulative-sum scatter: no sort and no K), and one Pallas program per tile loops over exactly its own
survivors (a dynamic trip count) with all of the tile's pixels as one vector. There is no fallback
loop because there is no K to overflow.

Same camera, conventions and output as envs.depth (planar z-depth, 0.0 = no return within
max_range); the geometry differs only in rounding:
- a trunk's near root is ``(-b/2 - sqrt(disc)) / a`` with ``1 / a`` formed once per pixel, not the
  cancellation-free ``c / q`` with a division per (pixel, trunk). Its absolute error is about
  eps x (distance to the ray's closest approach), under a micrometre at 6 m.
- a box's slab test forms ``1 / dz`` once per pixel.
- a capsule's roots are ``(-b/2 - sqrt(disc)) / a`` likewise (``1 / |d|^2`` once per pixel for its end
  spheres); its cross-axis offset is formed once per capsule, as in envs.depth.

On a GPU the kernel compiles through Triton; elsewhere ``interpret=True`` runs it in Pallas's
interpreter (tests, CPU). Triton needs power-of-two blocks, so pixels per tile, trees and boxes are
padded to powers of two and the padding is never read (pixels) or never listed (obstacles).

Shape legend: T tiles, P pixels per tile (P2 padded), N trees (N2 padded), M boxes (M2 padded),
K capsules (K2 padded).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl

from envs import camera
from envs.forest import World

INF = float("inf")
TINY = 1e-12  # as envs.depth.ray_boxes: a ray component below this is treated as this
_CAM = 16  # camera record: position (3), rotation rows (9), trunk height, 3 unused


def _pow2(n: int) -> int:
    return 1 << max(0, int(n - 1).bit_length())


def _compact(score_TxN, n_pad: int):
    """Indices of each tile's culling survivors, first ``count`` entries valid (T, n_pad), and count (T,)."""
    vis = jnp.isfinite(score_TxN)
    slot = jnp.where(vis, jnp.cumsum(vis, axis=1) - 1, n_pad)  # n_pad: out of range, dropped
    rows = jnp.arange(score_TxN.shape[0])[:, None]
    cols = jnp.broadcast_to(jnp.arange(score_TxN.shape[1], dtype=jnp.int32), score_TxN.shape)
    order = jnp.zeros((score_TxN.shape[0], n_pad), jnp.int32).at[rows, slot].set(cols, mode="drop")
    return order, jnp.sum(vis, axis=1, dtype=jnp.int32)


def _kernel(cam_ref, mu_ref, mv_ref, trees_ref, torder_ref, boxes_ref, border_ref, caps_ref, corder_ref,
            count_ref, out_ref, *, max_range: float):  # fmt: skip
    px, py, pz = cam_ref[0], cam_ref[1], cam_ref[2]
    h = cam_ref[12]
    mu, mv = mu_ref[...], mv_ref[...]  # (1, P2) camera-frame ray components -u, -v
    dx = cam_ref[3] + mu * cam_ref[4] + mv * cam_ref[5]
    dy = cam_ref[6] + mu * cam_ref[7] + mv * cam_ref[8]
    dz = cam_ref[9] + mu * cam_ref[10] + mv * cam_ref[11]
    down = dz < 0
    t = jnp.where(down & (pz > 0), pz / jnp.where(down, -dz, 1.0), INF)  # ground plane z = 0

    # Trunks: per-pixel terms once, then per survivor a few multiply-adds and one square root.
    a = dx * dx + dy * dy
    inv_a = 1.0 / jnp.maximum(a, TINY)
    t_cap = (h - pz) / jnp.where(down, dz, -1.0)  # the shared top-cap plane z = h
    cap_seen = down & (pz > h)

    def tree(j, t):
        i = torder_ref[0, j]
        ox, oy, r = px - trees_ref[i, 0], py - trees_ref[i, 1], trees_ref[i, 2]
        c = ox * ox + oy * oy - r * r  # > 0: the camera is outside the trunk
        half_b = dx * ox + dy * oy
        disc = half_b * half_b - a * c
        t_side = (-half_b - jnp.sqrt(jnp.maximum(disc, 0.0))) * inv_a
        z = pz + t_side * dz
        side = (c > 0) & (half_b < 0) & (disc >= 0) & (z >= 0) & (z <= h)
        cx, cy = ox + t_cap * dx, oy + t_cap * dy
        cap = cap_seen & (cx * cx + cy * cy <= r * r)
        return jnp.minimum(t, jnp.minimum(jnp.where(side, t_side, INF), jnp.where(cap, t_cap, INF)))

    t = jax.lax.fori_loop(0, count_ref[0, 0], tree, t)

    inv_dz = 1.0 / jnp.where(jnp.abs(dz) < TINY, TINY, dz)

    def box(j, t):
        i = border_ref[0, j]
        co, si = boxes_ref[i, 6], boxes_ref[i, 7]
        rx, ry, rz = px - boxes_ref[i, 0], py - boxes_ref[i, 1], pz - boxes_ref[i, 2]
        o_l = (co * rx + si * ry, -si * rx + co * ry, rz)
        dxl, dyl = co * dx + si * dy, -si * dx + co * dy
        invs = (
            1.0 / jnp.where(jnp.abs(dxl) < TINY, TINY, dxl),
            1.0 / jnp.where(jnp.abs(dyl) < TINY, TINY, dyl),
            inv_dz,
        )
        near, far = -INF, INF
        for ax in range(3):
            half = boxes_ref[i, 3 + ax]
            t1, t2 = (-half - o_l[ax]) * invs[ax], (half - o_l[ax]) * invs[ax]
            near, far = jnp.maximum(near, jnp.minimum(t1, t2)), jnp.minimum(far, jnp.maximum(t1, t2))
        return jnp.minimum(t, jnp.where((near > 0) & (far >= near), near, INF))

    t = jax.lax.fori_loop(0, count_ref[0, 1], box, t)

    dd = dx * dx + dy * dy + dz * dz
    inv_dd = 1.0 / dd

    def sphere_hit(ox, oy, oz, r2):
        c = ox * ox + oy * oy + oz * oz - r2
        hb = dx * ox + dy * oy + dz * oz
        disc = hb * hb - dd * c
        ts = (-hb - jnp.sqrt(jnp.maximum(disc, 0.0))) * inv_dd
        return jnp.where((c > 0) & (hb < 0) & (disc >= 0), ts, INF), c <= 0

    def capsule(j, t):
        i = corder_ref[0, j]
        ux, uy, uz, length, r = caps_ref[i, 3], caps_ref[i, 4], caps_ref[i, 5], caps_ref[i, 6], caps_ref[i, 7]
        ox, oy, oz = px - caps_ref[i, 0], py - caps_ref[i, 1], pz - caps_ref[i, 2]
        oa_u = ox * ux + oy * uy + oz * uz
        qx, qy, qz = ox - oa_u * ux, oy - oa_u * uy, oz - oa_u * uz  # the origin's offset across the axis
        r2 = r * r
        c_body = qx * qx + qy * qy + qz * qz - r2
        d_u = dx * ux + dy * uy + dz * uz
        half_b = dx * qx + dy * qy + dz * qz
        a_body = dd - d_u * d_u
        disc = half_b * half_b - a_body * c_body
        t_body = (-half_b - jnp.sqrt(jnp.maximum(disc, 0.0))) / jnp.maximum(a_body, TINY)
        s = oa_u + t_body * d_u
        body = (length > 0) & (c_body > 0) & (half_b < 0) & (disc >= 0) & (s >= 0) & (s <= length)
        t_a, in_a = sphere_hit(ox, oy, oz, r2)
        t_b, in_b = sphere_hit(ox - length * ux, oy - length * uy, oz - length * uz, r2)
        inside = ((c_body <= 0) & (oa_u >= 0) & (oa_u <= length)) | in_a | in_b
        hit = jnp.minimum(jnp.where(body, t_body, INF), jnp.minimum(t_a, t_b))
        return jnp.minimum(t, jnp.where(inside, INF, hit))

    t = jax.lax.fori_loop(0, count_ref[0, 2], capsule, t)
    out_ref[...] = jnp.where(t <= max_range, t, 0.0)


def _camera_record(world: World, cam_pos_x3, cam_R_3x3):
    pad = jnp.zeros((_CAM - 13,), jnp.float32)
    parts = [cam_pos_x3, cam_R_3x3.reshape(9), jnp.reshape(world.tree_h, (1,)), pad]
    return jnp.concatenate([jnp.asarray(p, jnp.float32) for p in parts])


def _obstacles(world: World):
    """Trees (N2, 4): x, y, radius, 0; boxes (M2, 8): centre, half extents, cos yaw, sin yaw;
    capsules (K2, 8): end a, unit axis, length, radius."""
    n, m, k = world.trees_Nx3.shape[0], world.box_center_Mx3.shape[0], world.cap_r_K.shape[0]
    trees = jnp.pad(world.trees_Nx3, ((0, _pow2(n) - n), (0, 1)))
    yaw = world.box_yaw_M
    boxes = jnp.concatenate(
        [world.box_center_Mx3, world.box_half_Mx3, jnp.cos(yaw)[:, None], jnp.sin(yaw)[:, None]], axis=1
    )
    ab = world.cap_b_Kx3 - world.cap_a_Kx3
    length = jnp.linalg.norm(ab, axis=-1)
    u = ab / jnp.where(length > 0, length, 1.0)[:, None]
    caps = jnp.concatenate([world.cap_a_Kx3, u, length[:, None], world.cap_r_K[:, None]], axis=1)
    f32 = lambda x, rows: jnp.pad(x, ((0, _pow2(rows) - rows), (0, 0))).astype(jnp.float32)  # noqa: E731
    return trees.astype(jnp.float32), f32(boxes, m), f32(caps, k)


def render_with_stats(world: World, cam_pos_x3, cam_R_3x3, cfg: camera.CameraConfig, *,
                      interpret: bool | None = None):  # fmt: skip
    """Depth (H, W) and the per-tile culling survivor counts of trees, boxes and capsules, as envs.depth's.
    vmap it over worlds (Pallas batches the grid). ``interpret``: None runs Triton on a GPU and the
    interpreter elsewhere."""
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    dirs = camera.tile_pixels(cfg)  # (T, P, 3), camera frame
    n_tiles, n_pix = dirs.shape[:2]
    p2 = _pow2(n_pix)
    mu, mv = (jnp.asarray(np.pad(dirs[..., k], ((0, 0), (0, p2 - n_pix)))) for k in (1, 2))
    score_t, score_b, score_c = camera.cull(world, cam_pos_x3, cam_R_3x3, cfg)
    trees, boxes, caps = _obstacles(world)
    torder, tcount = _compact(score_t, trees.shape[0])
    border, bcount = _compact(score_b, boxes.shape[0])
    corder, ccount = _compact(score_c, caps.shape[0])
    counts = jnp.stack([tcount, bcount, ccount, jnp.zeros_like(tcount)], axis=1)  # (T, 4): powers of two
    whole = lambda shape: pl.BlockSpec(shape, lambda t: (0,) * len(shape))  # noqa: E731
    per_tile = lambda width: pl.BlockSpec((1, width), lambda t: (t, 0))  # noqa: E731
    params = None
    if not interpret:  # Triton's parameters also pick the Triton backend: without them it is Mosaic GPU's
        from jax.experimental.pallas import triton as pl_triton

        params = pl_triton.CompilerParams(num_warps=4)
    out = pl.pallas_call(
        functools.partial(_kernel, max_range=float(cfg.max_range)),
        out_shape=jax.ShapeDtypeStruct((n_tiles, p2), jnp.float32),
        grid=(n_tiles,),
        in_specs=[
            whole((_CAM,)),
            per_tile(p2),
            per_tile(p2),
            whole(trees.shape),
            per_tile(trees.shape[0]),
            whole(boxes.shape),
            per_tile(boxes.shape[0]),
            whole(caps.shape),
            per_tile(caps.shape[0]),
            per_tile(4),
        ],
        out_specs=per_tile(p2),
        interpret=interpret,
        compiler_params=params,
        name="depth_tiles",
    )(_camera_record(world, cam_pos_x3, cam_R_3x3), mu, mv, trees, torder, boxes, border, caps, corder,
      counts)  # fmt: skip
    return camera.untile(out[:, :n_pix], cfg), tcount, bcount, ccount
