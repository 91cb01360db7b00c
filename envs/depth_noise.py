"""Sim-to-real depth noise: what a RealSense D455 does to a clean z-depth image.

Applied on the host with numpy and opencv (the image operations), to clean renders from envs.depth:

1. Range-dependent noise: stereo depth error grows with the square of depth,
   ``sigma(z) = sigma_0 + sigma_z2 * z^2`` (Gaussian, per pixel).
2. Dropouts near edges: pixels within ``edge_width`` of a depth discontinuity larger than
   ``edge_jump`` (or of the border of the valid region) are invalidated with probability
   ``edge_dropout``, as stereo matching fails at occlusion boundaries.
3. Holes: random blobs (seeds at rate ``hole_rate`` per pixel, dilated to ``hole_size`` px).
4. Range clipping: returns outside ``[min_range, max_range]`` read 0.0 (DESIGN.md: 0.0 = no return).

Shape legend: ``depth_HxW`` one image or ``depth_BxHxW`` a batch, float32 metres.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np


@dataclasses.dataclass(frozen=True)
class NoiseConfig:
    sigma_0: float = 0.002  # m
    sigma_z2: float = 0.004  # 1/m: 6.4 cm at 4 m, near the D455's 2 % at 4 m
    edge_jump: float = 0.3  # m, depth step that counts as an edge
    edge_width: int = 1  # px on each side of an edge
    edge_dropout: float = 0.5  # probability of losing an edge pixel
    hole_rate: float = 5e-4  # hole seeds per pixel
    hole_size: int = 5  # px, side of the square a seed grows to
    min_range: float = 0.3  # m
    max_range: float = 6.0  # m

    def __post_init__(self):
        for name in ("sigma_0", "sigma_z2", "edge_jump", "hole_rate", "min_range"):
            if getattr(self, name) < 0:
                raise ValueError(f"NoiseConfig.{name}={getattr(self, name)!r} must be >= 0")
        if not 0 <= self.edge_dropout <= 1:
            raise ValueError(f"NoiseConfig.edge_dropout={self.edge_dropout!r} must be in [0, 1]")
        if self.edge_width < 0 or self.hole_size < 1:
            raise ValueError(
                f"NoiseConfig.edge_width={self.edge_width!r}, hole_size={self.hole_size!r} out of range"
            )
        if not self.max_range > self.min_range:
            raise ValueError(f"NoiseConfig.max_range={self.max_range!r} must exceed min_range")

    def sigma(self, z):
        return self.sigma_0 + self.sigma_z2 * np.square(z)


def edge_mask(depth_HxW: np.ndarray, cfg: NoiseConfig) -> np.ndarray:
    """Pixels within edge_width of a depth jump > edge_jump or of the valid region's border."""
    d = depth_HxW.astype(np.float32)
    valid = d > 0
    k3 = np.ones((3, 3), np.uint8)
    # Invalid pixels are excluded from the jump test by filling them with a neighbour-neutral value:
    # +inf-like for the erosion (min) and 0 for the dilation (max) would create false jumps.
    hi = cv2.dilate(np.where(valid, d, 0.0).astype(np.float32), k3)
    lo = cv2.erode(np.where(valid, d, np.float32(1e6)).astype(np.float32), k3)
    jump = valid & (hi - lo > cfg.edge_jump)
    border = cv2.morphologyEx(valid.astype(np.uint8), cv2.MORPH_GRADIENT, k3).astype(bool)
    edges = (jump | border).astype(np.uint8)
    if cfg.edge_width > 1:
        size = 2 * (cfg.edge_width - 1) + 1
        edges = cv2.dilate(edges, np.ones((size, size), np.uint8))
    return edges.astype(bool) & valid


def apply_one(depth_HxW: np.ndarray, rng: np.random.Generator, cfg: NoiseConfig) -> np.ndarray:
    d = np.asarray(depth_HxW, np.float32)
    valid = d > 0
    drop = edge_mask(d, cfg) & (rng.random(d.shape) < cfg.edge_dropout)
    if cfg.hole_rate > 0:
        seeds = (rng.random(d.shape) < cfg.hole_rate).astype(np.uint8)
        drop |= cv2.dilate(seeds, np.ones((cfg.hole_size, cfg.hole_size), np.uint8)).astype(bool)
    noisy = d + rng.standard_normal(d.shape).astype(np.float32) * cfg.sigma(d).astype(np.float32)
    keep = valid & ~drop & (noisy >= cfg.min_range) & (noisy <= cfg.max_range)
    return np.where(keep, noisy, 0.0).astype(np.float32)


def apply(depth: np.ndarray, rng: np.random.Generator, cfg: NoiseConfig = NoiseConfig()) -> np.ndarray:
    """Noisy copy of a clean depth image (H, W) or batch (B, H, W)."""
    depth = np.asarray(depth)
    if depth.ndim == 2:
        return apply_one(depth, rng, cfg)
    return np.stack([apply_one(x, rng, cfg) for x in depth])
