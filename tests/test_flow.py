"""Flow-matching convention, loss plumbing, the Euler sampler, and the bimodal toy of Fig. 4 (a)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fpjax import bernstein, flow, optim
from fpjax import model as M

T = 1.6
CFG = M.PRESETS["tiny"]


def test_interpolant_and_target_closed_form():
    rng = np.random.default_rng(0)
    z0, eps = rng.standard_normal((2, 3, 5, 3))
    sigma = np.array([0.0, 0.25, 1.0])
    got = flow.interpolate(z0, eps, sigma)
    for b, s in enumerate(sigma):
        np.testing.assert_allclose(got[b], (1 - s) * z0[b] + s * eps[b], rtol=1e-6)
    np.testing.assert_allclose(got[0], z0[0], rtol=1e-6)  # sigma = 0 is data
    np.testing.assert_allclose(got[2], eps[2], rtol=1e-6)  # sigma = 1 is noise
    # u is the sigma-derivative of the path.
    h = 1e-3
    fd = (flow.interpolate(z0, eps, sigma * 0 + 0.5 + h) - flow.interpolate(z0, eps, sigma * 0 + 0.5)) / h
    np.testing.assert_allclose(fd, flow.velocity_target(z0, eps), rtol=1e-3, atol=1e-3)


def test_shift_formula_and_sigma_distribution():
    s = np.linspace(0, 1, 11)
    np.testing.assert_allclose(flow.shift_sigma(s, 5.0), 5 * s / (1 + 4 * s))
    np.testing.assert_allclose(flow.shift_sigma(s, 1.0), s)
    assert flow.SHIFT == 5.0
    sig = np.asarray(flow.sample_sigma(jax.random.PRNGKey(0), (200_000,)))
    # E[5u / (1 + 4u)] = 5/4 (1 - ln 5 / 4); P(sigma > 1/2) = P(u > 1/6) = 5/6.
    assert sig.mean() == pytest.approx(1.25 * (1 - np.log(5) / 4), abs=3e-3)
    assert (sig > 0.5).mean() == pytest.approx(5 / 6, abs=3e-3)
    np.testing.assert_allclose(flow.sigma_grid(3), [1, 2 / 3, 1 / 3, 0])
    assert flow.sigma_grid(4, 5.0)[0] == 1.0 and flow.sigma_grid(4, 5.0)[-1] == 0.0


def conditioning(cfg, B, seed=0):
    rng = np.random.default_rng(seed)
    h, w = cfg.latent_hw
    state = np.zeros((B, 25), np.float32)
    state[:, 3:6] = rng.normal(0, 2, (B, 3))  # v0
    state[:, 6:9] = rng.normal(0, 1, (B, 3))  # a0
    state[:, 12] = 1.0
    state[:, 16] = 20.0
    return dict(
        cond_latent=jnp.asarray(rng.standard_normal((B, h, w, cfg.latent_channels)), jnp.float32),
        state_goal=jnp.asarray(state),
        speed_cmd=jnp.asarray(rng.uniform(2, 8, B), jnp.float32),
        prev_ctrl=jnp.zeros((B, 8, 3)),
        prev_valid=jnp.ones((B,), bool),
    )


def point_mass_apply(c_a, c_v, calls):
    """Exact velocity field of point-mass data z0 = c: v(z, sigma) = (z - c) / sigma."""

    def apply_fn(params, cfg, *, noisy_action, t_action, noisy_video, t_video, **kw):
        calls.append(dict(t_video=np.asarray(t_video), noisy_video=noisy_video, **kw))
        s = lambda t, z: jnp.reshape(t, (-1,) + (1,) * (z.ndim - 1))  # noqa: E731
        return (noisy_video - c_v) / s(t_video, noisy_video), (noisy_action - c_a) / s(t_action, noisy_action)

    return apply_fn


@pytest.mark.parametrize("steps", [1, 2, 3, 5])
def test_sampler_is_exact_on_straight_paths(steps):
    B = 4
    cond = conditioning(CFG, B)
    rng = np.random.default_rng(1)
    c_a = jnp.asarray(rng.standard_normal((B, 5, 3)), jnp.float32)
    c_v = jnp.asarray(rng.standard_normal((B, 2, 6, 10, 16)), jnp.float32)
    calls = []
    out = flow.sample(
        None, CFG, jax.random.PRNGKey(2), **cond, steps=steps, apply_fn=point_mass_apply(c_a, c_v, calls)
    )
    np.testing.assert_allclose(out["free_norm"], c_a, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out["future_latent"], c_v, rtol=1e-5, atol=1e-5)
    assert len(calls) == steps and all(c["mask_mode"] == "full" for c in calls)
    np.testing.assert_allclose([c["t_video"][0] for c in calls], flow.sigma_grid(steps)[:-1], rtol=1e-6)

    # Control points: the paper's eq. 4 for b0..b2, and b3..b7 = c_k + s L z (bernstein docstring).
    s = np.asarray(cond["state_goal"], np.float64)
    p0, v0, a0 = s[:, 0:3], s[:, 3:6], s[:, 6:9]
    b1 = p0 + T / 7 * v0
    np.testing.assert_allclose(out["ctrl"][:, 0], p0, atol=1e-6)
    np.testing.assert_allclose(out["ctrl"][:, 1], b1, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out["ctrl"][:, 2], 2 * b1 - p0 + T**2 / 42 * a0, rtol=1e-5, atol=1e-5)
    k = np.arange(3, 8)[None, :, None]
    c_k = p0[:, None] + k / 7 * T * v0[:, None] + T**2 / 42 * a0[:, None]  # velocity-holding reference
    L = np.maximum(np.asarray(cond["speed_cmd"], np.float64), 1.0)[:, None, None] * T
    sL = CFG.action_scale * L
    np.testing.assert_allclose(out["ctrl"][:, 3:], c_k + sL * np.asarray(c_a), rtol=1e-5, atol=1e-4)
    np.testing.assert_array_equal(out["free"], out["ctrl"][:, 3:])


def test_depth_frozen_sampler_holds_video_noise_at_sigma_one():
    B = 2
    cond = conditioning(CFG, B)
    c_a = jnp.ones((B, 5, 3))
    c_v = jnp.zeros((B, 2, 6, 10, 16))
    calls = []
    apply_fn = point_mass_apply(c_a, c_v, calls)
    out = flow.sample(None, CFG, jax.random.PRNGKey(3), **cond, steps=3, mode="frozen", apply_fn=apply_fn)
    np.testing.assert_allclose(out["free_norm"], c_a, rtol=1e-5)
    assert all((c["t_video"] == 1.0).all() for c in calls)
    for c in calls[1:]:
        np.testing.assert_array_equal(c["noisy_video"], calls[0]["noisy_video"])
    # One-step estimate eps - v at sigma 1 recovers the point mass.
    np.testing.assert_allclose(out["future_latent"], c_v, atol=1e-5)
    with pytest.raises(ValueError):
        flow.sample(None, CFG, jax.random.PRNGKey(3), **cond, mode="warm", apply_fn=apply_fn)


def test_video_first_sampler_imagines_the_future_then_plans_on_it_clean():
    B, steps = 2, 3
    cond = conditioning(CFG, B)
    rng = np.random.default_rng(4)
    c_a = jnp.asarray(rng.standard_normal((B, 5, 3)), jnp.float32)
    c_v = jnp.asarray(rng.standard_normal((B, 2, 6, 10, 16)), jnp.float32)
    calls = []
    out = flow.sample(None, CFG, jax.random.PRNGKey(5), **cond, steps=steps, mode="video_first",
                      apply_fn=point_mass_apply(c_a, c_v, calls))  # fmt: skip
    np.testing.assert_allclose(out["free_norm"], c_a, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out["future_latent"], c_v, rtol=1e-5, atol=1e-5)
    grid = flow.sigma_grid(steps)[:-1]
    assert len(calls) == 2 * steps
    np.testing.assert_allclose([c["t_video"][0] for c in calls], list(grid) + [0.0] * steps, rtol=1e-6)
    # The action phase sees the finished future: the same clean latent in every evaluation.
    for c in calls[steps:]:
        np.testing.assert_allclose(c["noisy_video"], c_v, rtol=1e-5, atol=1e-5)


def batch_for(cfg, B, seed=0):
    rng = np.random.default_rng(seed)
    b = conditioning(cfg, B, seed)
    b["label_free"] = jnp.asarray(rng.normal(0, 3, (B, 5, 3)), jnp.float32)
    b["future_latent"] = jnp.asarray(rng.standard_normal((B, 2, 6, 10, 16)), jnp.float32)
    return b


def label_latent(batch):
    """The batch's expert free points in the normalized action latent (the flow's z0^A)."""
    s = batch["state_goal"]
    return bernstein.normalize(
        batch["label_free"], s[:, 0:3], s[:, 3:6], s[:, 6:9], batch["speed_cmd"], T, CFG.action_scale
    )


def zero_prediction():
    """An apply_fn predicting zero velocity that records its inputs in the returned dict."""
    seen = {}

    def capture(params, cfg, **kw):
        seen.update(kw)
        return jnp.zeros_like(kw["noisy_video"]), jnp.zeros_like(kw["noisy_action"])

    return seen, capture


def test_loss_matches_convention_through_captured_inputs():
    B = 4000
    batch = batch_for(CFG, B)
    batch["prev_valid"] = jnp.asarray(np.arange(B) % 2 == 0)
    z0_a = label_latent(batch)
    seen, capture = zero_prediction()

    total, m = flow.loss(None, CFG, jax.random.PRNGKey(4), batch, lam=0.5, apply_fn=capture)
    ta, tv = np.asarray(seen["t_action"]), np.asarray(seen["t_video"])
    assert abs(np.corrcoef(ta, tv)[0, 1]) < 0.05  # independent noise levels
    assert ta.mean() == pytest.approx(0.747, abs=0.015) and tv.mean() == pytest.approx(0.747, abs=0.015)
    # Zero prediction: the loss is the mean square of u = (z_sigma - z0) / sigma.
    u_a = (np.asarray(seen["noisy_action"]) - np.asarray(z0_a)) / ta[:, None, None]
    u_v = (np.asarray(seen["noisy_video"]) - np.asarray(batch["future_latent"])) / tv[
        :, None, None, None, None
    ]
    assert float(m["loss_action"]) == pytest.approx(np.mean(u_a**2), rel=2e-3)
    assert float(m["loss_video"]) == pytest.approx(np.mean(u_v**2), rel=2e-3)
    assert float(total) == pytest.approx(float(m["loss_action"]) + 0.5 * float(m["loss_video"]), rel=1e-6)
    # eps = u + z0 is standard normal.
    assert np.std(u_a + np.asarray(z0_a)) == pytest.approx(1.0, abs=0.02)
    use = np.asarray(seen["prev_use"])
    assert not use[1::2].any()  # never for samples without a previous plan
    assert use[0::2].mean() == pytest.approx(0.8, abs=0.03)  # dropped with p = 0.2

    # Phase 1: no action labels, the action is pure noise at t_a = 1, video loss only.
    del batch["label_free"]
    total, m = flow.loss(
        None, CFG, jax.random.PRNGKey(5), batch, action_loss=False, mask_mode="phase1", apply_fn=capture
    )
    assert seen["mask_mode"] == "phase1" and (np.asarray(seen["t_action"]) == 1.0).all()
    assert np.std(np.asarray(seen["noisy_action"])) == pytest.approx(1.0, abs=0.02)
    assert "loss_action" not in m and float(total) == pytest.approx(float(m["loss_video"]))


def test_speed_power_weighs_each_samples_action_error_by_its_speed():
    B = 64
    batch = batch_for(CFG, B)
    batch["speed_cmd"] = jnp.asarray(np.linspace(0.5, 8.0, B), jnp.float32)
    z0_a = label_latent(batch)
    seen, capture = zero_prediction()

    key = jax.random.PRNGKey(6)
    total, m = flow.loss(None, CFG, key, batch, lam=0.0, action_speed_power=2.0, apply_fn=capture)
    ta = np.asarray(seen["t_action"], np.float64)
    u = (np.asarray(seen["noisy_action"], np.float64) - np.asarray(z0_a, np.float64)) / ta[:, None, None]
    err_B = np.mean(u**2, axis=(1, 2))
    w = (np.maximum(np.linspace(0.5, 8.0, B), 1.0) / 5.5) ** 2  # speeds under 1 m/s count as 1
    assert float(total) == pytest.approx(np.mean(w * err_B), rel=2e-3)
    assert float(m["loss_action"]) == pytest.approx(np.mean(err_B), rel=2e-3)  # the metric: unweighted
    total0, _ = flow.loss(None, CFG, key, batch, lam=0.0, apply_fn=capture)
    assert float(total0) == pytest.approx(np.mean(err_B), rel=2e-3)  # power 0: the plain mean


def test_loss_gradients_through_the_real_model_are_finite():
    params = M.init(jax.random.PRNGKey(6), CFG)
    batch = batch_for(CFG, 2)
    fn = jax.jit(jax.value_and_grad(lambda p: flow.loss(p, CFG, jax.random.PRNGKey(7), batch)[0]))
    value, grads = fn(params)
    assert np.isfinite(float(value)) and float(value) > 0.1
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads))
    assert float(jnp.abs(grads["action_out"]["linear"]["weight"]).max()) > 0  # zero heads learn first


# ---------------------------------------------------------------- Fig. 4 (a): two ways round an obstacle
TOY = dataclasses.replace(CFG, video=False, latent_hw=(2, 2), latent_channels=4)
PROFILE = jnp.array([0.2, 0.5, 0.8, 0.9, 1.0])  # lateral offset of b3..b7, normalized


def toy_batch(key, B):
    """Fixed scene; the expert passes left (+y) or right (-y) with equal probability."""
    ks, kn = jax.random.split(key)
    side = jnp.where(jax.random.bernoulli(ks, 0.5, (B,)), 1.0, -1.0)
    z = jnp.zeros((B, 5, 3)).at[:, :, 1].set(side[:, None] * PROFILE)
    z = z + 0.03 * jax.random.normal(kn, z.shape)
    state = jnp.zeros((B, 25)).at[:, 3].set(4.0).at[:, 12].set(1.0).at[:, 16].set(20.0)
    speed = jnp.full((B,), 4.0)
    return dict(
        cond_latent=jnp.ones((B, 2, 2, 4)),
        state_goal=state,
        speed_cmd=speed,
        prev_ctrl=jnp.zeros((B, 8, 3)),
        prev_valid=jnp.zeros((B,), bool),
        label_free=bernstein.denormalize(
            z, state[:, :3], state[:, 3:6], state[:, 6:9], speed, T, TOY.action_scale
        ),
    ), z


def train(loss_fn, steps=400, B=128):
    ocfg = optim.OptimConfig(lr=3e-3, warmup_steps=20, weight_decay=0.0)
    params = M.init(jax.random.PRNGKey(0), TOY)
    state = optim.init(params, ocfg)

    @jax.jit
    def step(params, state, key):
        kb, kl = jax.random.split(key)
        batch, z = toy_batch(kb, B)
        g = jax.grad(lambda p: loss_fn(p, kl, batch, z))(params)
        return optim.update(g, state, params, ocfg, steps)[:2]

    for i in range(steps):
        params, state = step(params, state, jax.random.PRNGKey(i))
    return params


@pytest.mark.parametrize("mode", ["full", "frozen", "video_first"])
def test_folded_modulations_give_the_same_plan(mode):
    """fold_schedule's precomputed AdaLN outputs (batch 1) reproduce the sampler at batch 3."""
    params = M.init(jax.random.PRNGKey(0), CFG)
    # Random weights everywhere: AdaLN-Zero starts at zero, where any modulation would look right.
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.PRNGKey(1), len(leaves))
    noisy = [x + 0.1 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys, strict=True)]
    params = tree.unflatten(noisy)
    B, (h, w) = 3, CFG.latent_hw
    k = jax.random.split(jax.random.PRNGKey(2), 4)
    cond = dict(
        cond_latent=jax.random.normal(k[0], (B, h, w, CFG.latent_channels)),
        state_goal=jax.random.normal(k[1], (B, 25)).at[:, :3].set(0.0),
        speed_cmd=jnp.array([3.0, 5.0, 8.0]),
        prev_ctrl=jax.random.normal(k[2], (B, 8, 3)),
        prev_valid=jnp.array([True, False, True]),
    )
    plain = flow.sample(params, CFG, k[3], **cond, steps=3, mode=mode)
    folded = flow.fold_schedule(params, CFG, 3, mode)
    # Packed: jit takes one stacked array per leaf shape, not one argument per modulation.
    shapes = {x.shape for x in jax.tree.leaves(folded.unpack())}
    assert len(jax.tree.leaves(folded)) == len(shapes) < len(jax.tree.leaves(folded.unpack()))
    mods0 = folded.unpack()[0]["blocks"]["0"]["action"][2]  # a gate: nonzero with these weights
    assert mods0.shape == (1, CFG.d_action) and float(jnp.abs(mods0).max()) > 1e-3
    fast = jax.jit(lambda f: flow.sample(params, CFG, k[3], **cond, steps=3, mode=mode, folded=f))(folded)
    unpacked = flow.sample(params, CFG, k[3], **cond, steps=3, mode=mode, folded=folded.unpack())
    # The policy's weights: w1/w3 joined and every leaf packed, passed to jit as a few arguments.
    weights = flow.sampling_weights(params)
    assert set(weights.unpack()["blocks"]["1"]["video"]["mlp"]) == {"w13", "w2"}
    assert len(jax.tree.leaves(weights)) < len(jax.tree.leaves(params)) / 2
    sample_jit = jax.jit(lambda w, f: flow.sample(w, CFG, k[3], **cond, steps=3, mode=mode, folded=f))
    served = sample_jit(weights, folded)
    for key in ("free", "ctrl", "future_latent"):
        np.testing.assert_allclose(np.asarray(fast[key]), np.asarray(plain[key]), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(unpacked[key]), np.asarray(plain[key]), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(served[key]), np.asarray(plain[key]), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="folded"):
        flow.sample(params, CFG, k[3], **cond, steps=2, mode=mode, folded=folded)


