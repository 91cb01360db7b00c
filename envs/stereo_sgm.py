"""Semi-global matching in JAX: the D455 model's depth from its IR pair on the accelerator, in batch.

envs.stereo matches with OpenCV's SGBM on the host, one frame per core; this is the same kind of
matcher as one jitted program over a batch of frames, so level-1 data need no host matching. The left
image is the reference; disparity d means left pixel x sees what right pixel x - d sees. Per frame:

  1. cost C(y, x, d): by default SGBM's, the absolute difference of the horizontal Sobel derivatives
     (clipped to +-pre_filter_cap) of left pixel x and right pixel x - d, summed over a block_size
     square (``cost="census"``: the Hamming distance of 5 x 5 census bits over a 3 x 3 box); where
     x - d leaves the image the cost is the largest possible
  3. aggregation along 4 paths r (left to right, right to left, down, up), Hirschmuller's recurrence
        L_r(p, d) = C(p, d) + min(L_r(p - r, d), L_r(p - r, d +- 1) + P1, min_k L_r(p - r, k) + P2)
                    - min_k L_r(p - r, k)
     each path a `lax.scan` along its axis; S = sum_r L_r
  4. winner takes all, d* = argmin_d S, rejected unless S(d*) (1 + uniqueness / 100) is below every
     S(d) with |d - d*| > 1 (SGBM's uniqueness ratio)
  5. left-right check: the right view's disparity from the same S, d_R(x') = argmin_d S(x' + d, d);
     rejected where |d*(x) - d_R(x - d*)| exceeds `disp12_max_diff`
  6. sub-pixel: a parabola through S at d* - 1, d*, d* + 1, then (as envs.stereo does for SGBM) a
     parabola through the images' SSD over refine_window at the rounded disparity +- 1
  7. a disparity off the median of its valid 3 x 3 neighbours by more than median_max_diff is
     rejected (a cheap stand-in for SGBM's speckle filter)

`match_batch` returns disparity in pixels, -1 where rejected, in SGBM's fixed point (x 16, int16) so
that envs.stereo's depth conversion and resize take either matcher's output unchanged.

Shape legend: B frames, H x W native image, D disparities.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

_CENSUS = 2  # half window: 5 x 5
_BOX = 1  # half window of the cost box: 3 x 3
MAX_COST = 24 * (2 * _BOX + 1) ** 2


@dataclasses.dataclass(frozen=True)
class SGMConfig:
    num_disparities: int = 64
    p1: float = 12.0  # penalty of a 1 px disparity change between neighbours (cost units: bits)
    p2: float = 96.0  # penalty of a larger jump
    uniqueness_ratio: int = 10  # %
    disp12_max_diff: int = 1  # px
    cost: str = "sad"  # "sad": SGBM's pre-filtered absolute differences; "census": 5 x 5 census bits
    block_size: int = 5  # the SAD cost's window
    pre_filter_cap: float = 31.0
    refine_window: int = 9  # px, the SSD window of the sub-pixel re-fit (as envs.stereo's); 0: none
    median_max_diff: float = 1.0  # px: rejected where off its 3 x 3 median by more (speckles); 0: off

    def __post_init__(self):
        if self.cost not in ("sad", "census"):
            raise ValueError(f"SGMConfig.cost={self.cost!r} must be 'sad' or 'census'")
        if self.num_disparities < 3 or not 0 < self.p1 <= self.p2:
            raise ValueError(
                f"SGMConfig: num_disparities={self.num_disparities!r} must be >= 3 and "
                f"0 < p1={self.p1!r} <= p2={self.p2!r}"
            )


def census(img_BxHxW):
    """24-bit census of each pixel's 5 x 5 neighbourhood (edge pixels replicated), uint32 (B, H, W)."""
    r = _CENSUS
    h, w = img_BxHxW.shape[1:]
    pad = jnp.pad(img_BxHxW, ((0, 0), (r, r), (r, r)), mode="edge")
    out = jnp.zeros(img_BxHxW.shape, jnp.uint32)
    bit = 0
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            if dy == 0 and dx == 0:
                continue
            nb = pad[:, r + dy : r + dy + h, r + dx : r + dx + w]
            out = out | ((nb < img_BxHxW).astype(jnp.uint32) << bit)
            bit += 1
    return out


def _box(x_BxHxWxD, r: int):
    """Sum over a (2r+1) x (2r+1) window in (H, W), zero padding."""
    k = 2 * r + 1
    pads = ((0, 0), (r, r), (r, r), (0, 0))
    return jax.lax.reduce_window(x_BxHxWxD, 0.0, jax.lax.add, (1, k, k, 1), (1, 1, 1, 1), pads)


