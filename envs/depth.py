"""Batched depth camera: analytic ray casting against the ground plane, vertical cylinders and boxes.

A D455-like pinhole camera (160x96, hfov 87 deg, square pixels, principal point at the image centre)
at the front of the body, optical axis along body x. Output is planar z-depth along the optical axis
in metres; a pixel with no return within ``max_range`` reads 0.0 (DESIGN.md). Each pixel ray is
``R_cam @ (1, -u, -v)``: its forward component is 1, so the ray parameter at a hit *is* the z-depth.

Culling, per image tile (default 8 vertical strips of 20 columns): every obstacle is tested against
the tile's frustum (four side planes, the camera plane, and a far plane at max_range, pulled in to the
ground hit when the whole tile looks down) with the exact support function of a box or of a vertical
cylinder. Survivors are ranked by nearest depth and the ``k_trees`` / ``k_boxes`` nearest are
selected with `lax.top_k`, so per-pixel work is O(K), not O(forest). If more survive, a
`lax.while_loop` casts the rest in further chunks of K, nearest first: no obstacle is ever dropped,
and the loop runs zero times when K suffices. K = 16 trunks and 12 boxes cover every tile in tests
at sparsity 10 and 15 and indoors with roll and pitch up to 0.45 rad; steeper attitudes see deeper
(the z-depth limit reaches far along rays above a pitched-down axis) and use the fallback.

On a GPU the default ``CameraConfig.backend="auto"`` renders with envs.depth_pallas instead: the same
culling, then one kernel per tile that casts only that tile's survivors (no K, no fallback loop).

Shape legend: H x W image, T tiles, P pixels (P_t per tile), K selected obstacles, N trees, M boxes;
``dirs_3xTxP`` ray direction components (dx, dy, dz), ``t_PxK`` hit parameters, ``R_3x3`` camera to
world (columns: forward, left, up).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from envs.forest import World
from fpjax.statevec import quat_to_mat

_HI = jax.lax.Precision.HIGHEST  # true float32 dots: a GPU's default rounds them to TF32 (fpjax.bernstein)

INF = jnp.inf


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    width: int = 160
    height: int = 96
    hfov_deg: float = 87.0
    max_range: float = 6.0  # m, z-depth beyond this reads 0.0
    mount_pos: tuple[float, float, float] = (0.09, 0.0, 0.02)  # m, body frame, at the front
    tilt_deg: float = 0.0  # camera pitch relative to the body, positive looks up
    tiles: tuple[int, int] = (1, 8)  # culling tiles (rows, columns): 8 strips of 20 columns
    k_trees: int = 16  # trunks ray-cast per tile before the fallback loop
    k_boxes: int = 12  # boxes ray-cast per tile before the fallback loop
    # "auto": envs.depth_pallas on a GPU (one Triton kernel per tile, looping over that tile's own
    # culling survivors: 8.6x this module's frames/s on an H100), this module elsewhere;
    # "xla": this module; "pallas": envs.depth_pallas (interpreted off a GPU: slow).
    backend: str = "auto"

    def __post_init__(self):
        for name in ("width", "height", "k_trees", "k_boxes"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"CameraConfig.{name}={getattr(self, name)!r} must be >= 1")
        if not 0 < self.hfov_deg < 180:
            raise ValueError(f"CameraConfig.hfov_deg={self.hfov_deg!r} must be in (0, 180)")
        if not self.max_range > 0:
            raise ValueError(f"CameraConfig.max_range={self.max_range!r} must be > 0")
        if self.backend not in ("xla", "pallas", "auto"):
            raise ValueError(f"CameraConfig.backend={self.backend!r} must be 'xla', 'pallas' or 'auto'")
        ty, tx = self.tiles
        if ty < 1 or tx < 1 or self.height % ty or self.width % tx:
            raise ValueError(
                f"CameraConfig.tiles={self.tiles!r} must divide the image ({self.height}x{self.width})"
            )

    @property
    def focal(self) -> float:
        """Focal length in pixels (square pixels)."""
        return 0.5 * self.width / math.tan(math.radians(self.hfov_deg) / 2)

    @property
    def vfov_deg(self) -> float:
        return math.degrees(2 * math.atan(0.5 * self.height / self.focal))


def pixel_dirs(cfg: CameraConfig) -> np.ndarray:
    """Camera-frame ray of every pixel centre, (H, W, 3), forward component 1 (row-major, top-left first)."""
    u = (np.arange(cfg.width) + 0.5 - cfg.width / 2) / cfg.focal
    v = (np.arange(cfg.height) + 0.5 - cfg.height / 2) / cfg.focal
    uu, vv = np.meshgrid(u, v)
    return np.stack([np.ones_like(uu), -uu, -vv], -1).astype(np.float32)


def camera_pose(pos_x3, quat_x4, cfg: CameraConfig):
    """Camera position and rotation (camera to world) from the body pose."""
    r_body = quat_to_mat(quat_x4)
    tilt = math.radians(cfg.tilt_deg)
    c, s = math.cos(tilt), math.sin(tilt)
    r_mount = jnp.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])  # about y by -tilt
    return pos_x3 + jnp.matmul(r_body, jnp.asarray(cfg.mount_pos), precision=_HI), jnp.matmul(
        r_body, r_mount, precision=_HI
    )


def _tile_corners(cfg: CameraConfig) -> np.ndarray:
    """Camera-frame rays through the corners TL, TR, BR, BL of every tile, (T, 4, 3), row-major tiles."""
    ty, tx = cfg.tiles
    u = (np.linspace(0, cfg.width, tx + 1) - cfg.width / 2) / cfg.focal
    v = (np.linspace(0, cfg.height, ty + 1) - cfg.height / 2) / cfg.focal
    out = []
    for i in range(ty):
        for j in range(tx):
            (u0, u1), (v0, v1) = u[j : j + 2], v[i : i + 2]
            # Image right is -y, image down is -z.
            out.append([[1, -u0, -v0], [1, -u1, -v0], [1, -u1, -v1], [1, -u0, -v1]])
    return np.asarray(out, np.float64)


def _tile_normals(cfg: CameraConfig) -> np.ndarray:
    """Inward unit normals of the four side planes of every tile's frustum, camera frame, (T, 4, 3)."""
    c = _tile_corners(cfg)
    n = np.cross(c, np.roll(c, -1, axis=1))  # interior lies on each edge's left: inward
    return (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)


