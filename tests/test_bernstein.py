"""fpjax.bernstein against scipy.interpolate.BPoly (float64) and closed-form kinematics."""

from math import comb

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import BPoly

from fpjax import bernstein as bz
from fpjax.base import model_spec as ms

T = bz.HORIZON_S


@pytest.fixture(autouse=True)
def x64():
    with jax.enable_x64(True):
        yield


def _random_ctrl(rng, batch=()):
    return rng.normal(size=batch + (8, 3)) * 2.0


@pytest.mark.parametrize("order", [0, 1, 2, 3])
def test_matches_scipy_bpoly_all_derivatives(order):
    rng = np.random.default_rng(order)
    ctrl = _random_ctrl(rng)
    t = np.concatenate([[0.0, T], rng.uniform(0, T, size=50)])
    poly = BPoly(ctrl[:, None, :], [0.0, T])
    ref = poly.derivative(order)(t) if order else poly(t)
    got = np.asarray(bz.derivative(ctrl, t, order))
    np.testing.assert_allclose(got, ref, atol=1e-10, rtol=1e-10)
    named = [bz.position, bz.velocity, bz.acceleration, bz.jerk][order]
    np.testing.assert_allclose(np.asarray(named(ctrl, t)), ref, atol=1e-10, rtol=1e-10)