def sobel_capped(img_BxHxW, cap: float):
    """SGBM's pre-filter: the horizontal Sobel derivative clipped to +-cap (edge pixels replicated)."""
    p = jnp.pad(img_BxHxW, ((0, 0), (1, 1), (1, 1)), mode="edge")
    h, w = img_BxHxW.shape[1:]
    at = lambda dy, dx: p[:, 1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]  # noqa: E731
    gx = (at(-1, 1) + 2 * at(0, 1) + at(1, 1)) - (at(-1, -1) + 2 * at(0, -1) + at(1, -1))
    return jnp.clip(gx, -cap, cap)


def _volume(left_feat, right_feat, n_disp: int, pixel_cost, box_r: int, worst: float):
    """Costs (B, H, W, D): pixel_cost(left feature, right feature at x - d, whether x - d >= 0) summed
    over a (2 box_r + 1) square, `worst` where x - d < 0."""
    w = left_feat.shape[-1]
    cols = jnp.arange(w)
    shifted = lambda d: jnp.pad(right_feat, ((0, 0), (0, 0), (d, 0)))[..., :w]  # noqa: E731
    vols = [pixel_cost(left_feat, shifted(d), cols >= d) for d in range(n_disp)]
    c = _box(jnp.stack(vols, -1), box_r)
    return jnp.where(cols[:, None] >= jnp.arange(n_disp)[None], c, worst)