def _tile_pixels(cfg: CameraConfig) -> np.ndarray:
    """Camera-frame rays grouped by tile, (T, P_t, 3), tiles row-major."""
    ty, tx = cfg.tiles
    h, w = cfg.height // ty, cfg.width // tx
    d = pixel_dirs(cfg).reshape(ty, h, tx, w, 3).transpose(0, 2, 1, 3, 4)
    return d.reshape(ty * tx, h * w, 3)


def _world_dirs(cfg: CameraConfig, cam_R_3x3):
    """World-frame ray components (dx, dy, dz), each (T, P_t), of every tile's pixels.

    Written as broadcast multiply-adds of the constant camera-frame rays (1, -u, -v), not as a matmul:
    XLA then fuses them into each consumer instead of writing a (B, T, P, 3) array to memory and
    reading it back for every obstacle test.
    """
    d = _tile_pixels(cfg)
    mu, mv = jnp.asarray(d[..., 1]), jnp.asarray(d[..., 2])  # -u, -v
    return tuple(cam_R_3x3[i, 0] + mu * cam_R_3x3[i, 1] + mv * cam_R_3x3[i, 2] for i in range(3))


def _untile(t_TxP, cfg: CameraConfig):
    ty, tx = cfg.tiles
    h, w = cfg.height // ty, cfg.width // tx
    return t_TxP.reshape(ty, tx, h, w).transpose(0, 2, 1, 3).reshape(cfg.height, cfg.width)


def _support_cyl(n_Sx3, xy_Nx2, r_N, z_lo_N, z_hi_N):
    """max over each vertical cylinder of n . p, (S, N)."""
    nxy = n_Sx3[:, None, :2]
    return (
        jnp.sum(nxy * xy_Nx2[None], -1)
        + r_N[None] * jnp.linalg.norm(nxy, axis=-1)
        + jnp.maximum(n_Sx3[:, None, 2] * z_lo_N[None], n_Sx3[:, None, 2] * z_hi_N[None])
    )


def _support_box(n_Sx3, center_Mx3, half_Mx3, yaw_M):
    """max over each yawed box of n . p, (S, M): exact."""
    c, s = jnp.cos(yaw_M)[None], jnp.sin(yaw_M)[None]
    nx, ny, nz = n_Sx3[:, 0:1], n_Sx3[:, 1:2], n_Sx3[:, 2:3]
    return (
        jnp.matmul(n_Sx3, center_Mx3.T, precision=_HI)
        + half_Mx3[None, :, 0] * jnp.abs(nx * c + ny * s)
        + half_Mx3[None, :, 1] * jnp.abs(-nx * s + ny * c)
        + half_Mx3[None, :, 2] * jnp.abs(nz)
    )


