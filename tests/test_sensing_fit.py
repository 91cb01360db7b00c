"""envs.sensing_fit: the noise model's fit recovers the parameters of frames it generated itself."""

import dataclasses

import jax
import numpy as np
import pytest

from envs import forest, sensing, sensing_fit, stereo_check
from envs.stereo import StereoConfig, truth_from_z


@pytest.fixture(scope="module")
def truth():
    """True depth frames (160 x 96, real-bag resize) from training-like forests."""
    cfg = stereo_check.RunConfig(frames=12, world=forest.WorldConfig(sparsity=8.0))
    worlds, pos, rot = stereo_check.random_poses(jax.random.key(3), cfg)
    from envs import depth

    sc = StereoConfig()
    z = jax.vmap(lambda w, p, r: depth.render(w, p, r, sc.truth_camera()))(worlds, pos, rot)
    return truth_from_z(np.asarray(z), sc)


def test_sigma_fit_is_least_squares():
    z = np.linspace(1, 6, 11)
    rows = [(zz, 0.003 + 0.005 * zz**2, 100) for zz in z]
    np.testing.assert_allclose(sensing_fit.fit_sigma(rows), (0.003, 0.005), rtol=1e-9)
    rows = [(zz, 0.004 * zz**2 - 0.01, 100) for zz in z]  # a negative intercept: refit through 0
    s0, s2 = sensing_fit.fit_sigma(rows)
    assert s0 == 0.0 and 0.0035 < s2 < 0.004


def test_fit_recovers_a_known_model(truth):
    """'Stereo' made by the noise model with known parameters: the fit finds them again (the edge
    pair on its grid, the noise within 10 %, the hole rate within 20 %), and its statistics match."""
    known = dataclasses.replace(
        sensing.SensingConfig(),
        depth=dataclasses.replace(
            sensing.SensingConfig().depth, sigma_0=0.004, sigma_z2=0.006, edge_dropout=0.6, hole_rate=1e-3
        ),  # fmt: skip
        edge_fatten_px=2,
    )
    fake = sensing_fit.model_depth(truth, known, seed=7)
    fitted, search = sensing_fit.fit(fake, truth, seed=11)  # other draws than the data's
    assert (fitted.depth.edge_dropout, fitted.edge_fatten_px) == (0.6, 2)
    assert fitted.depth.sigma_z2 == pytest.approx(0.006, rel=0.1)
    assert fitted.depth.sigma_0 == pytest.approx(0.004, abs=0.002)
    assert fitted.depth.hole_rate == pytest.approx(1e-3, rel=0.2)
    assert len(search["grid"]) == 2 * len(sensing_fit.DROPOUTS) * len(sensing_fit.FATTEN_PX)
    st = stereo_check.statistics
    both = sensing_fit.compare(st(fake, truth), st(sensing_fit.model_depth(truth, fitted, seed=5), truth))
    for name, (a, b) in both.items():
        assert b == pytest.approx(a, abs=0.02), name
