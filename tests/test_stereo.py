"""envs.stereo against closed forms: flat walls, the pair's geometry, the emitter's pattern, the
disparity-to-depth law and its range limits, the statistics, and the config's errors."""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import forest, stereo, stereo_check

CFG = stereo.StereoConfig()
QUIET = dataclasses.replace(CFG, read_noise=0.0, shot_noise=0.0)  # images without sensor noise
F_PX = 0.5 * 424 / math.tan(math.radians(87.0) / 2)  # closed-form native focal length
CAM_POS = jnp.array([0.0, 0.0, 3.0])  # facing +x, level: R = I (forward, left, up)


def _wall(z: float) -> forest.World:
    """A wall whose face is z m ahead of CAM_POS, 40 m wide, 6 m high: it fills the view."""
    return forest.from_arrays([0, 0, 3], [1, 0, 3], boxes=([[z + 0.5, 0.0, 3.0]], [[0.5, 20.0, 3.0]], [0.0]))


def _ir(z: float, cfg: stereo.StereoConfig):
    left, right = stereo.ir_pair(_wall(z), CAM_POS, jnp.eye(3), cfg, jax.random.key(0))
    return np.asarray(left, np.float64), np.asarray(right, np.float64)


def _shift(a_HxW, b_HxW, shifts, cols=slice(100, 380)):
    """The s minimising the mean squared difference of a(x) and b(x - s), b linearly interpolated."""
    x = np.arange(a_HxW.shape[1], dtype=np.float64)
    a = a_HxW[:, cols]
    cost = [np.mean((a - np.stack([np.interp(x[cols] - s, x, row) for row in b_HxW])) ** 2) for s in shifts]
    return shifts[int(np.argmin(cost))]


def _edges_reference(t_HxW):
    """Pixel loop: a 4-neighbour differs by >= 0.5 m, no return counting as infinitely far."""
    t = np.where(t_HxW > 0, t_HxW, np.inf)
    h, w = t.shape
    out = np.zeros((h, w), bool)
    for y in range(h):
        for x in range(w):
            for dy, dx in ((0, 1), (1, 0), (0, -1), (-1, 0)):
                if 0 <= y + dy < h and 0 <= x + dx < w:
                    a, b = t[y, x], t[y + dy, x + dx]
                    if not (np.isinf(a) and np.isinf(b)) and not abs(a - b) < 0.5:
                        out[y, x] = True
    return out


@pytest.mark.parametrize(("z", "rms_max"), [(1.0, 0.006), (2.0, 0.015), (4.0, 0.02)])
def test_flat_wall_within_data_sheet(z, rms_max):
    # Data sheet: RMS error < 2 % at 4 m; nearer, stereo error falls as z^2 (relative: as z).
    s, t = stereo.stereo_depth(_wall(z), CAM_POS, jnp.eye(3), CFG, jax.random.key(1))
    assert s.shape == t.shape == (96, 160)
    np.testing.assert_allclose(t, z, rtol=1e-5)  # the truth is the wall (no ground, no sky in view)
    ok = s > 0
    assert ok.mean() > 0.9
    rel = (s[ok].astype(np.float64) - z) / z
    assert np.sqrt(np.mean(rel**2)) < rms_max
    assert abs(np.mean(rel)) < rms_max / 2


def test_left_right_offset_is_f_b_over_z():
    # A surface-fixed texture on a fronto-parallel wall: the right image is the left moved by f B / z
    # to the left (the right camera sits B to the right).
    z = 2.0
    left, right = _ir(z, dataclasses.replace(QUIET, emitter=False, ambient=0.5))
    expect = F_PX * 0.095 / z  # 10.6 px
    got = _shift(left, right, np.arange(0.0, 20.0, 0.05))
    assert abs(got - expect) < 0.25
    assert left.std() > 0.02  # textured: the search had something to find


def test_dots_are_fixed_in_the_emitter_frame():
    # Textureless walls at 1 m and 2 m lit by the emitter (B/2 right of the left camera): a dot at
    # emitter-plane u_e lands at u_L = u_e + (B/2) / z, so the left image's pattern moves by
    # f (B/2) (1/1 - 1/2) = 5.3 px to the left between the walls (0 if it were fixed in the camera).
    cfg = dataclasses.replace(QUIET, texture_contrast=0.0, ambient=0.0)
    near, _ = _ir(1.0, cfg)
    far, _ = _ir(2.0, cfg)
    norm = [(im - im.mean()) / im.std() for im in (near, far)]
    expect = F_PX * 0.0475 * (1 / 1.0 - 1 / 2.0)
    got = _shift(norm[0], norm[1], np.arange(-10.0, 10.0, 0.05))
    assert abs(got - expect) < 0.25


