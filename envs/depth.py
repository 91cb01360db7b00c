"""Batched depth camera: analytic ray casting against the ground plane, vertical cylinders, boxes and
capsules (spheres included).

A D455-like pinhole camera (160x96, hfov 87 deg, vfov 56.5 deg as the D455's 424x240 resized to it,
principal point at the image centre)
at the front of the body, optical axis along body x. Output is planar z-depth along the optical axis
in metres; a pixel with no return within ``max_range`` reads 0.0 (DESIGN.md). Each pixel ray is
``R_cam @ (1, -u, -v)``: its forward component is 1, so the ray parameter at a hit *is* the z-depth.

Culling (envs.camera, shared with envs.depth_pallas), per image tile (default 8 vertical strips of 20
columns): every obstacle is tested against the tile's frustum (four side planes, the camera plane, and
a far plane at max_range, pulled in to the ground hit when the whole tile looks down) with the exact
support function of a box, a vertical cylinder or a capsule. Survivors are ranked by nearest depth and the
``k_trees`` / ``k_boxes`` / ``k_caps`` nearest are selected with `lax.top_k`, so per-pixel work is O(K), not
O(forest). If more survive, a `lax.while_loop` casts the rest in further chunks of K, nearest first:
no obstacle is ever dropped, and the loop runs zero times when K suffices. K = 16 trunks and 12 boxes
cover every tile in tests at sparsity 10 and 15 and indoors with roll and pitch up to 0.45 rad; steeper
attitudes see deeper (the z-depth limit reaches far along rays above a pitched-down axis) and use the
fallback.

On a GPU the default ``CameraConfig.backend="auto"`` renders with envs.depth_pallas instead: the same
culling, then one kernel per tile that casts only that tile's survivors (no K, no fallback loop).

Shape legend: H x W image, T tiles, P pixels (P_t per tile), K selected obstacles, N trees, M boxes;
``dirs_3xTxP`` ray direction components (dx, dy, dz), ``t_PxK`` hit parameters, ``R_3x3`` camera to
world (columns: forward, left, up).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import camera
from envs.forest import World

_HI = jax.lax.Precision.HIGHEST  # true float32 dots: a GPU's default rounds them to TF32 (fpjax.bernstein)

INF = jnp.inf


def _world_dirs(cfg: camera.CameraConfig, cam_R_3x3):
    """World-frame ray components (dx, dy, dz), each (T, P_t), of every tile's pixels.

    Written as broadcast multiply-adds of the constant camera-frame rays (1, -u, -v), not as a matmul:
    XLA then fuses them into each consumer instead of writing a (B, T, P, 3) array to memory and
    reading it back for every obstacle test.
    """
    d = camera.tile_pixels(cfg)
    mu, mv = jnp.asarray(d[..., 1]), jnp.asarray(d[..., 2])  # -u, -v
    return tuple(cam_R_3x3[i, 0] + mu * cam_R_3x3[i, 1] + mv * cam_R_3x3[i, 2] for i in range(3))


def ray_cylinders(o_x3, d_P3, trees_Kx3, h):
    """Ray parameter of the first hit on each vertical cylinder (side or top cap), (P, K); inf if none.
    ``d_P3`` is the rays' world components (dx, dy, dz), each (P,)."""
    ox = o_x3[0] - trees_Kx3[:, 0]
    oy = o_x3[1] - trees_Kx3[:, 1]
    r = trees_Kx3[:, 2]
    dx, dy, dz = (c[:, None] for c in d_P3)
    a = dx * dx + dy * dy
    half_b = dx * ox + dy * oy
    c = ox * ox + oy * oy - r * r
    disc = half_b * half_b - a * c
    # Near root c / q with q = -half_b + sqrt(disc): no cancellation when the cylinder is ahead (b < 0).
    q = -half_b + jnp.sqrt(jnp.maximum(disc, 0.0))
    t_side = c / jnp.where(q > 0, q, 1.0)
    z = o_x3[2] + t_side * dz
    side_ok = (c > 0) & (half_b < 0) & (disc >= 0) & (z >= 0) & (z <= h)
    t_cap = (h - o_x3[2]) / jnp.where(dz < 0, dz, -1.0)
    cx, cy = ox + t_cap * dx, oy + t_cap * dy
    cap_ok = (o_x3[2] > h) & (dz < 0) & (cx * cx + cy * cy <= r * r)
    return jnp.minimum(jnp.where(side_ok, t_side, INF), jnp.where(cap_ok, t_cap, INF))


