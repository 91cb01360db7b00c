"""The realistic profile's depth noise model (envs.sensing.noisy_depth) fitted to the stereo pipeline.

The closed-loop evaluation flies the noise model, not the stereo matcher (host OpenCV, far too slow for
thousands of worlds per step), so the model must be shown to reproduce the stereo statistics. `fit`
takes stereo and true depth of the same frames (envs.stereo_check renders them) and chooses the
model's parameters:

  sigma_0, sigma_z2   weighted least squares of sigma(z) = sigma_0 + sigma_z2 z^2 on the robust (MAD)
                      spread of stereo minus truth in each distance bin: the matcher's inlier noise
  edge_dropout,       a grid search, the model run on the same true frames, for the edge statistics
  edge_fatten_px      (fill rate, share > 10 % off, share > 10 % too near) within a pixel of a step
  hole_rate           so that the model's fill rate away from edges matches the stereo one (what the
                      model without holes keeps there, less the holes' cover); then the edge search
                      again with these holes

`compare` lays the stereo and model statistics side by side (envs.stereo_check writes it to
results/stereo.json). Shapes: B frames, h x w depth.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from envs import depth_stats, sensing

DROPOUTS = (0.0, 0.15, 0.3, 0.45, 0.6, 0.75, 0.9)
FATTEN_PX = (0, 1, 2)
_EDGE_KEYS = ("fill_rate", "outlier_frac", "near_frac")


def robust_sigma_by_distance(stereo, truth, bins_m) -> list[tuple[float, float, int]]:
    """(bin centre z, 1.4826 x median |e - median e| of e = stereo - truth in m, pixels) per bin."""
    both = (stereo > 0) & (truth > 0)
    out = []
    for lo, hi in zip(bins_m[:-1], bins_m[1:], strict=True):
        m = both & (truth >= lo) & (truth < hi)
        if m.sum() >= 50:
            e = (stereo[m] - truth[m]).astype(np.float64)
            out.append((0.5 * (lo + hi), 1.4826 * float(np.median(np.abs(e - np.median(e)))), int(m.sum())))
    return out


def fit_sigma(rows) -> tuple[float, float]:
    """Least squares (weights: pixel counts) of sigma = s0 + s2 z^2, both kept >= 0."""
    z, s, n = (np.array(c, np.float64) for c in zip(*rows, strict=True))
    a = np.stack([np.ones_like(z), z**2], 1) * np.sqrt(n)[:, None]
    s0, s2 = np.linalg.lstsq(a, s * np.sqrt(n), rcond=None)[0]
    if s0 < 0:  # refit through the origin
        s0, s2 = 0.0, float(np.sum(n * s * z**2) / np.sum(n * z**4))
    return float(max(s0, 0.0)), float(max(s2, 0.0))


@functools.partial(jax.jit, static_argnames="cfg")
def _apply(key, truth_BxHxW, cfg: sensing.SensingConfig):
    keys = jax.random.split(key, truth_BxHxW.shape[0])
    return jax.vmap(lambda k, d: sensing.noisy_depth(k, d, cfg))(keys, truth_BxHxW)


def model_depth(truth_BxHxW, cfg: sensing.SensingConfig, seed: int = 0) -> np.ndarray:
    """The noise model applied to each true frame (as the realistic profile does in flight)."""
    return np.asarray(_apply(jax.random.key(seed), jnp.asarray(truth_BxHxW, jnp.float32), cfg))


def _edge_stats(st: dict) -> np.ndarray:
    e = st["edges"]["near_edge"]
    return np.array([e.get(k) or 0.0 for k in _EDGE_KEYS])


def fit(stereo, truth, base: sensing.SensingConfig | None = None, seed: int = 0):
    """-> (fitted SensingConfig, the search's record). Odometry fields are kept from `base` (default:
    SensingConfig())."""
    base = sensing.SensingConfig() if base is None else base
    stereo, truth = np.asarray(stereo, np.float32), np.asarray(truth, np.float32)
    rng_max = base.depth.max_range
    target = depth_stats.statistics(stereo, truth, rng_max)
    s0, s2 = fit_sigma(robust_sigma_by_distance(stereo, truth, np.arange(0.5, rng_max + 1e-9, 0.5)))
    noise = dataclasses.replace(base.depth, sigma_0=s0, sigma_z2=s2, hole_rate=0.0)
    want = _edge_stats(target)
    fill_want = target["edges"]["elsewhere"]["fill_rate"] or 1.0
    trials = []

    def model_stats(cfg):
        return depth_stats.statistics(model_depth(truth, cfg, seed), truth, rng_max)

    for _ in range(2):  # the edge pair given the holes, then the holes given the pair, twice
        best = None
        for drop, px in itertools.product(DROPOUTS, FATTEN_PX):
            depth = dataclasses.replace(noise, edge_dropout=drop)
            cfg = dataclasses.replace(base, depth=depth, edge_fatten_px=px)
            loss = float(np.sum((_edge_stats(model_stats(cfg)) - want) ** 2))
            trials.append({"edge_dropout": drop, "edge_fatten_px": px, "hole_rate": noise.hole_rate,
                           "loss": loss})  # fmt: skip
            if best is None or loss < best[0]:
                best = (loss, cfg)
        # Holes: what the model without them keeps away from edges (its own edge mask, range clipping)
        # against the stereo fill there; a seed grown to hole_size^2 px, seeds independent.
        no_holes = dataclasses.replace(best[1], depth=dataclasses.replace(best[1].depth, hole_rate=0.0))
        fill0 = model_stats(no_holes)["edges"]["elsewhere"]["fill_rate"] or 1.0
        cover = min(max(1.0 - fill_want / fill0, 0.0), 0.5)
        rate = 1.0 - (1.0 - cover) ** (1.0 / noise.hole_size**2)
        noise = dataclasses.replace(best[1].depth, hole_rate=float(rate))
    fitted = dataclasses.replace(best[1], depth=noise)
    return fitted, {"sigma_0": s0, "sigma_z2": s2, "hole_rate": noise.hole_rate, "grid": trials}


def compare(stereo_stats: dict, model_stats: dict) -> dict:
    """The figures the two should share, stereo beside model: {name: [stereo, model]}."""

    def pick(st):
        a, e, f4 = st["all"], st["edges"], st["at_4m"]
        return {
            "fill_rate": a["fill_rate"],
            "fill_near_edge": e["near_edge"]["fill_rate"],
            "fill_elsewhere": e["elsewhere"]["fill_rate"],
            "median_abs_rel_at_4m": f4.get("median_abs_rel"),
            "rms_rel_at_4m": f4.get("rms_rel"),
            "outlier_frac_near_edge": e["near_edge"].get("outlier_frac"),
            "near_frac_near_edge": e["near_edge"].get("near_frac"),
            "outlier_frac_elsewhere": e["elsewhere"].get("outlier_frac"),
        }

    s, m = pick(stereo_stats), pick(model_stats)
    return {k: [s[k], m[k]] for k in s}
