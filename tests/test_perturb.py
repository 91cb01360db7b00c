"""envs.perturb: burst schedule, ramped offsets, clean windows; the generator's recovery data."""

import dataclasses

import jax
import numpy as np
import pytest

from envs import generate, perturb
from fpjax import bernstein as bz
from fpjax.base.geometry import PG
from fpjax.mesh import data_mesh

PCFG = perturb.PerturbConfig(fraction=1.0, period_steps=10, burst_steps=3, sigma_lateral_m=1.0, sigma_z_m=0.5)


def test_apply_keeps_fixed_points_and_ramps_the_free_ones():
    rng = np.random.default_rng(0)
    ctrl = rng.normal(size=(3, 8, 3)).astype(np.float32)
    off = rng.normal(size=(3, 3)).astype(np.float32)
    got = np.asarray(perturb.apply(ctrl, off, np.array([True, False, True])))
    want = ctrl.astype(np.float64).copy()
    for b in (0, 2):
        for i in range(bz.NUM_FIXED, 8):
            want[b, i] += (i - bz.NUM_FIXED + 1) / bz.NUM_FREE * off[b]
    np.testing.assert_allclose(got, want, atol=1e-6)
    # p0, v0, a0 of the plan (its first three derivatives at t = 0) are untouched.
    t0 = np.zeros(1, np.float32)
    for f in (bz.position, bz.velocity, bz.acceleration):
        np.testing.assert_allclose(f(got[0], t0, bz.HORIZON_S), f(ctrl[0], t0, bz.HORIZON_S), atol=1e-5)


def test_bursts_follow_the_period_and_hold_one_offset():
    sched = perturb.schedule(jax.random.PRNGKey(3), 6, PCFG)
    steps = np.arange(40)
    act = np.stack([np.asarray(perturb.active_B(sched, s, PCFG)) for s in steps])  # (S, B)
    off = np.stack([np.asarray(perturb.offsets_Bx3(sched, s, PCFG)) for s in steps])
    assert act.sum(0).tolist() == [12] * 6  # 3 of every 10 steps
    phase = np.asarray(sched.phase_B)
    for b in range(6):
        on = np.flatnonzero(act[:, b])
        np.testing.assert_array_equal(on, steps[(steps + phase[b]) % 10 < 3])
        assert np.all(off[:, b, 0] == 0)  # no push forward or back
        cyc = (steps + phase[b]) // 10
        for c in np.unique(cyc):
            burst = off[cyc == c, b]
            np.testing.assert_array_equal(burst, np.broadcast_to(burst[0], burst.shape))
        assert len({tuple(off[cyc == c, b][0]) for c in np.unique(cyc)}) == len(np.unique(cyc))
    none = perturb.schedule(jax.random.PRNGKey(3), 6, dataclasses.replace(PCFG, fraction=0.0))
    assert not np.asarray(perturb.active_B(none, 1, PCFG)).any()


def test_clean_windows_match_a_loop():
    rng = np.random.default_rng(1)
    pert = rng.random((40, 5)) < 0.08
    rows = np.arange(0, 40 - 16, 2)
    got = perturb.clean_windows(pert, rows, 16)
    want = np.array([[not pert[r : r + 17, b].any() for b in range(5)] for r in rows])
    np.testing.assert_array_equal(got, want)


def test_bad_config_names_the_field():
    with pytest.raises(ValueError, match="burst_steps"):
        perturb.PerturbConfig(period_steps=5, burst_steps=5)
    with pytest.raises(ValueError, match="fraction"):
        perturb.PerturbConfig(fraction=1.5)


def _fly(pcfg):
    cfg = dataclasses.replace(
        generate.GenerateConfig(), worlds=6, segments=1, segment_steps=60, chunk_steps=30, sample_every=1,
        perturb=pcfg,
    )  # fmt: skip
    fns, rows, bufs = {}, [], []

    def chunk_fn(n):
        return fns.setdefault(n, generate.make_chunk_fn(cfg.expert, n, None, cfg.perturb))

    def sink(buf, buf_start, pairs, id_base):
        bufs.append((buf, buf_start, pairs))
        generate.RowsSink(cfg, lambda r, *a: rows.append(r))(buf, buf_start, pairs, id_base)

    counts = generate.run_segment(cfg, 0, chunk_fn, data_mesh(), sink, lambda c: None)
    return cfg, counts, rows, bufs


def test_recovery_data_leave_the_nominal_altitude_and_keep_clean_windows():
    clean_cfg, clean_counts, clean_rows, _ = _fly(perturb.PerturbConfig())
    cfg, counts, rows, bufs = _fly(dataclasses.replace(PCFG, period_steps=30, burst_steps=8, sigma_z_m=1.0))
    assert clean_counts["perturbed_steps"] == 0 and counts["perturbed_steps"] > 0
    for buf, _, pairs in bufs:  # every kept sample's window is free of bursts
        for r, b in pairs:
            assert not buf["perturbed"][r : r + cfg.window + 1, b].any()
    dz = lambda rs: np.abs(np.concatenate([r["state_goal"] for r in rs])[:, PG][:, 2])  # noqa: E731
    # Goal and start are at one altitude: the clean expert stays near it, recovery samples start off it.
    assert dz(rows).mean() > 2.0 * dz(clean_rows).mean()
    assert np.percentile(dz(rows), 90) > 0.3
    assert counts["samples"] < clean_counts["samples"]  # windows with a burst step are dropped