def ray_boxes(o_x3, d_P3, center_Kx3, half_Kx3, yaw_K):
    """Ray parameter of the entry point into each yawed box, (P, K); inf if none or inside.
    ``d_P3`` as in `ray_cylinders`. Slabs per axis, never a stacked (P, K, 3) array."""
    c, s = jnp.cos(yaw_K), jnp.sin(yaw_K)
    rel = o_x3 - center_Kx3
    o_l = (c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2])
    # Per box, once: without the barrier XLA fuses the cos and sin into the per-pixel loop and
    # recomputes them for every pixel (20 % of a forest frame on the CPU, with one padded box).
    c, s, o_l = jax.lax.optimization_barrier((c, s, o_l))
    dx, dy, dz = (d[:, None] for d in d_P3)
    d_l = (c * dx + s * dy, -s * dx + c * dy, dz)
    tiny = 1e-12
    t_near, t_far = -INF, INF
    for a in range(3):
        inv = 1.0 / jnp.where(jnp.abs(d_l[a]) < tiny, tiny, d_l[a])
        t1 = (-half_Kx3[:, a] - o_l[a]) * inv
        t2 = (half_Kx3[:, a] - o_l[a]) * inv
        t_near = jnp.maximum(t_near, jnp.minimum(t1, t2))
        t_far = jnp.minimum(t_far, jnp.maximum(t1, t2))
    return jnp.where((t_near > 0) & (t_far >= t_near), t_near, INF)


def ray_capsules(o_x3, d_P3, a_Kx3, b_Kx3, r_K):
    """Ray parameter of the first hit on each capsule (its body or either end sphere), (P, K); inf if
    none or if the ray starts inside. ``d_P3`` as in `ray_cylinders`; a capsule with a == b is a sphere.

    The capsule is the union of the finite cylinder about a-b and the two spheres, so its first hit is
    the least of theirs. Per capsule the origin's offset across the axis is formed once (``o_perp``),
    so the per-pixel terms are dot products with it: no cancellation between large squares.
    """
    ab = b_Kx3 - a_Kx3
    length = jnp.sqrt(jnp.sum(ab * ab, -1))
    u = ab / jnp.where(length > 0, length, 1.0)[:, None]
    oa = o_x3 - a_Kx3
    oa_u = jnp.sum(oa * u, -1)
    o_perp = oa - oa_u[:, None] * u
    r2 = r_K * r_K
    dx, dy, dz = (c[:, None] for c in d_P3)
    dd = dx * dx + dy * dy + dz * dz
    dot = lambda v: dx * v[:, 0] + dy * v[:, 1] + dz * v[:, 2]  # noqa: E731
    d_u = dot(u)
    c_body = jnp.sum(o_perp * o_perp, -1) - r2
    half_b = dot(o_perp)
    a_body = dd - d_u * d_u
    disc = half_b * half_b - a_body * c_body
    q = -half_b + jnp.sqrt(jnp.maximum(disc, 0.0))
    t_body = c_body / jnp.where(q > 0, q, 1.0)
    s = oa_u + t_body * d_u
    body_ok = (length > 0) & (c_body > 0) & (half_b < 0) & (disc >= 0) & (s >= 0) & (s <= length)
    t = jnp.where(body_ok, t_body, INF)
    inside = (c_body <= 0) & (oa_u >= 0) & (oa_u <= length)
    for o_c in (oa, oa - ab):  # the end spheres, centred at a and at b
        c_s = jnp.sum(o_c * o_c, -1) - r2
        hb = dot(o_c)
        disc_s = hb * hb - dd * c_s
        q_s = -hb + jnp.sqrt(jnp.maximum(disc_s, 0.0))
        ok = (c_s > 0) & (hb < 0) & (disc_s >= 0)
        t = jnp.minimum(t, jnp.where(ok, c_s / jnp.where(q_s > 0, q_s, 1.0), INF))
        inside |= c_s <= 0
    return jnp.where(inside, INF, t)


def _min_hits(hit_fn, idx_K, ok_K, t_P):
    """Running min of hit_fn over the obstacles idx_K (those with ok_K), one at a time.

    Unrolled elementwise minimums rather than a (P, K) tensor and a reduction: XLA fuses the chain
    into one loop over pixels, and GPU compile time stays short (the reduction form compiled for
    minutes on an H100).
    """
    for j in range(idx_K.shape[0]):
        t_P = jnp.minimum(t_P, jnp.where(ok_K[j], hit_fn(idx_K[j : j + 1])[:, 0], INF))
    return t_P


