"""The depth camera's model and per-tile culling, shared by both renderers (envs.depth, envs.depth_pallas).

A D455-like pinhole camera (`CameraConfig`, `pixel_dirs`, `camera_pose`: focal lengths `focal` across,
`focal_y` down, unequal when the image is a resize of a wider native one); its image is cut into tiles
(`tile_pixels`, `untile`), and `cull` tests every obstacle against each tile's frustum with the exact
support function of a box, a vertical cylinder or a capsule (envs.depth's docstring describes the scheme).
Shapes as in envs.depth.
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
    # The image is this (height, width) square-pixel image, same hfov, resized to width x height with
    # no crop: the D455's 424x240 (848x480 halved) as train.rosbag and envs.stereo resize it, so
    # rows span its vertical field (56.5 deg; square 160x96 pixels would span 59.3) and simulated,
    # stereo and real frames share one geometry. None: square pixels at width x height.
    resized_from_hw: tuple[int, int] | None = (240, 424)
    max_range: float = 6.0  # m, z-depth beyond this reads 0.0
    mount_pos: tuple[float, float, float] = (0.09, 0.0, 0.02)  # m, body frame, at the front
    tilt_deg: float = 0.0  # camera pitch relative to the body, positive looks up
    tiles: tuple[int, int] = (1, 8)  # culling tiles (rows, columns): 8 strips of 20 columns
    k_trees: int = 16  # trunks ray-cast per tile before the fallback loop
    k_boxes: int = 12  # boxes ray-cast per tile before the fallback loop
    k_caps: int = 24  # capsules (a rich forest's trunks, branches, bushes, mounds) likewise
    # "auto": envs.depth_pallas on a GPU (one Triton kernel per tile, looping over that tile's own
    # culling survivors, the faster on a GPU: results/envs_bench.json), envs.depth elsewhere;
    # "xla": envs.depth; "pallas": envs.depth_pallas (interpreted off a GPU: slow).
    backend: str = "auto"

    def __post_init__(self):
        for name in ("width", "height", "k_trees", "k_boxes", "k_caps"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"CameraConfig.{name}={getattr(self, name)!r} must be >= 1")
        if not 0 < self.hfov_deg < 180:
            raise ValueError(f"CameraConfig.hfov_deg={self.hfov_deg!r} must be in (0, 180)")
        if self.resized_from_hw is not None and (
            len(self.resized_from_hw) != 2 or min(int(n) for n in self.resized_from_hw) < 1
        ):
            raise ValueError(
                f"CameraConfig.resized_from_hw={self.resized_from_hw!r} must be (height, width) >= 1, or None"
            )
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
        """Horizontal focal length in pixels."""
        return 0.5 * self.width / math.tan(math.radians(self.hfov_deg) / 2)

    @property
    def focal_y(self) -> float:
        """Vertical focal length in pixels: `focal` scaled by the resize's row/column ratio."""
        if self.resized_from_hw is None:
            return self.focal
        h0, w0 = self.resized_from_hw
        return self.focal * (self.height / h0) / (self.width / w0)

    @property
    def vfov_deg(self) -> float:
        return math.degrees(2 * math.atan(0.5 * self.height / self.focal_y))


def pixel_dirs(cfg: CameraConfig) -> np.ndarray:
    """Camera-frame ray of every pixel centre, (H, W, 3), forward component 1 (row-major, top-left first)."""
    u = (np.arange(cfg.width) + 0.5 - cfg.width / 2) / cfg.focal
    v = (np.arange(cfg.height) + 0.5 - cfg.height / 2) / cfg.focal_y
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
    v = (np.linspace(0, cfg.height, ty + 1) - cfg.height / 2) / cfg.focal_y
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


def tile_pixels(cfg: CameraConfig) -> np.ndarray:
    """Camera-frame rays grouped by tile, (T, P_t, 3), tiles row-major."""
    ty, tx = cfg.tiles
    h, w = cfg.height // ty, cfg.width // tx
    d = pixel_dirs(cfg).reshape(ty, h, tx, w, 3).transpose(0, 2, 1, 3, 4)
    return d.reshape(ty * tx, h * w, 3)


def untile(t_TxP, cfg: CameraConfig):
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


def _support_capsule(n_Sx3, a_Kx3, b_Kx3, r_K):
    """max over each capsule of n . p, (S, K): the farther segment end plus the radius (exact)."""
    na = jnp.matmul(n_Sx3, a_Kx3.T, precision=_HI)
    nb = jnp.matmul(n_Sx3, b_Kx3.T, precision=_HI)
    return jnp.maximum(na, nb) + r_K[None] * jnp.linalg.norm(n_Sx3, axis=-1, keepdims=True)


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


def score_cylinders(xy_Nx2, r_N, z_lo_N, z_hi_N, valid_N, cam_pos_x3, cam_R_3x3, cfg: CameraConfig):
    """`_score` of vertical cylinders spanning z_lo..z_hi: (T, N), +inf where culled."""
    support = lambda n: _support_cyl(n, xy_Nx2, r_N, z_lo_N, z_hi_N)  # noqa: E731
    return _score(support, valid_N, cam_pos_x3, cam_R_3x3, cfg)


def score_capsules(a_Kx3, b_Kx3, r_K, valid_K, cam_pos_x3, cam_R_3x3, cfg: CameraConfig):
    """`_score` of capsules: (T, K), +inf where culled."""
    return _score(lambda n: _support_capsule(n, a_Kx3, b_Kx3, r_K), valid_K, cam_pos_x3, cam_R_3x3, cfg)


def score_boxes(center_Mx3, half_Mx3, yaw_M, valid_M, cam_pos_x3, cam_R_3x3, cfg: CameraConfig):
    """`_score` of yawed boxes: (T, M), +inf where culled."""
    return _score(lambda n: _support_box(n, center_Mx3, half_Mx3, yaw_M), valid_M, cam_pos_x3, cam_R_3x3, cfg)


def cull(world: World, cam_pos_x3, cam_R_3x3, cfg: CameraConfig):
    """`_score` of every tree, box and capsule for every tile: (T, N), (T, M), (T, K), +inf where culled."""
    trees, zeros = world.trees_Nx3, jnp.zeros_like(world.trees_Nx3[:, 2])
    score_t = score_cylinders(
        trees[:, :2], trees[:, 2], zeros, zeros + world.tree_h, world.tree_valid_N, cam_pos_x3, cam_R_3x3, cfg
    )
    ctr, half, yaw = world.box_center_Mx3, world.box_half_Mx3, world.box_yaw_M
    score_b = score_boxes(ctr, half, yaw, world.box_valid_M, cam_pos_x3, cam_R_3x3, cfg)
    a, b, r = world.cap_a_Kx3, world.cap_b_Kx3, world.cap_r_K
    score_c = score_capsules(a, b, r, world.cap_valid_K, cam_pos_x3, cam_R_3x3, cfg)
    return score_t, score_b, score_c