def test_emitter_matters_on_a_textureless_wall():
    plain = dataclasses.replace(CFG, texture_contrast=0.0)
    fill = {}
    for on in (True, False):
        s, _ = stereo.stereo_depth(
            _wall(2.0), CAM_POS, jnp.eye(3), dataclasses.replace(plain, emitter=on), jax.random.key(2)
        )
        fill[on] = (s > 0).mean()
    assert fill[True] > 0.9
    assert fill[False] < 0.5


def test_disparity_to_depth_and_range_limits():
    b = 0.095
    assert CFG.focal == pytest.approx(F_PX, rel=1e-12)
    assert CFG.min_range == pytest.approx(F_PX * b / 63, rel=1e-12)  # 64 disparities: 0..63 px
    assert 0.3 < CFG.min_range < 0.45
    d_px = np.array([-1.0, 0.0, 1 / 16, 3.0, 4.0, 5.3125, 10.0, 40.0, 63.0])
    disp16 = np.rint(d_px * 16).astype(np.int16)[None]
    z_expect = F_PX * b / np.where(d_px > 0, d_px, np.nan)
    keep = (d_px > 0) & (z_expect <= 6.0)  # 3 px is 7.1 m: beyond max_range; 4 px 5.3 m
    expect = np.where(keep, z_expect, 0.0)
    got = stereo.disparity_to_depth(disp16, CFG)[0]
    np.testing.assert_allclose(got, expect, rtol=1e-6)
    assert got.dtype == np.float32 and (got[:3] == 0).all() and got[3] == 0 and got[4] > 0
    near = stereo.disparity_to_depth(disp16, dataclasses.replace(CFG, max_range=3.0))[0]
    np.testing.assert_array_equal(near > 0, keep & (z_expect <= 3.0))


def test_statistics_on_a_known_error_field():
    truth = np.full((1, 20, 30), 4.0)
    truth[0, 5:10, 5:15] = 1.2  # a near box: its outline is the only depth step
    truth[0, :, 25:] = 0.0  # sky: a step too
    stereo_ = truth * 1.01  # +1 % everywhere
    stereo_[0, 0, :10] = 0.0  # 10 dropouts, all at 4 m
    st = stereo_check.statistics(stereo_, truth)
    n_true = 20 * 25
    assert st["all"]["fill_rate"] == pytest.approx((n_true - 10) / n_true)
    assert st["all"]["rms_rel"] == pytest.approx(0.01, rel=1e-9)
    assert st["all"]["bias_rel"] == pytest.approx(0.01, rel=1e-9)
    assert st["at_4m"]["true_px"] == n_true - 50 and st["at_4m"]["fill_rate"] == pytest.approx(1 - 10 / 450)
    bins = {r["lo_m"]: r["true_px"] for r in st["by_distance"]}
    assert bins[1.0] == 50 and bins[4.0] == 450 and sum(bins.values()) == n_true
    edges = stereo_check.edge_mask(truth, dilate=0)[0]
    np.testing.assert_array_equal(edges, _edges_reference(truth[0]))
    assert edges[4, 5] and edges[5, 5] and not edges[7, 8] and edges[0, 24] and not edges[0, 20]
    assert st["spurious_frac"] == 0.0


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"baseline_m": 0.0}, "baseline_m"),
        ({"num_disparities": 40}, "num_disparities"),
        ({"block_size": 4}, "block_size"),
        ({"refine_window": 8}, "refine_window"),
        ({"tiles": (1, 7)}, "tiles"),
        ({"ir_range": 3.0}, "ir_range"),
        ({"dot_fill": 1.5}, "dot_fill"),
        ({"read_noise": -0.1}, "read_noise"),
        ({"supersample": 0}, "supersample"),
        ({"threads": -1}, "threads"),
    ],
)
def test_config_errors_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=f"StereoConfig.{field}="):
        stereo.StereoConfig(**kwargs)


@pytest.mark.slow
def test_cli_writes_json(tmp_path):
    out = tmp_path / "stereo.json"
    cfg = stereo_check.RunConfig(frames=2, batch=2, out=str(out), figure=str(tmp_path / "s.png"))
    result = stereo_check.main(cfg)
    saved = json.loads(out.read_text())
    assert saved["frames"] == 2 and saved["device"] == "CPU" and saved["scene_set"] == "train"
    assert 0 < saved["statistics"]["all"]["fill_rate"] <= 1
    assert result["timing"]["match_s_per_frame"] > 0
    nm = saved["noise_model"]  # the realistic profile's noise model fitted to these frames
    assert set(nm) == {"fitted", "search", "stereo_vs_fitted", "stereo_vs_default"}
    assert nm["fitted"]["edge_dropout"] in stereo_check.sensing_fit.DROPOUTS
    fill_stereo, fill_model = nm["stereo_vs_fitted"]["fill_elsewhere"]
    assert fill_model == pytest.approx(fill_stereo, abs=0.03)