def _cast(score_N, k, hit_fn, n_pix):
    """Nearest hit over the k best-scored obstacles, then over further chunks of k while any
    culling survivor is left (the fallback); also the survivor count."""
    n = score_N.shape[0]
    k = min(k, n)
    neg, idx = jax.lax.top_k(-score_N, k)
    t_P = _min_hits(hit_fn, idx, jnp.isfinite(neg), jnp.full((n_pix,), INF))
    n_vis = jnp.sum(jnp.isfinite(score_N))
    if k == n:
        return t_P, n_vis

    def body(carry):
        i, t = carry
        idx = jax.lax.dynamic_slice(jnp.argsort(score_N), (jnp.minimum(i * k, n - k),), (k,))
        return i + 1, _min_hits(hit_fn, idx, jnp.isfinite(score_N[idx]), t)

    _, t_P = jax.lax.while_loop(lambda c: c[0] * k < n_vis, body, (jnp.int32(1), t_P))
    return t_P, n_vis


def use_pallas(cfg: camera.CameraConfig) -> bool:
    """Whether `render` runs envs.depth_pallas (``cfg.backend``, resolved on the default JAX backend)."""
    return cfg.backend == "pallas" or (cfg.backend == "auto" and jax.default_backend() == "gpu")


def render_with_stats(world: World, cam_pos_x3, cam_R_3x3, cfg: camera.CameraConfig):
    """Depth (H, W) and, per tile, the numbers of trees, boxes and capsules that passed culling, (T,) each."""
    if use_pallas(cfg):
        from envs import depth_pallas

        return depth_pallas.render_with_stats(world, cam_pos_x3, cam_R_3x3, cfg)
    dirs_3xTxP = _world_dirs(cfg, cam_R_3x3)
    n_pix = dirs_3xTxP[0].shape[1]
    pz, dz = cam_pos_x3[2], dirs_3xTxP[2]
    t_ground = jnp.where((dz < 0) & (pz > 0), pz / jnp.where(dz < 0, -dz, 1.0), INF)

    trees, h = world.trees_Nx3, world.tree_h
    score_t, score_b, score_c = camera.cull(world, cam_pos_x3, cam_R_3x3, cfg)
    t_tree, n_trees = jax.vmap(
        lambda sc, d: _cast(sc, cfg.k_trees, lambda i: ray_cylinders(cam_pos_x3, d, trees[i], h), n_pix)
    )(score_t, dirs_3xTxP)
    ctr, half, yaw = world.box_center_Mx3, world.box_half_Mx3, world.box_yaw_M
    t_box, n_boxes = jax.vmap(
        lambda sc, d: _cast(
            sc, cfg.k_boxes, lambda i: ray_boxes(cam_pos_x3, d, ctr[i], half[i], yaw[i]), n_pix
        )
    )(score_b, dirs_3xTxP)
    # jnp: a world built without capsules holds numpy padding, which a traced index cannot take.
    ca, cb, cr = (jnp.asarray(x) for x in (world.cap_a_Kx3, world.cap_b_Kx3, world.cap_r_K))
    t_cap, n_caps = jax.vmap(
        lambda sc, d: _cast(sc, cfg.k_caps, lambda i: ray_capsules(cam_pos_x3, d, ca[i], cb[i], cr[i]), n_pix)
    )(score_c, dirs_3xTxP)
    t = jnp.minimum(jnp.minimum(jnp.minimum(t_ground, t_tree), t_box), t_cap)
    depth = jnp.where(t <= cfg.max_range, t, 0.0).astype(jnp.float32)
    return camera.untile(depth, cfg), n_trees, n_boxes, n_caps


def render(world: World, cam_pos_x3, cam_R_3x3, cfg: camera.CameraConfig):
    """Planar z-depth image (H, W), float32 metres, 0.0 = no return within max_range."""
    return render_with_stats(world, cam_pos_x3, cam_R_3x3, cfg)[0]


def render_body(world: World, pos_x3, quat_x4, cfg: camera.CameraConfig):
    """Depth seen from a drone at pos with attitude quat (body to world)."""
    # XLA's CPU compiler miscompiles this render fused into envs.env.step under a vmap over one world
    # (obstacles missing from the image; tests/test_env.py): the barrier keeps the render's inputs
    # computed apart from it, which costs nothing measurable.
    world, pos_x3, quat_x4 = jax.lax.optimization_barrier((world, pos_x3, quat_x4))
    cam_pos, cam_r = camera.camera_pose(pos_x3, quat_x4, cfg)
    return render(world, cam_pos, cam_r, cfg)