def sad_volume(left_BxHxW, right_BxHxW, n_disp: int, block: int, cap: float):
    """Box-summed (block x block) absolute differences of the pre-filtered images (B, H, W, D);
    the largest possible cost where x - d < 0."""
    fl, fr = sobel_capped(left_BxHxW, cap), sobel_capped(right_BxHxW, cap)
    sad = lambda lf, rf, _inside: jnp.abs(lf - rf)  # noqa: E731  (zero padding beyond the edge)
    return _volume(fl, fr, n_disp, sad, block // 2, 2 * cap * block * block)


def cost_volume(left_BxHxW, right_BxHxW, n_disp: int):
    """Box-summed census Hamming costs C (B, H, W, D), float32; MAX_COST where x - d < 0."""

    def hamming(cl, cr, inside):
        return jnp.where(inside, jax.lax.population_count(cl ^ cr).astype(jnp.float32), 24.0)

    return _volume(census(left_BxHxW), census(right_BxHxW), n_disp, hamming, _BOX, float(MAX_COST))


def _path(c_NxLxD, p1: float, p2: float, reverse: bool):
    """One aggregation path along axis 1 of (N, L, D) costs (N independent lines)."""

    def step(prev_NxD, c_NxD):
        m = jnp.min(prev_NxD, -1, keepdims=True)
        up = jnp.pad(prev_NxD[:, 1:], ((0, 0), (0, 1)), constant_values=jnp.inf)
        down = jnp.pad(prev_NxD[:, :-1], ((0, 0), (1, 0)), constant_values=jnp.inf)
        best = jnp.minimum(jnp.minimum(prev_NxD, jnp.minimum(up, down) + p1), m + p2)
        cur = c_NxD + best - m
        return cur, cur

    first = jnp.zeros_like(c_NxLxD[:, 0])
    _, out = jax.lax.scan(step, first, jnp.moveaxis(c_NxLxD, 1, 0), reverse=reverse)
    return jnp.moveaxis(out, 0, 1)


def aggregate(c_BxHxWxD, cfg: SGMConfig):
    """S = sum of the 4 paths' L_r, (B, H, W, D)."""
    b, h, w, d = c_BxHxWxD.shape
    rows = c_BxHxWxD.reshape(b * h, w, d)
    s = _path(rows, cfg.p1, cfg.p2, False) + _path(rows, cfg.p1, cfg.p2, True)
    s = s.reshape(b, h, w, d)
    cols = jnp.swapaxes(c_BxHxWxD, 1, 2).reshape(b * w, h, d)
    v = _path(cols, cfg.p1, cfg.p2, False) + _path(cols, cfg.p1, cfg.p2, True)
    return s + jnp.swapaxes(v.reshape(b, w, h, d), 1, 2)


def disparity(s_BxHxWxD, cfg: SGMConfig):
    """Winner takes all with the uniqueness test, the left-right check and the sub-pixel parabola:
    disparity in px, float32 (B, H, W), -1 where rejected."""
    n = s_BxHxWxD.shape[-1]
    w = s_BxHxWxD.shape[2]
    d_idx = jnp.arange(n)
    best = jnp.argmin(s_BxHxWxD, -1)
    s_best = jnp.min(s_BxHxWxD, -1)
    far = jnp.abs(d_idx - best[..., None]) > 1
    second = jnp.min(jnp.where(far, s_BxHxWxD, jnp.inf), -1)
    unique = s_best * (1 + cfg.uniqueness_ratio / 100) < second
    # Right view: pixel x' matches left pixel x' + d; S of that pair is S(x' + d, d).
    xs = jnp.arange(w)
    src = xs[:, None] + d_idx[None]  # (W, D): left column of right pixel x' at disparity d
    ok = src < w
    s_right = _right_view(s_BxHxWxD, src, ok)
    best_r = jnp.argmin(s_right, -1)  # (B, H, W) disparity of each right pixel
    x_r = jnp.clip(xs - best, 0, w - 1)
    back = jnp.take_along_axis(best_r, x_r, axis=2)
    consistent = (jnp.abs(back - best) <= cfg.disp12_max_diff) & (xs - best >= 0)
    # Sub-pixel: a parabola through the three costs around the winner.
    i0 = jnp.clip(best, 1, n - 2)
    c_m, c_0, c_p = (jnp.take_along_axis(s_BxHxWxD, (i0 + k)[..., None], -1)[..., 0] for k in (-1, 0, 1))
    curv = c_m - 2 * c_0 + c_p
    delta = jnp.where(curv > 0, 0.5 * (c_m - c_p) / jnp.where(curv > 0, curv, 1.0), 0.0)
    sub = jnp.where((best >= 1) & (best <= n - 2), i0 + jnp.clip(delta, -0.5, 0.5), best.astype(jnp.float32))
    keep = unique & consistent & (best > 0)
    return jnp.where(keep, sub, -1.0)


def _right_view(s_BxHxWxD, src_WxD, ok_WxD):
    """S seen from the right image, (B, H, W, D): entry (x', d) is S(x' + d, d), inf past the edge."""
    gathered = jnp.take_along_axis(
        s_BxHxWxD, jnp.clip(src_WxD, 0, s_BxHxWxD.shape[2] - 1)[None, None], axis=2
    )
    return jnp.where(ok_WxD[None, None], gathered, jnp.inf)


def refine_ssd(left_BxHxW, right_BxHxW, d_BxHxW, window: int):
    """Disparity re-fitted by a parabola through the images' SSD (window x window) at its rounded
    value +- 1 px: a cost without the aggregated cost's whole-pixel lock; kept where the fit fails."""
    w = left_BxHxW.shape[-1]
    d0 = jnp.rint(d_BxHxW).astype(jnp.int32)
    xs = jnp.arange(w)
    r = window // 2
    pads = ((0, 0), (r, r), (r, r))
    ssd = []
    for k in (-1, 0, 1):
        src = xs - (d0 + k)
        right = jnp.take_along_axis(right_BxHxW, jnp.clip(src, 0, w - 1), axis=2)
        diff = jnp.where(src >= 0, (left_BxHxW - right) ** 2, jnp.inf)
        ssd.append(jax.lax.reduce_window(diff, 0.0, jax.lax.add, (1, window, window), (1, 1, 1), pads))
    c_m, c_0, c_p = ssd
    curv = c_m - 2 * c_0 + c_p
    ok = jnp.isfinite(curv) & (curv > 0)
    delta = jnp.where(ok, 0.5 * (c_m - c_p) / jnp.where(ok, curv, 1.0), 0.0)
    ok &= jnp.abs(delta) <= 0.5
    return jnp.where((d_BxHxW > 0) & ok, d0 + delta, d_BxHxW)


def median_check(d_BxHxW, max_diff: float):
    """-1 where a disparity is off the median of its valid 3 x 3 neighbours by more than max_diff."""
    valid = d_BxHxW > 0
    pad = jnp.pad(jnp.where(valid, d_BxHxW, jnp.nan), ((0, 0), (1, 1), (1, 1)), constant_values=jnp.nan)
    h, w = d_BxHxW.shape[1:]
    nb = jnp.stack([pad[:, dy : dy + h, dx : dx + w] for dy in range(3) for dx in range(3)], -1)
    med = jnp.nanmedian(nb, -1)
    return jnp.where(valid & (jnp.abs(d_BxHxW - med) <= max_diff), d_BxHxW, -1.0)


@functools.partial(jax.jit, static_argnames="cfg")
def match_batch(left_u8_BxHxW, right_u8_BxHxW, cfg: SGMConfig):
    """SGM disparity of each left image in SGBM's fixed point: int16 (B, H, W), x 16, -16 invalid."""
    left, right = left_u8_BxHxW.astype(jnp.float32), right_u8_BxHxW.astype(jnp.float32)
    if cfg.cost == "census":
        c = cost_volume(left, right, cfg.num_disparities)
    else:
        c = sad_volume(left, right, cfg.num_disparities, cfg.block_size, cfg.pre_filter_cap)
    s = aggregate(c, cfg)
    d = disparity(s, cfg)
    if cfg.refine_window:
        d = refine_ssd(left, right, d, cfg.refine_window)
    if cfg.median_max_diff:
        d = median_check(d, cfg.median_max_diff)
    return jnp.where(d > 0, jnp.rint(d * 16), -16).astype(jnp.int16)
