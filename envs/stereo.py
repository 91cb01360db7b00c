"""Stereo depth as the RealSense D455 makes it: two infrared images, a projected dot pattern, SGBM.

The D455 is an active IR stereo pair (95 mm baseline) with an emitter between the cameras. Per frame:
  1. `ir_pair` renders the LEFT and RIGHT infrared images at the native resolution (424x240, hfov 87):
     envs.depth's z-depth at both poses (the right camera is the left one moved by the baseline along
     the camera's right axis, -R[:, 1]) gives each pixel's hit point; its intensity is the albedo of a
     solid value-noise texture at the 3-D hit point times the emitter's light, a fixed pseudo-random
     dot field in the EMITTER's image plane with inverse-square fall-off, plus weak ambient light,
     soft saturation and sensor noise. No return (sky, beyond `ir_range`) reads dark. Emitter shadows
     are not modelled (the emitter lights every surface that a camera sees).
  2. `match` runs OpenCV's semi-global matcher on the uint8 pair (frames in a thread pool: cv2 frees
     the GIL), or with ``matcher="jax"`` envs.stereo_sgm matches a batch of frames on the device;
     `disparity_to_depth` turns disparity into z = f_px B / d with the D455's range limits
     (min from the largest searched disparity, max = `max_range`; invalid reads 0.0), and
     fpjax.base.depth_preprocess.preprocess_depth (the very function train.rosbag applies to real
     bags) resizes to 160x96 and fills small holes.
  3. `truth_from_z` gives the true depth to compare with: ray-cast at the native pixel centres and put
     through the same resize (no hole filling), so both share every pixel (envs.stereo_check measures
     the statistics). Resizing 424x240 to 160x96 without a crop, as train.rosbag does, squeezes the
     rows: the result spans a vertical field of 56.5 deg, as envs.camera's default CameraConfig
     (`resized_from_hw`) renders the simulator's own 160x96 frames.

Shape legend: B frames, H x W native IR image, h x w output depth (96 x 160); ``ir_HxW`` intensity in
[0, 1], ``z_HxW`` z-depth m (0 = none), ``disp16_HxW`` SGBM's fixed-point disparity (1/16 px),
``R_3x3`` camera to world (columns forward, left, up; image right is -left).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import math
import os

import jax
import jax.numpy as jnp
import numpy as np

from envs import camera, depth, forest
from fpjax.base import depth_preprocess

_HI = jax.lax.Precision.HIGHEST


@dataclasses.dataclass(frozen=True)
class StereoConfig:
    baseline_m: float = 0.095
    width: int = 424  # native IR resolution (a D455 mode; 848x480 halved)
    height: int = 240
    hfov_deg: float = 87.0
    max_range: float = 6.0  # m, stereo and truth beyond this read 0.0 (CameraConfig.max_range)
    supersample: int = 2  # rays per pixel side: the sensor integrates over its pixel (no aliasing)
    ir_range: float = 15.0  # m, the IR images see this far: the matcher sees what lies beyond max_range
    out_wh: tuple[int, int] = (160, 96)
    tiles: tuple[int, int] = (1, 8)  # culling tiles of the renders; must divide both images
    backend: str = "xla"
    # Surface texture: solid value noise, two octaves (cell sizes m); z is stretched (bark runs up).
    texture_cells_m: tuple[float, float] = (0.12, 0.03)
    texture_contrast: float = 0.6  # albedo = 0.5 +- contrast / 2
    # Emitter: dots on a lattice of `dot_pitch_px` (camera pixels at the emitter's focal length).
    emitter: bool = True
    emitter_power: float = 20.0  # irradiance of a dot peak at 1 m (1 saturates softly): dots readable at 6 m
    dot_pitch_px: float = 4.0
    dot_fill: float = 0.6  # fraction of lattice cells holding a dot
    dot_sigma_px: float = 0.7
    flood: float = 0.1  # fraction of the emitter's light outside the dots
    ambient: float = 0.08
    read_noise: float = 0.01  # std of intensity (full scale 1)
    shot_noise: float = 0.02  # std = sqrt(read^2 + shot^2 * intensity)
    # OpenCV SGBM. 64 disparities: the D455's 126-disparity search at 848 px, halved with the image.
    num_disparities: int = 64  # multiple of 16; sets the min range f B / (num_disparities - 1)
    block_size: int = 5  # odd; small: less edge fattening, the dot pitch gives texture enough
    uniqueness_ratio: int = 10  # % margin of the best cost over the second: rejects ambiguous matches
    disp12_max_diff: int = 1  # left-right consistency (px): occlusions become holes, as on the D455
    speckle_window: int = 60  # px, blobs smaller than this with disparity spread > speckle_range drop
    speckle_range: int = 2  # (x16 internally)
    pre_filter_cap: int = 31
    # SGBM's parabola on its census-like cost locks disparities to whole pixels (0.2-0.4 px biases on a
    # flat wall, several % at 4 m); a parabola on the SSD of the images, refine_window px square,
    # around SGBM's integer disparity is close to unbiased. 0 turns the refinement off.
    refine_window: int = 9
    threads: int = 0  # frames matched (sgbm) or converted (jax) at once; 0: every host core
    # "sgbm": OpenCV on the host's cores (`threads`); "jax": envs.stereo_sgm, the same kind of matcher
    # (pre-filtered SAD, 4-path SGM, uniqueness, left-right check, the SSD re-fit) jitted over
    # `jax_batch` frames at a time on the default device; "auto": jax on a GPU, sgbm elsewhere.
    matcher: str = "auto"
    jax_batch: int = 32
    sgm_p1: float = 800.0  # the jax matcher's SGM penalties (SAD units: block_size^2 x pre-filter)
    sgm_p2: float = 3200.0

    def __post_init__(self):
        positive = ("baseline_m", "hfov_deg", "max_range", "ir_range", "dot_pitch_px", "dot_sigma_px")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"StereoConfig.{name}={getattr(self, name)!r} must be > 0")
        for name in ("emitter_power", "flood", "ambient", "read_noise", "shot_noise", "texture_contrast"):
            if getattr(self, name) < 0:
                raise ValueError(f"StereoConfig.{name}={getattr(self, name)!r} must be >= 0")
        for name in (
            "width",
            "height",
            "supersample",
            "uniqueness_ratio",
            "speckle_range",
            "pre_filter_cap",
        ):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"StereoConfig.{name}={getattr(self, name)!r} must be >= 1")
        if self.matcher not in ("sgbm", "jax", "auto"):
            raise ValueError(f"StereoConfig.matcher={self.matcher!r} must be 'sgbm', 'jax' or 'auto'")
        if self.threads < 0:
            raise ValueError(f"StereoConfig.threads={self.threads!r} must be >= 0 (0: every host core)")
        if self.jax_batch < 1:
            raise ValueError(f"StereoConfig.jax_batch={self.jax_batch!r} must be >= 1")
        if not 0 < self.hfov_deg < 180:
            raise ValueError(f"StereoConfig.hfov_deg={self.hfov_deg!r} must be in (0, 180)")
        if self.ir_range < self.max_range:
            raise ValueError(f"StereoConfig.ir_range={self.ir_range!r} must be >= max_range")
        if not 0 <= self.dot_fill <= 1 or not 0 <= self.flood <= 1:
            raise ValueError(f"StereoConfig.dot_fill={self.dot_fill!r} and flood must be in [0, 1]")
        if self.num_disparities < 16 or self.num_disparities % 16:
            raise ValueError(
                f"StereoConfig.num_disparities={self.num_disparities!r} must be a positive multiple of 16"
            )
        if self.refine_window < 0 or (self.refine_window and self.refine_window % 2 == 0):
            raise ValueError(f"StereoConfig.refine_window={self.refine_window!r} must be 0 or odd")
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise ValueError(f"StereoConfig.block_size={self.block_size!r} must be odd and >= 1")
        if len(self.texture_cells_m) < 1 or min(self.texture_cells_m) <= 0:
            raise ValueError(f"StereoConfig.texture_cells_m={self.texture_cells_m!r} must be > 0")
        ty, tx = self.tiles
        if ty < 1 or tx < 1 or self.height % ty or self.width % tx:
            raise ValueError(
                f"StereoConfig.tiles={self.tiles!r} must divide the image ({self.height}x{self.width})"
            )
        self.camera()  # and the rest, as CameraConfig checks it
        self.truth_camera()

    @property
    def focal(self) -> float:
        """Native focal length, px."""
        return 0.5 * self.width / math.tan(math.radians(self.hfov_deg) / 2)

    @property
    def min_range(self) -> float:
        """Nearest measurable z: the largest disparity searched, f B / (num_disparities - 1)."""
        return self.focal * self.baseline_m / (self.num_disparities - 1)

    def camera(self) -> camera.CameraConfig:
        """The ray grid of the IR renders: `supersample` x the native resolution, same field of view."""
        w, h = self.width * self.supersample, self.height * self.supersample
        c = dict(hfov_deg=self.hfov_deg, tiles=self.tiles, backend=self.backend, resized_from_hw=None)
        return camera.CameraConfig(width=w, height=h, max_range=self.ir_range, **c)

    def out_camera(self) -> camera.CameraConfig:
        """The geometry of the output: the native image resized to `out_wh` without a crop."""
        w, h = self.out_wh
        c = dict(hfov_deg=self.hfov_deg, resized_from_hw=(self.height, self.width), tiles=(1, 1))
        return camera.CameraConfig(w, h, **c)

    def truth_camera(self) -> camera.CameraConfig:
        """The true depth's ray grid: native pixel centres, so truth and stereo share every pixel."""
        c = dict(hfov_deg=self.hfov_deg, tiles=self.tiles, resized_from_hw=None, max_range=self.max_range)
        return camera.CameraConfig(self.width, self.height, **c)