def test_basis_partition_of_unity_and_endpoints():
    u = np.linspace(0, 1, 33)
    B = np.asarray(bz.basis(u))
    np.testing.assert_allclose(B.sum(-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(B[0], np.eye(8)[0])
    np.testing.assert_allclose(B[-1], np.eye(8)[-1])


def test_initial_constraints_hold_at_t0():
    rng = np.random.default_rng(1)
    p0, v0, a0 = rng.normal(size=(3, 3))
    free = rng.normal(size=(5, 3))
    ctrl = bz.full_points(p0, v0, a0, free)
    np.testing.assert_allclose(bz.position(ctrl, 0.0), p0, atol=1e-12)
    np.testing.assert_allclose(bz.velocity(ctrl, 0.0), v0, atol=1e-12)
    np.testing.assert_allclose(bz.acceleration(ctrl, 0.0), a0, atol=1e-11)
    # The paper's recursion, written out independently.
    b0 = p0
    b1 = p0 + T / 7 * v0
    b2 = 2 * b1 - b0 + T**2 / 42 * a0
    np.testing.assert_allclose(np.asarray(ctrl[:3]), np.stack([b0, b1, b2]), atol=1e-14)
    np.testing.assert_allclose(np.asarray(ctrl[3:]), free)


def test_reference_curve_starts_with_the_state_and_holds_velocity():
    rng = np.random.default_rng(2)
    p0, v0, a0 = rng.normal(size=(3, 3))
    c = np.asarray(bz.reference_points(p0, v0, a0))
    np.testing.assert_allclose(c[:3], np.asarray(bz.constrained_points(p0, v0, a0)), atol=1e-14)
    # Against scipy: p, v, a at t = 0 are the state; at t = T velocity v0 and zero acceleration.
    poly = BPoly(c[:, None, :], [0.0, T])
    np.testing.assert_allclose(poly(0.0), p0, atol=1e-12)
    np.testing.assert_allclose(poly.derivative(1)(0.0), v0, atol=1e-12)
    np.testing.assert_allclose(poly.derivative(2)(0.0), a0, atol=1e-10)
    np.testing.assert_allclose(poly.derivative(1)(T), v0, atol=1e-12)
    np.testing.assert_allclose(poly.derivative(2)(T), 0.0, atol=1e-10)
    # Closed form of the points from b2 on: the constant-velocity line shifted by T^2/42 a0.
    k = np.arange(2, 8)[:, None]
    np.testing.assert_allclose(c[2:], p0 + k / 7 * T * v0 + T**2 / 42 * a0, atol=1e-12)


def test_c2_continuity_across_replans():
    """A new plan started from the old plan's state at t1 joins it with equal p, v, a."""
    rng = np.random.default_rng(3)
    old = _random_ctrl(rng)
    t1 = 0.1
    p, v, a = (np.asarray(f(old, t1)) for f in (bz.position, bz.velocity, bz.acceleration))
    new = bz.full_points(p, v, a, rng.normal(size=(5, 3)))
    for f in (bz.position, bz.velocity, bz.acceleration):
        np.testing.assert_allclose(np.asarray(f(new, 0.0)), np.asarray(f(old, t1)), atol=1e-11)
    # Inside one curve the three derivatives are continuous: compare with BPoly's own.
    eps = 1e-7
    for order in range(3):
        left = np.asarray(bz.derivative(old, 0.8 - eps, order))
        right = np.asarray(bz.derivative(old, 0.8 + eps, order))
        np.testing.assert_allclose(left, right, atol=1e-4)


def test_normalize_round_trip_and_zero_means_reference():
    rng = np.random.default_rng(4)
    B = (6,)
    p0, v0, a0 = rng.normal(size=(3,) + B + (3,))
    speed = rng.uniform(0.0, 8.0, size=B)
    free = rng.normal(size=B + (5, 3)) * 3
    z = bz.normalize(free, p0, v0, a0, speed)
    np.testing.assert_allclose(np.asarray(bz.denormalize(z, p0, v0, a0, speed)), free, atol=1e-12)
    ctrl = bz.full_points(p0, v0, a0, bz.denormalize(np.zeros(B + (5, 3)), p0, v0, a0, speed))
    # z = 0: the curve ends at the current velocity with zero acceleration (no runaway).
    np.testing.assert_allclose(np.asarray(bz.velocity(ctrl, T)), v0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(bz.acceleration(ctrl, T)), 0.0, atol=1e-10)
    L = np.maximum(speed, 1.0) * T
    k = np.arange(3, 8)[:, None]
    ref = p0[:, None] + k / 7 * T * v0[:, None] + T**2 / 42 * a0[:, None]
    np.testing.assert_allclose(np.asarray(z), (free - ref) / L[:, None, None], atol=1e-12)


def test_transform_points_maps_the_curve():
    rng = np.random.default_rng(5)
    ctrl = _random_ctrl(rng)
    yaw = 0.7
    origin = rng.normal(size=3)
    ego = bz.to_ego_frame(ctrl, origin, yaw)
    t = np.linspace(0, T, 11)
    c, s = np.cos(yaw), np.sin(yaw)
    R_bw = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
    ref = (np.asarray(bz.position(ctrl, t)) - origin) @ R_bw.T
    np.testing.assert_allclose(np.asarray(bz.position(ego, t)), ref, atol=1e-12)
    np.testing.assert_allclose(
        np.asarray(bz.velocity(ego, t)), np.asarray(bz.velocity(ctrl, t)) @ R_bw.T, atol=1e-11
    )


def test_fit_recovers_exact_curve_and_is_least_squares():
    rng = np.random.default_rng(6)
    p0, v0, a0 = rng.normal(size=(3, 3))
    free = rng.normal(size=(5, 3))
    ctrl = bz.full_points(p0, v0, a0, free)
    t = np.linspace(0.05, T, 20)
    path = np.asarray(bz.position(ctrl, t))
    np.testing.assert_allclose(np.asarray(bz.fit_free_points(t, path, p0, v0, a0)), free, atol=1e-9)
    # Noisy path: the residual is orthogonal to every free basis column (normal equations).
    noisy = path + rng.normal(size=path.shape) * 0.1
    fit = bz.fit_free_points(t, noisy, p0, v0, a0)
    resid = noisy - np.asarray(bz.position(bz.full_points(p0, v0, a0, fit), t))
    u = t / T
    A = np.stack([comb(7, k) * u**k * (1 - u) ** (7 - k) for k in range(3, 8)], -1)
    np.testing.assert_allclose(A.T @ resid, 0.0, atol=1e-9)


def test_jit_vmap_shapes_and_batching():
    rng = np.random.default_rng(7)
    ctrl = _random_ctrl(rng, (4, 2))
    t = np.linspace(0, T, 5)
    out = jax.jit(bz.jerk)(ctrl, t)
    assert out.shape == (4, 2, 5, 3)
    per = jax.vmap(jax.vmap(lambda c: bz.jerk(c, t)))(ctrl)
    np.testing.assert_allclose(np.asarray(out), np.asarray(per), atol=1e-12)
    assert bz.position(ctrl, 0.3).shape == (4, 2, 3)
    p0, v0, a0 = rng.normal(size=(3, 4, 3))
    t_fit = np.linspace(0.1, T, 6)
    free = jax.vmap(lambda p, v, a: bz.fit_free_points(t_fit, np.zeros((6, 3)), p, v, a))(p0, v0, a0)
    assert free.shape == (4, 5, 3)
    f = jax.jit(bz.normalize)(rng.normal(size=(4, 5, 3)), p0, v0, a0, np.ones(4))
    assert f.shape == (4, 5, 3)


def test_float32_default_dtype_stays_float32():
    with jax.enable_x64(False):
        ctrl = jnp.ones((8, 3), jnp.float32)
        assert bz.position(ctrl, jnp.linspace(0, T, 3)).dtype == jnp.float32


def test_bad_order_raises():
    with pytest.raises(ValueError, match="order"):
        bz.derivative(np.zeros((8, 3)), 0.1, 8)


def test_action_scale_divides_the_offsets_and_gives_expert_like_offsets_unit_scale():
    """z = (b - c) / (s L) exactly, and the default s makes an expert-sized dodge about unit scale."""
    rng = np.random.default_rng(5)
    p0, v0, a0 = rng.normal(size=(3, 4, 3))
    speed = rng.uniform(3.0, 8.0, size=4)
    free = rng.normal(size=(4, 5, 3))
    s = ms.ACTION_SCALE
    z1, zs = bz.normalize(free, p0, v0, a0, speed), bz.normalize(free, p0, v0, a0, speed, scale=s)
    np.testing.assert_allclose(np.asarray(zs), np.asarray(z1) / s, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(bz.denormalize(zs, p0, v0, a0, speed, scale=s)), free, atol=1e-12)
    # A 2 m sideways end offset at 5 m/s (8 m over the horizon): z = 0.25 / s, of order one.
    ref = np.asarray(bz.reference_points(np.zeros(3), [5.0, 0, 0], np.zeros(3)))[3:]
    dodge = ref + np.outer(np.arange(1, 6) / 5, [0.0, 2.0, 0.0])
    z = np.asarray(bz.normalize(dodge, np.zeros(3), [5.0, 0, 0], np.zeros(3), 5.0, scale=s))
    assert 1.0 < z[-1, 1] < 2.5 and np.all(np.abs(z[:, [0, 2]]) < 1e-12)


def test_per_element_action_scale_divides_each_element_by_its_own_scale():
    """ModelConfig.action_scale_5x3: z_kj = (b_kj - c_kj) / (s s_kj L), element by element, inverted
    exactly by denormalize; empty keeps the one scale; a wrong count or a non-positive entry is refused."""
    rng = np.random.default_rng(6)
    p0, v0, a0 = rng.normal(size=(3, 4, 3))
    speed = rng.uniform(0.5, 8.0, size=4)  # below 1 m/s too: L uses max(speed, 1)
    free = rng.normal(size=(4, 5, 3))
    per = tuple(x for row in ms.ACTION_SCALE_5x3 for x in row)
    cfg = ms.ModelConfig(action_scale=2.0, action_scale_5x3=per)
    s = cfg.action_scales()
    assert s.shape == (5, 3) and s.dtype == np.float32
    np.testing.assert_allclose(s, 2.0 * np.array(ms.ACTION_SCALE_5x3), rtol=1e-6)
    z = np.asarray(bz.normalize(free, p0, v0, a0, speed, scale=s))
    ref = np.asarray(bz.reference_points(p0, v0, a0))[:, 3:]
    L = np.maximum(speed, 1.0)[:, None, None] * bz.HORIZON_S
    np.testing.assert_allclose(z, (free - ref) / (L * s[None].astype(np.float64)), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(bz.denormalize(z, p0, v0, a0, speed, scale=s)), free, atol=1e-5)
    one = ms.ModelConfig(action_scale=0.15).action_scales()
    assert one.shape == (1, 1) and one[0, 0] == np.float32(0.15)
    with pytest.raises(ValueError, match="action_scale_5x3"):
        ms.ModelConfig(action_scale_5x3=per[:14])
    with pytest.raises(ValueError, match="action_scale_5x3"):
        ms.ModelConfig(action_scale_5x3=(0.0,) + per[1:])
