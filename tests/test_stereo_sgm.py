"""envs.stereo_sgm (the JAX matcher) against numpy references, known shifts and the flat-wall data sheet."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import stereo, stereo_sgm
from tests.test_stereo import CAM_POS, CFG, _wall

JAX = dataclasses.replace(CFG, matcher="jax", jax_batch=2)


def test_census_bits_against_a_pixel_loop():
    img = np.random.default_rng(0).integers(0, 255, (1, 7, 9)).astype(np.float32)
    ours = np.asarray(stereo_sgm.census(jnp.asarray(img)))[0]
    pad = np.pad(img[0], 2, mode="edge")
    for y in range(7):
        for x in range(9):
            bits, k = 0, 0
            for dy in range(-2, 3):
                for dx in range(-2, 3):
                    if dy or dx:
                        bits |= int(pad[y + 2 + dy, x + 2 + dx] < img[0, y, x]) << k
                        k += 1
            assert ours[y, x] == bits


def test_right_view_and_path_recurrence_against_loops():
    rng = np.random.default_rng(1)
    s = rng.uniform(0, 10, (1, 2, 6, 4)).astype(np.float32)
    d_idx, xs = np.arange(4), np.arange(6)
    src = xs[:, None] + d_idx[None]
    right = np.asarray(stereo_sgm._right_view(jnp.asarray(s), jnp.asarray(src), jnp.asarray(src < 6)))
    for x in range(6):
        for d in range(4):
            want = s[0, :, x + d, d] if x + d < 6 else np.full(2, np.inf)
            np.testing.assert_array_equal(right[0, :, x, d], want)
    c = rng.uniform(0, 10, (3, 5, 4)).astype(np.float32)
    p1, p2 = 1.5, 4.0
    got = np.asarray(stereo_sgm._path(jnp.asarray(c), p1, p2, False))
    ref = np.zeros_like(c)
    ref[:, 0] = c[:, 0]
    for i in range(1, 5):
        prev = ref[:, i - 1]
        m = prev.min(-1, keepdims=True)
        up = np.pad(prev[:, 1:], ((0, 0), (0, 1)), constant_values=np.inf)
        down = np.pad(prev[:, :-1], ((0, 0), (1, 0)), constant_values=np.inf)
        ref[:, i] = c[:, i] + np.minimum(np.minimum(prev, np.minimum(up, down) + p1), m + p2) - m
    np.testing.assert_allclose(got, ref, rtol=1e-6)


@pytest.mark.parametrize("shift", [7.0, 12.4])
def test_a_shifted_texture_gives_its_shift(shift):
    """Right = left moved by `shift` px (linear interpolation of a smooth random texture, as the
    supersampled IR images are): the interior's disparity is the shift, to 0.1 px after the re-fit."""
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(2)
    left = gaussian_filter(rng.uniform(0, 255, (40, 96)), 1.2)
    left = 255 * (left - left.min()) / np.ptp(left)
    x = np.arange(96, dtype=np.float64)
    right = np.stack([np.interp(x + shift, x, row) for row in left])  # right(x) = left(x + shift)
    cfg = stereo.sgm_config(dataclasses.replace(CFG, num_disparities=32))
    disp = np.asarray(stereo_sgm.match_batch(left[None].astype(np.uint8), right[None].astype(np.uint8), cfg))
    inner = disp[0, 6:-6, 40:-6] / 16.0
    assert (inner > 0).mean() > 0.95
    assert np.median(np.abs(inner[inner > 0] - shift)) < 0.1


@pytest.mark.parametrize(("z", "rms_max", "gross_max"), [(1.0, 0.006, 1e-3), (4.0, 0.02, 0.02)])
def test_flat_wall_from_the_jax_matcher(z, rms_max, gross_max):
    """The D455 model's rendered pair of a flat wall, matched by the jax matcher: filled, few gross
    errors (> 5 % off: it has no speckle filter, SGBM's removes isolated ones) and the rest within
    SGBM's bounds of tests/test_stereo.py (the data sheet's 2 % at 4 m)."""
    s, t = stereo.stereo_depth(_wall(z), CAM_POS, jnp.eye(3), JAX, jax.random.key(0))
    ok = s > 0
    assert ok.mean() > 0.9
    rel = (s[ok].astype(np.float64) - z) / z
    gross = np.abs(rel) > 0.05
    assert gross.mean() < gross_max
    assert np.sqrt(np.mean(rel[~gross] ** 2)) < rms_max and abs(np.mean(rel[~gross])) < rms_max / 2


def test_matcher_field_is_checked():
    with pytest.raises(ValueError, match="matcher='gpu'"):
        dataclasses.replace(CFG, matcher="gpu")
    assert CFG.matcher == "auto" and not stereo.uses_jax_matcher(CFG)  # on this CPU: sgbm