def _score(support_fn, valid_N, cam_pos_x3, cam_R_3x3, cfg):
    """Nearest depth of each obstacle that may be in each tile's view, +inf for the culled, (T, N)."""
    axis = cam_R_3x3[:, 0]
    n_tiles = jnp.matmul(_tile_normals(cfg).reshape(-1, 3), cam_R_3x3.T, precision=_HI)  # (4T, 3) world frame
    normals = jnp.concatenate([n_tiles, -axis[None], axis[None]])
    sup = (
        support_fn(normals) - jnp.matmul(normals, cam_pos_x3, precision=_HI)[:, None]
    )  # max over obstacle of n . (p - cam)
    near = -sup[-2]  # min depth over the obstacle
    ahead = (sup[-1] >= 0) & valid_N
    sides = jnp.all(sup[:-2].reshape(-1, 4, sup.shape[1]) >= 0, axis=1)  # (T, N)
    # Ground occlusion: a tile whose four corner rays all point down sees nothing deeper than the
    # deepest corner's ground hit (over a tile, 1 / -dz is convex, so its maximum is at a corner).
    dz_Tx4 = jnp.matmul(jnp.asarray(_tile_corners(cfg), jnp.float32), cam_R_3x3.T, precision=_HI)[..., 2]
    ground_T = jnp.max(cam_pos_x3[2] / jnp.where(dz_Tx4 < 0, -dz_Tx4, 1.0), axis=1)
    down_T = jnp.all(dz_Tx4 < 0, axis=1) & (cam_pos_x3[2] > 0)
    far_T = jnp.where(down_T, jnp.minimum(ground_T, cfg.max_range), cfg.max_range)
    visible = sides & ahead[None] & (near[None] <= far_T[:, None])
    return jnp.where(visible, near[None], INF)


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


def cull(world: World, cam_pos_x3, cam_R_3x3, cfg: CameraConfig):
    """`_score` of every tree and every box for every tile: (T, N), (T, M), +inf where culled."""
    trees, zeros = world.trees_Nx3, jnp.zeros_like(world.trees_Nx3[:, 2])
    score_t = _score(
        lambda n: _support_cyl(n, trees[:, :2], trees[:, 2], zeros, zeros + world.tree_h),
        world.tree_valid_N,
        cam_pos_x3,
        cam_R_3x3,
        cfg,
    )
    ctr, half, yaw = world.box_center_Mx3, world.box_half_Mx3, world.box_yaw_M
    score_b = _score(lambda n: _support_box(n, ctr, half, yaw), world.box_valid_M, cam_pos_x3, cam_R_3x3, cfg)
    return score_t, score_b


def use_pallas(cfg: CameraConfig) -> bool:
    """Whether `render` runs envs.depth_pallas (``cfg.backend``, resolved on the default JAX backend)."""
    return cfg.backend == "pallas" or (cfg.backend == "auto" and jax.default_backend() == "gpu")


def render_with_stats(world: World, cam_pos_x3, cam_R_3x3, cfg: CameraConfig):
    """Depth (H, W) and, per tile, the numbers of trees and boxes that passed culling (T,), (T,)."""
    if use_pallas(cfg):
        from envs import depth_pallas

        return depth_pallas.render_with_stats(world, cam_pos_x3, cam_R_3x3, cfg)
    dirs_3xTxP = _world_dirs(cfg, cam_R_3x3)
    n_pix = dirs_3xTxP[0].shape[1]
    pz, dz = cam_pos_x3[2], dirs_3xTxP[2]
    t_ground = jnp.where((dz < 0) & (pz > 0), pz / jnp.where(dz < 0, -dz, 1.0), INF)

    trees, h = world.trees_Nx3, world.tree_h
    score_t, score_b = cull(world, cam_pos_x3, cam_R_3x3, cfg)
    t_tree, n_trees = jax.vmap(
        lambda sc, d: _cast(sc, cfg.k_trees, lambda i: ray_cylinders(cam_pos_x3, d, trees[i], h), n_pix)
    )(score_t, dirs_3xTxP)
    ctr, half, yaw = world.box_center_Mx3, world.box_half_Mx3, world.box_yaw_M
    t_box, n_boxes = jax.vmap(
        lambda sc, d: _cast(
            sc, cfg.k_boxes, lambda i: ray_boxes(cam_pos_x3, d, ctr[i], half[i], yaw[i]), n_pix
        )
    )(score_b, dirs_3xTxP)
    t = jnp.minimum(jnp.minimum(t_ground, t_tree), t_box)
    depth = jnp.where(t <= cfg.max_range, t, 0.0).astype(jnp.float32)
    return _untile(depth, cfg), n_trees, n_boxes


def render(world: World, cam_pos_x3, cam_R_3x3, cfg: CameraConfig):
    """Planar z-depth image (H, W), float32 metres, 0.0 = no return within max_range."""
    return render_with_stats(world, cam_pos_x3, cam_R_3x3, cfg)[0]


def render_body(world: World, pos_x3, quat_x4, cfg: CameraConfig):
    """Depth seen from a drone at pos with attitude quat (body to world)."""
    cam_pos, cam_r = camera_pose(pos_x3, quat_x4, cfg)
    return render(world, cam_pos, cam_r, cfg)