# --- Infrared images (jnp) -------------------------------------------------------------------------
def _mix32(h):
    """murmur3's finaliser: avalanche a uint32."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


def _hash01(salt: int, *ints):
    """A uniform [0, 1) value per integer lattice point (int32 arrays), different per salt."""
    h = jnp.uint32(salt)
    for i, prime in zip(ints, (0x9E3779B1, 0x85EBCA77, 0xC2B2AE3D), strict=False):
        h = _mix32(h ^ (i.astype(jnp.uint32) * jnp.uint32(prime)))
    return (h >> 8).astype(jnp.float32) * (1.0 / (1 << 24))


def value_noise(p_Px3, salt: int = 1):
    """Trilinear value noise in [0, 1) on the integer lattice, smoothstep-blended, (P,)."""
    i0 = jnp.floor(p_Px3)
    f = p_Px3 - i0
    s = f * f * (3.0 - 2.0 * f)
    i0 = i0.astype(jnp.int32)
    out = 0.0
    for corner in range(8):
        c = [(corner >> a) & 1 for a in range(3)]
        w = 1.0
        for a in range(3):
            w = w * (s[..., a] if c[a] else 1.0 - s[..., a])
        out = out + w * _hash01(salt, *(i0[..., a] + c[a] for a in range(3)))
    return out


def albedo(p_Px3, cfg: StereoConfig):
    """Solid texture at world points: octaves of value noise, vertical stretched 3x, (P,)."""
    q = p_Px3 * jnp.array([1.0, 1.0, 1.0 / 3.0])
    n, total = 0.0, 0.0
    for k, cell in enumerate(cfg.texture_cells_m):
        amp = 0.5**k
        n, total = n + amp * value_noise(q / cell, salt=11 + k), total + amp
    return 0.5 + cfg.texture_contrast * (n / total - 0.5)


def dot_field(u_P, v_P, cfg: StereoConfig):
    """The projector's pattern at emitter-plane coordinates (u, v) = (right, down) / forward, (P,):
    a gaussian dot at a uniform random place in a `dot_fill` share of the lattice cells (a lattice
    without the jitter would repeat every pitch and make matching ambiguous); the 3x3 cells around
    a point hold every dot within 1 pitch of it."""
    g_u, g_v = u_P * cfg.focal / cfg.dot_pitch_px, v_P * cfg.focal / cfg.dot_pitch_px
    c_u, c_v = jnp.floor(g_u).astype(jnp.int32), jnp.floor(g_v).astype(jnp.int32)
    k = -0.5 * (cfg.dot_pitch_px / cfg.dot_sigma_px) ** 2  # per squared lattice unit
    out = 0.0
    for du in (-1, 0, 1):
        for dv in (-1, 0, 1):
            iu, iv = c_u + du, c_v + dv
            x_u = iu.astype(jnp.float32) + _hash01(101, iu, iv)
            x_v = iv.astype(jnp.float32) + _hash01(102, iu, iv)
            on = _hash01(103, iu, iv) < cfg.dot_fill
            out = out + jnp.where(on, jnp.exp(k * ((g_u - x_u) ** 2 + (g_v - x_v) ** 2)), 0.0)
    return out


def _ir_image(world, pos_x3, R_3x3, emitter_y: float, cfg: StereoConfig, key):
    """One camera's IR image (H, W); the emitter sits at `emitter_y` m along the camera's left axis
    (camera frame: forward, left, up). Rendered on the supersampled grid, then box-averaged."""
    cam = cfg.camera()
    z_HxW = depth.render(world, pos_x3, R_3x3, cam)
    dirs_HxWx3 = jnp.asarray(camera.pixel_dirs(cam))
    q_HxWx3 = z_HxW[..., None] * dirs_HxWx3  # hit point, camera frame (z-depth is the ray parameter)
    p_HxWx3 = pos_x3 + jnp.einsum("ij,hwj->hwi", R_3x3, q_HxWx3, precision=_HI)
    e_HxWx3 = q_HxWx3 - jnp.array([0.0, emitter_y, 0.0])  # hit point in the emitter's frame
    fwd = jnp.maximum(e_HxWx3[..., 0], 1e-6)
    dots = dot_field(-e_HxWx3[..., 1] / fwd, -e_HxWx3[..., 2] / fwd, cfg)
    r2 = jnp.sum(e_HxWx3**2, -1)
    light = cfg.emitter_power * (cfg.flood + (1 - cfg.flood) * dots) / jnp.maximum(r2, 1e-4)
    light = light * float(cfg.emitter) + cfg.ambient
    radiance = jnp.where(z_HxW > 0, albedo(p_HxWx3, cfg) * light, 0.0)
    s = cfg.supersample
    radiance = radiance.reshape(cfg.height, s, cfg.width, s).mean((1, 3))
    ir = 1.0 - jnp.exp(-radiance)  # soft saturation: near surfaces keep their texture
    std = jnp.sqrt(cfg.read_noise**2 + cfg.shot_noise**2 * ir)
    ir = ir + std * jax.random.normal(key, ir.shape, jnp.float32)
    return jnp.clip(ir, 0.0, 1.0).astype(jnp.float32)


def ir_pair(world: forest.World, cam_pos_x3, cam_R_3x3, cfg: StereoConfig, key):
    """(left_ir_HxW, right_ir_HxW) of the stereo pair whose left camera is at cam_pos."""
    k_l, k_r = jax.random.split(key)
    b = cfg.baseline_m
    right_pos = cam_pos_x3 - b * cam_R_3x3[:, 1]  # image right is the camera's -left axis
    left = _ir_image(world, cam_pos_x3, cam_R_3x3, -b / 2, cfg, k_l)
    right = _ir_image(world, right_pos, cam_R_3x3, b / 2, cfg, k_r)
    return left, right


@functools.partial(jax.jit, static_argnames="cfg")
def ir_pair_batch(worlds, cam_pos_Bx3, cam_R_Bx3x3, cfg: StereoConfig, key):
    """`ir_pair` per frame (worlds batched along their leading axis) plus the left camera's true
    native z-depth: (left_BxHxW, right_BxHxW, true_z_BxHxW)."""
    keys = jax.random.split(key, cam_pos_Bx3.shape[0])
    left, right = jax.vmap(lambda w, p, r, k: ir_pair(w, p, r, cfg, k))(
        worlds, cam_pos_Bx3, cam_R_Bx3x3, keys
    )
    truth = jax.vmap(lambda w, p, r: depth.render(w, p, r, cfg.truth_camera()))(
        worlds, cam_pos_Bx3, cam_R_Bx3x3
    )
    return left, right, truth


# --- Matching and depth (numpy, OpenCV) ------------------------------------------------------------
def to_u8(ir_HxW) -> np.ndarray:
    """IR intensity in [0, 1] -> uint8 (already uint8: unchanged)."""
    if np.asarray(ir_HxW).dtype == np.uint8:
        return np.asarray(ir_HxW)
    return np.clip(np.rint(np.asarray(ir_HxW, np.float32) * 255), 0, 255).astype(np.uint8)


def match(left_u8_HxW: np.ndarray, right_u8_HxW: np.ndarray, cfg: StereoConfig) -> np.ndarray:
    """SGBM disparity of the left image, int16 in 1/16 px, < 0 invalid, (H, W)."""
    import cv2

    bs, nd = cfg.block_size, cfg.num_disparities
    sgbm = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=nd,
        blockSize=bs,
        P1=8 * bs * bs,  # OpenCV's suggested smoothness penalties for one channel
        P2=32 * bs * bs,
        disp12MaxDiff=cfg.disp12_max_diff,
        preFilterCap=cfg.pre_filter_cap,
        uniquenessRatio=cfg.uniqueness_ratio,
        speckleWindowSize=cfg.speckle_window,
        speckleRange=cfg.speckle_range,
        mode=cv2.STEREO_SGBM_MODE_SGBM,
    )
    # OpenCV leaves the first num_disparities columns unmatched; zero padding on the left instead
    # leaves only what the right camera cannot see (the D455's "left invalid band", f B / z wide).
    pad = ((0, 0), (nd, 0))
    disp = sgbm.compute(np.pad(left_u8_HxW, pad), np.pad(right_u8_HxW, pad))[:, nd:]
    if cfg.refine_window:
        disp = refine_subpixel(left_u8_HxW, right_u8_HxW, disp, cfg)
    return np.where(_band(disp, cfg), np.int16(-16), disp)


def _ssd_volume(left_HxW, right_HxW, n_disp: int, window: int):
    """Box-summed squared differences C[d, y, x] = sum (L(y, x) - R(y, x - d))^2, (D, H, W);
    +inf where x - d leaves the image."""
    import cv2

    lf, rf = left_HxW.astype(np.float32), right_HxW.astype(np.float32)
    vol = np.full((n_disp,) + lf.shape, np.inf, np.float32)
    for d in range(n_disp):
        diff = np.zeros_like(lf)
        diff[:, d:] = (lf[:, d:] - rf[:, : lf.shape[1] - d]) ** 2
        box = cv2.boxFilter(diff, -1, (window, window), normalize=False, borderType=cv2.BORDER_REFLECT)
        vol[d, :, d + window // 2 :] = box[:, d + window // 2 :]
    return vol


def refine_subpixel(left_u8_HxW, right_u8_HxW, disp16_HxW, cfg: StereoConfig) -> np.ndarray:
    """SGBM's disparity re-fitted by a parabola through the SSD at its rounded value +- 1 px; kept
    where the fit fails (no minimum, or off by over half a pixel). int16 in 1/16 px."""
    n = cfg.num_disparities
    vol = _ssd_volume(left_u8_HxW, right_u8_HxW, n, cfg.refine_window)
    d0 = np.clip(np.rint(disp16_HxW / 16.0).astype(np.int64), 1, n - 2)
    yy, xx = np.indices(d0.shape)
    c_m, c_0, c_p = (vol[d0 + k, yy, xx].astype(np.float64) for k in (-1, 0, 1))
    with np.errstate(invalid="ignore", divide="ignore"):  # inf - inf where the window leaves the image
        curv = c_m - 2 * c_0 + c_p
        delta = 0.5 * (c_m - c_p) / curv
    ok = (disp16_HxW > 0) & np.isfinite(delta) & (curv > 0) & (np.abs(delta) <= 0.5)
    refined = np.rint((d0 + np.where(ok, delta, 0.0)) * 16).astype(np.int16)
    return np.where(ok, refined, disp16_HxW).astype(np.int16)


def _band(disp16_HxW, cfg: StereoConfig):
    """Where the match window reaches past the right image's left edge (into match's padding)."""
    half = max(cfg.block_size, cfg.refine_window) // 2
    return np.arange(disp16_HxW.shape[-1]) - disp16_HxW / 16.0 < half


def disparity_to_depth(disp16_HxW: np.ndarray, cfg: StereoConfig) -> np.ndarray:
    """z = f_px B / d (m, float32), 0.0 where invalid or outside [min_range, max_range], (H, W)."""
    d = np.asarray(disp16_HxW, np.float64) / 16.0
    z = cfg.focal * cfg.baseline_m / np.where(d > 0, d, 1.0)
    ok = (d > 0) & (z >= cfg.min_range * (1 - 1e-9)) & (z <= cfg.max_range)
    return np.where(ok, z, 0.0).astype(np.float32)


def depth_config(cfg: StereoConfig) -> depth_preprocess.DepthConfig:
    """The real-bag preprocessing (train.rosbag's default DepthConfig) at this camera's range limits."""
    return depth_preprocess.DepthConfig(
        out_wh=cfg.out_wh, max_range_m=cfg.max_range, min_range_m=cfg.min_range
    )


def truth_from_z(z_BxHxW, cfg: StereoConfig) -> np.ndarray:
    """True native z-depth through the same resize, without hole filling: (B, h, w)."""
    dc = dataclasses.replace(depth_config(cfg), fill_holes=False)
    return np.stack([depth_preprocess.preprocess_depth(z, 1.0, dc) for z in np.asarray(z_BxHxW)])


def depth_from_disparity(disp16_HxW, cfg: StereoConfig) -> np.ndarray:
    """Either matcher's disparity -> preprocessed stereo depth (h, w) float32 m, 0 = none."""
    return depth_preprocess.preprocess_depth(disparity_to_depth(disp16_HxW, cfg), 1.0, depth_config(cfg))


def stereo_from_ir(left_u8_HxW, right_u8_HxW, cfg: StereoConfig) -> np.ndarray:
    """One frame's IR pair -> preprocessed stereo depth (h, w) float32 m, 0 = none."""
    return depth_from_disparity(match(left_u8_HxW, right_u8_HxW, cfg), cfg)


def uses_jax_matcher(cfg: StereoConfig) -> bool:
    return cfg.matcher == "jax" or (cfg.matcher == "auto" and jax.default_backend() == "gpu")


def sgm_config(cfg: StereoConfig):
    """The jax matcher's config, derived from this one's matching fields."""
    from envs import stereo_sgm

    return stereo_sgm.SGMConfig(
        num_disparities=cfg.num_disparities, p1=cfg.sgm_p1, p2=cfg.sgm_p2,
        uniqueness_ratio=cfg.uniqueness_ratio, disp12_max_diff=cfg.disp12_max_diff,
        block_size=cfg.block_size, pre_filter_cap=float(cfg.pre_filter_cap), refine_window=cfg.refine_window,
    )  # fmt: skip


def match_batch_jax(left_u8_BxHxW, right_u8_BxHxW, cfg: StereoConfig) -> np.ndarray:
    """envs.stereo_sgm's disparity of every frame, `jax_batch` frames per call (the last call padded to
    the same shape: one compile), with `match`'s left band removed: int16 (B, H, W) in 1/16 px."""
    from envs import stereo_sgm

    scfg, n, k = sgm_config(cfg), len(left_u8_BxHxW), cfg.jax_batch
    out = []
    for lo in range(0, n, k):
        l, r = left_u8_BxHxW[lo : lo + k], right_u8_BxHxW[lo : lo + k]
        pad = ((0, k - len(l)), (0, 0), (0, 0)) if n > k else ((0, 0),) * 3
        disp = np.asarray(stereo_sgm.match_batch(np.pad(l, pad), np.pad(r, pad), scfg))[: len(l)]
        out.append(np.where(_band(disp, cfg), np.int16(-16), disp))
    return np.concatenate(out)


def stereo_from_ir_batch(left_BxHxW, right_BxHxW, cfg: StereoConfig) -> np.ndarray:
    """`stereo_from_ir` over frames (B, h, w): matched by cfg's matcher, converted and resized in a
    thread pool."""
    left, right = to_u8(left_BxHxW), to_u8(right_BxHxW)
    with concurrent.futures.ThreadPoolExecutor(cfg.threads or os.cpu_count() or 1) as pool:
        if uses_jax_matcher(cfg):
            disp = match_batch_jax(left, right, cfg)
            return np.stack(list(pool.map(lambda d: depth_from_disparity(d, cfg), disp)))
        return np.stack(list(pool.map(lambda i: stereo_from_ir(left[i], right[i], cfg), range(len(left)))))


def stereo_depth_batch(worlds, cam_pos_Bx3, cam_R_Bx3x3, cfg: StereoConfig, key):
    """(stereo_Bxhxw, true_Bxhxw) float32 m, 0 = no return; worlds batched along the leading axis."""
    left, right, z = ir_pair_batch(worlds, cam_pos_Bx3, cam_R_Bx3x3, cfg, key)
    return stereo_from_ir_batch(left, right, cfg), truth_from_z(z, cfg)


def stereo_depth(world, cam_pos_x3, cam_R_3x3, cfg: StereoConfig, key):
    """(stereo_hxw, true_hxw) of one frame: `stereo_depth_batch` with B = 1."""
    worlds = jax.tree.map(lambda a: jnp.asarray(a)[None], world)
    s, t = stereo_depth_batch(worlds, jnp.asarray(cam_pos_x3)[None], jnp.asarray(cam_R_3x3)[None], cfg, key)
    return s[0], t[0]
