"""Onboard depth preprocessing, shared by real-bag ingestion (train.rosbag) and the onboard runtime
(export.runtime), so training and flight see identical images. numpy and opencv only: no JAX.

A raw depth image (counts or metres) becomes (96, 160) float32 metres with 0 = invalid: values outside
[min_range, max_range] are invalid, the image is resized to 160x96 (nearest at pixel centres, or an
area average of the valid pixels with a coverage threshold), and invalid holes of at most
`max_hole_px` pixels are filled with the farthest neighbour (RealSense's "farest_from_around").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DepthConfig:
    out_wh: tuple[int, int] = (160, 96)
    max_range_m: float = 6.0
    min_range_m: float = 0.0
    resize: str = "nearest"  # "nearest" | "area"
    area_min_valid: float = 0.5
    fill_holes: bool = True
    max_hole_px: int = 12


def _fill_small_holes(depth_HxW: np.ndarray, max_hole_px: int) -> np.ndarray:
    import cv2  # imported where used: training on sim shards needs no opencv

    invalid = (depth_HxW <= 0).astype(np.uint8)
    _, labels, stats, _ = cv2.connectedComponentsWithStats(invalid, connectivity=4)
    small = (invalid > 0) & (stats[labels, cv2.CC_STAT_AREA] <= max_hole_px)
    out = depth_HxW.copy()
    kernel = np.ones((3, 3), np.uint8)
    for _ in range(max_hole_px):  # a hole of n pixels closes in at most n rounds
        todo = small & (out <= 0)
        if not todo.any():
            break
        out[todo] = cv2.dilate(out, kernel)[todo]
    return out


def _metres_in_range(raw: np.ndarray, scale_m: float, cfg: DepthConfig):
    """Counts -> (float32 metres with 0 where invalid, validity mask), per pixel."""
    d64 = raw.astype(np.float64) * scale_m  # float64 so 6000 mm is exactly 6 m
    valid = np.isfinite(d64) & (d64 > 0) & (d64 >= cfg.min_range_m) & (d64 <= cfg.max_range_m)
    return np.where(valid, d64, 0.0).astype(np.float32), valid


def preprocess_depth(raw_HxW: np.ndarray, scale_m: float = 0.001, cfg: DepthConfig = DepthConfig()):
    """Raw depth image (counts or metres) -> (96, 160) float32 metres, 0 = invalid (module doc)."""
    import cv2

    w, h = cfg.out_wh
    raw = np.asarray(raw_HxW)
    if cfg.resize == "nearest":
        # One source pixel per output pixel, so the per-pixel range test commutes with the resize:
        # sample first and test 15,360 pixels, not the 407,040 of an 848x480 frame (onboard CPU time).
        if raw.dtype not in (np.uint8, np.uint16, np.int16, np.float32, np.float64):
            raw = raw.astype(np.float64)
        small = cv2.resize(np.ascontiguousarray(raw), (w, h), interpolation=cv2.INTER_NEAREST_EXACT)
        out, _ = _metres_in_range(small, scale_m, cfg)
    elif cfg.resize == "area":
        d, valid = _metres_in_range(raw, scale_m, cfg)
        num = cv2.resize(d, (w, h), interpolation=cv2.INTER_AREA)
        frac = cv2.resize(valid.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
        ok = frac >= cfg.area_min_valid
        out = np.where(ok, num / np.where(ok, frac, 1.0), 0.0).astype(np.float32)
    else:
        raise ValueError(f"resize must be 'nearest' or 'area', got {cfg.resize!r}")
    if cfg.fill_holes:
        out = _fill_small_holes(out, cfg.max_hole_px)
    return out
