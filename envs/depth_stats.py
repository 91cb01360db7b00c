"""Depth statistics against the truth of the same pixels: fill rate, relative error by distance, at
4 m (the D455 data sheet's figure), and at depth discontinuities. envs.stereo_check applies them to the
stereo model, envs.sensing_fit to the noise model fitted to it.

Shape legend: (..., h, w) depth images, 0 = no return.
"""

from __future__ import annotations

import numpy as np


def edge_mask(truth_BxHxW: np.ndarray, step_m: float = 0.5, dilate: int = 1) -> np.ndarray:
    """Pixels next to a depth step >= step_m (no return counts as infinitely far), grown by `dilate`."""
    t = np.where(truth_BxHxW > 0, truth_BxHxW, np.inf).astype(np.float64)
    e = np.zeros(t.shape, bool)
    for axis in (-1, -2):
        a, b = np.swapaxes(t, axis, -1)[..., :-1], np.swapaxes(t, axis, -1)[..., 1:]
        with np.errstate(invalid="ignore"):
            step = ~(np.abs(a - b) < step_m) & (np.isfinite(a) | np.isfinite(b))
        es = np.swapaxes(e, axis, -1)  # a view: writes go into e
        es[..., :-1] |= step
        es[..., 1:] |= step
    for _ in range(dilate):
        g = e.copy()
        g[..., 1:, :] |= e[..., :-1, :]
        g[..., :-1, :] |= e[..., 1:, :]
        g[..., :, 1:] |= e[..., :, :-1]
        g[..., :, :-1] |= e[..., :, 1:]
        e = g
    return e


def _errors(stereo, truth, mask) -> dict:
    """Fill rate and relative-error summary of the pixels in `mask` with a true return."""
    t_ok = mask & (truth > 0)
    both = t_ok & (stereo > 0)
    n_t, n_b = int(t_ok.sum()), int(both.sum())
    out = {"true_px": n_t, "fill_rate": n_b / n_t if n_t else None}
    if n_b:
        rel = (stereo[both].astype(np.float64) - truth[both]) / truth[both]
        out.update(
            rms_rel=float(np.sqrt(np.mean(rel**2))),
            bias_rel=float(np.mean(rel)),
            median_abs_rel=float(np.median(np.abs(rel))),
            outlier_frac=float(np.mean(np.abs(rel) > 0.1)),  # > 10 % off
            near_frac=float(np.mean(rel < -0.1)),  # > 10 % too near: foreground fattened over background
        )
    return out


def statistics(stereo, truth, max_range: float = 6.0, bin_m: float = 0.5, step_m: float = 0.5) -> dict:
    """Pooled comparison of stereo with true depth, (..., h, w) each, 0 = no return (module doc)."""
    stereo, truth = np.asarray(stereo, np.float64), np.asarray(truth, np.float64)
    every = np.ones(truth.shape, bool)
    out = {"all": _errors(stereo, truth, every)}
    edges = edge_mask(truth, step_m)
    out["edges"] = {"near_edge": _errors(stereo, truth, edges), "elsewhere": _errors(stereo, truth, ~edges)}
    out["edges"]["edge_px_frac"] = float(edges[truth > 0].mean()) if (truth > 0).any() else None
    lo_hi = np.arange(0.0, max_range + 1e-9, bin_m)
    out["by_distance"] = [
        {
            "lo_m": float(lo),
            "hi_m": float(lo + bin_m),
            **_errors(stereo, truth, (truth >= lo) & (truth < lo + bin_m)),
        }
        for lo in lo_hi[:-1]
    ]
    out["at_4m"] = _errors(stereo, truth, (truth >= 3.5) & (truth < 4.5))
    out["spurious_frac"] = float(((stereo > 0) & (truth <= 0)).sum() / max((truth <= 0).sum(), 1))
    return out
