"""Sim-to-real depth noise: statistics, edge dropouts, holes, range clipping."""

import numpy as np
import pytest

from envs import depth_noise as dn

QUIET = dict(edge_dropout=0.0, hole_rate=0.0)


@pytest.mark.parametrize("z", [1.0, 2.5, 5.0])
def test_noise_std_follows_quadratic_range_model(z):
    cfg = dn.NoiseConfig(**QUIET, max_range=10.0)
    img = np.full((8, 96, 160), z, np.float32)
    out = dn.apply(img, np.random.default_rng(0), cfg)
    err = out[out > 0] - z
    assert (out > 0).mean() > 0.99
    assert np.std(err) == pytest.approx(cfg.sigma_0 + cfg.sigma_z2 * z**2, rel=0.03)
    assert abs(err.mean()) < 4 * np.std(err) / np.sqrt(err.size)


def test_edge_dropouts_sit_on_depth_discontinuities():
    cfg = dn.NoiseConfig(hole_rate=0.0, sigma_0=0.0, sigma_z2=0.0, edge_dropout=0.5, edge_width=2)
    img = np.full((4, 96, 160), 5.0, np.float32)
    img[:, :, 80:] = 2.0  # a trunk's silhouette: a 3 m step between columns 79 and 80
    out = dn.apply(img, np.random.default_rng(1), cfg)
    dropped = (out == 0) & (img > 0)
    cols = np.nonzero(dropped.any(axis=(0, 1)))[0]
    assert cols.min() >= 80 - 2 and cols.max() <= 79 + 2  # only within edge_width of the step
    band = dropped[:, :, 78:82]
    assert band.mean() == pytest.approx(cfg.edge_dropout, abs=0.05)
    np.testing.assert_array_equal(out[~dropped], img[~dropped])  # no noise asked for: untouched


def test_small_steps_are_not_edges_and_invalid_borders_are():
    cfg = dn.NoiseConfig(hole_rate=0.0, edge_dropout=1.0, edge_width=1)
    img = np.full((96, 160), 3.0, np.float32)
    img[:, 100:] = 3.1  # 10 cm: smooth surface, below edge_jump
    img[:10] = 0.0  # sky: no return
    mask = dn.edge_mask(img, cfg)
    assert not mask[20:, 90:110].any()
    assert mask[10].all() and not mask[12].any()  # the first valid row next to the sky is an edge


def test_range_clipping_holes_and_invalid_pixels():
    cfg = dn.NoiseConfig(edge_dropout=0.0, hole_rate=2e-3, hole_size=3)
    img = np.full((16, 96, 160), 3.0, np.float32)
    img[:, :, :20] = 0.0  # no return stays no return
    img[:, :, 20:30] = 0.2  # closer than min_range
    out = dn.apply(img, np.random.default_rng(2), cfg)
    assert np.all(out[:, :, :30] == 0)
    assert np.all((out == 0) | ((out >= cfg.min_range) & (out <= cfg.max_range)))
    # A pixel is in a hole if any seed falls in its 3x3 neighbourhood (interior pixels).
    expected = 1 - (1 - cfg.hole_rate) ** 9
    assert (out[:, 5:-5, 40:-5] == 0).mean() == pytest.approx(expected, rel=0.15)
    again = dn.apply(img, np.random.default_rng(2), cfg)
    np.testing.assert_array_equal(out, again)  # seeded: reproducible


def test_bad_config_names_field_and_value():
    with pytest.raises(ValueError, match="edge_dropout=1.5"):
        dn.NoiseConfig(edge_dropout=1.5)
    with pytest.raises(ValueError, match="sigma_z2=-0.1"):
        dn.NoiseConfig(sigma_z2=-0.1)
