"""envs.expert: the candidate lattice, the jerk quadratic form, clearance and multimodality."""

import jax
import jax.numpy as jnp
import numpy as np
from scipy.integrate import quad
from scipy.interpolate import BPoly

from envs import expert, forest
from fpjax import bernstein as bz

CFG = expert.ExpertConfig()


def _world(trees):
    N = max(len(trees), 1) + 2
    arr = np.full((N, 3), forest.FAR, np.float32)
    arr[:, 2] = 0.0
    valid = np.zeros(N, bool)
    for i, t in enumerate(trees):
        arr[i] = t
        valid[i] = True
    far_box = jnp.full((1, 3), forest.FAR, jnp.float32)
    return forest.World(
        jnp.asarray(arr),
        jnp.asarray(valid),
        jnp.float32(8.0),
        far_box,
        jnp.zeros((1, 3)),
        jnp.zeros(1),
        jnp.zeros(1, bool),
        jnp.array([0.0, 0.0, 1.5]),
        jnp.array([40.0, 0.0, 1.5]),
    )


def test_jerk_gram_matches_scipy_quadrature():
    rng = np.random.default_rng(0)
    T = 1.6
    Q = expert._jerk_gram(T)
    for _ in range(3):
        b = rng.normal(size=(8, 3))
        jerk = BPoly(b[:, None, :], [0.0, T]).derivative(3)
        ref = quad(lambda t, jerk=jerk: float(np.sum(jerk(t) ** 2)), 0.0, T, limit=200)[0]
        np.testing.assert_allclose(np.einsum("ij,id,jd->", Q, b, b), ref, rtol=1e-8)


def test_min_jerk_points_are_stationary():
    """b3..b5 from the precomputed matrix zero the gradient of the jerk integral."""
    rng = np.random.default_rng(1)
    Q = expert._jerk_gram(1.6)
    fixed = rng.normal(size=(5, 3))
    free = expert._min_jerk_matrices(1.6).astype(np.float64) @ fixed
    b = np.concatenate([fixed[:3], free, fixed[3:]])
    grad = 2 * Q @ b
    np.testing.assert_allclose(grad[3:6], 0.0, atol=1e-3 * np.abs(2 * Q @ b).max())


def test_candidates_respect_the_state_and_fan_out():
    p0 = jnp.array([1.0, 2.0, 1.5])
    v0 = jnp.array([3.0, 0.5, 0.0])
    a0 = jnp.array([0.5, -1.0, 0.2])
    ctrl = expert.candidates(p0, v0, a0, jnp.array([40.0, 0.0, 1.5]), 5.0, CFG)
    assert ctrl.shape == (CFG.n_candidates, 8, 3)
    for f, ref in ((bz.position, p0), (bz.velocity, v0), (bz.acceleration, a0)):
        np.testing.assert_allclose(
            np.asarray(f(ctrl, 0.0)), np.broadcast_to(ref, (CFG.n_candidates, 3)), atol=1e-4
        )
    ends = np.asarray(ctrl[:, -1, 1])
    assert ends.min() < -3.0 and ends.max() > 3.0  # both sides of the goal bearing


def test_plan_clears_a_trunk_and_keeps_both_modes():
    world = _world([(6.0, 0.0, 0.3)])
    p0, v0, a0 = jnp.array([0.0, 0.0, 1.5]), jnp.array([5.0, 0.0, 0.0]), jnp.zeros(3)
    fn = jax.jit(
        jax.vmap(
            lambda k: expert.plan(world, p0, v0, a0, world.goal_x3, 5.0, jnp.zeros((8, 3)), False, k, CFG)
        )
    )
    ctrl, info = fn(jax.random.split(jax.random.key(0), 40))
    t = np.linspace(0, 1.6, 200)
    pos = np.asarray(bz.position(ctrl, t))
    clearance = np.hypot(pos[..., 0] - 6.0, pos[..., 1]).min(-1) - 0.3
    assert clearance.min() > CFG.drone_radius + 0.1
    assert np.all(np.asarray(info["feasible"]))
    side = np.sign(pos[np.arange(40), np.abs(pos[..., 0] - 6.0).argmin(-1), 1])
    assert 0.3 <= np.mean(side > 0) <= 0.7, side
    # Progress: every plan ends nearer the goal, within the speed limit.
    assert np.all(pos[:, -1, 0] > 3.0)
    speed = np.linalg.norm(np.asarray(bz.velocity(ctrl, t)), axis=-1)
    assert speed.max() < CFG.v_max_factor * 5.0 + 0.5


def test_previous_plan_holds_the_chosen_side():
    world = _world([(6.0, 0.0, 0.3)])
    p0, v0, a0 = jnp.array([0.0, 0.0, 1.5]), jnp.array([5.0, 0.0, 0.0]), jnp.zeros(3)
    first, _ = expert.plan(
        world, p0, v0, a0, world.goal_x3, 5.0, jnp.zeros((8, 3)), False, jax.random.key(3), CFG
    )
    side0 = np.sign(float(bz.position(first, 1.2)[1]))
    t = 0.1
    p1, v1, a1 = (f(first, t) for f in (bz.position, bz.velocity, bz.acceleration))
    fn = jax.jit(
        jax.vmap(lambda k: expert.plan(world, p1, v1, a1, world.goal_x3, 5.0, first, True, k, CFG)[0])
    )
    again = fn(jax.random.split(jax.random.key(9), 20))
    sides = np.sign(np.asarray(bz.position(again, 1.1)[:, 1]))
    assert np.all(sides == side0)