@pytest.mark.slow
def test_flow_sampler_keeps_both_modes_where_regression_averages():
    flow_params = train(lambda p, k, batch, z: flow.loss(p, TOY, k, batch)[0])
    N = 512
    cond, _ = toy_batch(jax.random.PRNGKey(0), N)
    cond = {k: cond[k] for k in ("cond_latent", "state_goal", "speed_cmd", "prev_ctrl", "prev_valid")}
    out = jax.jit(lambda p, k: flow.sample(p, TOY, k, **cond))(flow_params, jax.random.PRNGKey(99))
    lateral = np.asarray(out["free_norm"][:, :, 1].mean(-1))  # mode value: +-0.68
    left, right = (lateral > 0.4).mean(), (lateral < -0.4).mean()
    assert left >= 0.3 and right >= 0.3, (left, right)

    reg_params = train(lambda p, k, batch, z: jnp.mean(jnp.square(regress(p, batch) - z)))
    lateral_reg = np.asarray(regress(reg_params, {k: v[:8] for k, v in cond.items()})[:, :, 1].mean(-1))
    assert np.abs(lateral_reg).max() < 0.15  # the mean of the two modes: through the obstacle


def regress(params, batch):
    """The same network as a deterministic regressor: fixed action input and time, no noise."""
    B = batch["state_goal"].shape[0]
    _, pred = M.apply(
        params,
        TOY,
        cond_latent=batch["cond_latent"],
        state_goal=batch["state_goal"],
        speed_cmd=batch["speed_cmd"],
        prev_ctrl=batch["prev_ctrl"],
        prev_use=batch["prev_valid"],
        noisy_video=None,
        t_video=None,
        noisy_action=jnp.zeros((B, 5, 3)),
        t_action=jnp.zeros((B,)),
    )
    return pred
