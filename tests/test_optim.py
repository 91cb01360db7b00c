"""fpjax.optim against torch.optim.AdamW and an independent float64 numpy reference."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fpjax import optim

CFG = optim.OptimConfig(
    lr=1e-2,
    b1=0.9,
    b2=0.99,
    eps=1e-8,
    weight_decay=0.1,
    warmup_steps=5,
    final_lr_frac=0.2,
    clip_norm=2.0,
    ema_decay=0.9,
    ema_warmup=True,
)
N_STEPS = 20
TOTAL = 15  # the schedule's length: 20 steps cover warmup, cosine and the floor


def make_params(seed=0):
    rng = np.random.default_rng(seed)
    f = lambda *s: rng.standard_normal(s).astype(np.float32)  # noqa: E731
    return {
        "dense": {"w": f(4, 3), "b": f(3)},
        "blocks": [{"w": f(2, 3, 5), "gain": f(5)}, {"w": f(5, 2), "b": f(2)}],
        "scale": f(),
    }


def make_grads(params, n, seed=1):
    """Random gradients; every third step is scaled up so clipping is exercised both ways."""
    rng = np.random.default_rng(seed)
    leaves, treedef = jax.tree.flatten(params)
    out = []
    for i in range(n):
        scale = 3.0 if i % 3 == 0 else 0.2
        out.append(
            treedef.unflatten([(scale * rng.standard_normal(np.shape(p))).astype(np.float32) for p in leaves])
        )
    return out


# ---------------------------------------------------------------- numpy float64 reference
def ref_lr(step, c, total=TOTAL):
    """0-based step -> lr: linear warmup to c.lr over min(warmup_steps, ceil(warmup_frac * total))
    steps, cosine down to c.lr * final_lr_frac at `total`."""
    w = min(c.warmup_steps, math.ceil(c.warmup_frac * total))
    if step < w:
        return c.lr * (step + 1) / w
    t = min(1.0, (step - w) / max(1, total - w))
    return c.lr * (c.final_lr_frac + (1 - c.final_lr_frac) * (1 + math.cos(math.pi * t)) / 2)


def ref_run(params, grads_seq, c):
    """Plain-loop AdamW over a flat dict of float64 arrays; returns (params, ema, norms, lrs)."""
    flat = lambda tree: {  # noqa: E731
        jax.tree_util.keystr(k): np.asarray(v, np.float64)
        for k, v in jax.tree_util.tree_flatten_with_path(tree)[0]
    }
    p = flat(params)
    m = {k: np.zeros_like(v) for k, v in p.items()}
    v2 = {k: np.zeros_like(v) for k, v in p.items()}
    ema = {k: x.copy() for k, x in p.items()}
    norms, lrs = [], []
    for i, g_tree in enumerate(grads_seq):
        g = flat(g_tree)
        norm = math.sqrt(sum(float((x**2).sum()) for x in g.values()))
        coef = min(1.0, c.clip_norm / (norm + 1e-6))
        t = i + 1
        lr = ref_lr(i, c)
        for k in p:
            gk = g[k] * coef
            m[k] = c.b1 * m[k] + (1 - c.b1) * gk
            v2[k] = c.b2 * v2[k] + (1 - c.b2) * gk * gk
            mhat = m[k] / (1 - c.b1**t)
            vhat = v2[k] / (1 - c.b2**t)
            wd = c.weight_decay if p[k].ndim >= 2 else 0.0
            p[k] = p[k] - lr * wd * p[k] - lr * mhat / (np.sqrt(vhat) + c.eps)
        d = min(c.ema_decay, (1 + t) / (10 + t)) if c.ema_warmup else c.ema_decay
        for k in p:
            ema[k] = d * ema[k] + (1 - d) * p[k]
        norms.append(norm)
        lrs.append(lr)
    return p, ema, norms, lrs


def flat_np(tree):
    return {jax.tree_util.keystr(k): np.asarray(v) for k, v in jax.tree_util.tree_flatten_with_path(tree)[0]}


def run_jax(params, grads_seq, c, jit=True):
    step = jax.jit(optim.update, static_argnames="cfg") if jit else optim.update
    p = jax.tree.map(jnp.asarray, params)
    state = optim.init(p, c)
    metrics = []
    for g in grads_seq:
        p, state, m = step(g, state, p, cfg=c, total_steps=TOTAL)
        metrics.append(m)
    return p, state, metrics


# ---------------------------------------------------------------- tests
def test_matches_numpy_float64_reference():
    params = make_params()
    grads = make_grads(params, N_STEPS)
    p, state, metrics = run_jax(params, grads, CFG)
    rp, rema, rnorms, rlrs = ref_run(params, grads, CFG)
    got, got_ema = flat_np(p), flat_np(optim.ema_params(state))
    for k in rp:
        assert got[k].dtype == np.float32
        np.testing.assert_allclose(got[k], rp[k], rtol=1e-5, atol=1e-6, err_msg=k)
        np.testing.assert_allclose(got_ema[k], rema[k], rtol=1e-5, atol=1e-6, err_msg=k)
    np.testing.assert_allclose([float(m["grad_norm"]) for m in metrics], rnorms, rtol=1e-6)
    np.testing.assert_allclose([float(m["lr"]) for m in metrics], rlrs, rtol=1e-6)
    assert int(state.step) == N_STEPS
    # Clipping was active on some steps and not on others.
    assert min(rnorms) < CFG.clip_norm < max(rnorms)


def test_matches_torch_adamw():
    torch = pytest.importorskip("torch")
    params = make_params(3)
    grads = make_grads(params, N_STEPS, seed=4)
    p, _, _ = run_jax(params, grads, CFG)

    names = list(flat_np(params))
    tp = {k: torch.tensor(v, requires_grad=True) for k, v in flat_np(params).items()}
    groups = [
        {"params": [tp[k] for k in names if tp[k].ndim >= 2], "weight_decay": CFG.weight_decay},
        {"params": [tp[k] for k in names if tp[k].ndim < 2], "weight_decay": 0.0},
    ]
    opt = torch.optim.AdamW(groups, lr=CFG.lr, betas=(CFG.b1, CFG.b2), eps=CFG.eps)
    for i, g in enumerate(grads):
        for k, gk in flat_np(g).items():
            tp[k].grad = torch.tensor(gk)
        torch.nn.utils.clip_grad_norm_(list(tp.values()), CFG.clip_norm)
        for group in opt.param_groups:
            group["lr"] = ref_lr(i, CFG)
        opt.step()
    got = flat_np(p)
    for k in names:
        # 1e-6 relative and absolute: an ulp of a float32 near 3 is already 2.4e-7.
        np.testing.assert_allclose(got[k], tp[k].detach().numpy(), rtol=1e-6, atol=1e-6, err_msg=k)


def test_schedule_landmarks():
    c = optim.OptimConfig(lr=2.0, warmup_steps=10, final_lr_frac=0.25)
    lr = lambda s: float(optim.learning_rate(s, c, 110))  # noqa: E731
    assert lr(0) == pytest.approx(0.2)
    assert lr(9) == pytest.approx(2.0)
    assert lr(10) == pytest.approx(2.0)
    assert lr(60) == pytest.approx(0.25 * 2 + 0.75 * 2 * 0.5)  # halfway down the cosine
    assert lr(110) == pytest.approx(0.5)
    assert lr(10_000) == pytest.approx(0.5)
    steps = np.arange(0, 120)
    # The length may be traced (one compiled schedule for any run length).
    vals = np.asarray(jax.jit(lambda s, n: optim.learning_rate(s, c, n))(steps, 110))
    np.testing.assert_allclose(vals, [ref_lr(int(s), c, 110) for s in steps], rtol=1e-6)
    assert np.all(np.diff(vals[10:]) <= 1e-7)  # non-increasing after warmup
    no_warm = dataclasses.replace(c, warmup_steps=0)
    assert float(optim.learning_rate(0, no_warm, 110)) == pytest.approx(2.0)
    # A longer run stretches the same cosine: halfway is at step 110 of 210.
    assert float(optim.learning_rate(110, c, 210)) == pytest.approx(lr(60))


def test_warmup_frac_shortens_the_warmup_of_a_short_schedule():
    # A time cap that refits the schedule to 40 steps: a 30-step warmup would leave 10 steps of
    # cosine; capped at 10 % the warmup is 4 steps, the peak is reached, and the cosine ends at 40.
    c = optim.OptimConfig(lr=2.0, warmup_steps=30, final_lr_frac=0.25, warmup_frac=0.1)
    vals = np.asarray(jax.jit(lambda s, n: optim.learning_rate(s, c, n))(np.arange(50), 40))
    np.testing.assert_allclose(vals, [ref_lr(s, c, 40) for s in range(50)], rtol=1e-6)
    np.testing.assert_allclose(vals[:5], [0.5, 1.0, 1.5, 2.0, 2.0], rtol=1e-6)
    assert vals[22] == pytest.approx(0.5 + 1.5 * 0.5)  # halfway along steps 4..40
    assert vals[40] == pytest.approx(0.5)
    # A long schedule keeps the configured warmup (10 % of 1000 is more than 30).
    assert float(optim.learning_rate(29, c, 1000)) == pytest.approx(2.0)
    assert float(optim.learning_rate(14, c, 1000)) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="warmup_frac"):
        optim.OptimConfig(warmup_frac=0.0)


def test_decay_mask_is_ndim_based():
    mask = optim.decay_mask(make_params())
    assert mask == {
        "dense": {"w": True, "b": False},
        "blocks": [{"w": True, "gain": False}, {"w": True, "b": False}],
        "scale": False,
    }


def test_weight_decay_only_on_matrices():
    # Zero gradients: Adam's step is 0, so the only change is the decoupled decay.
    c = dataclasses.replace(CFG, warmup_steps=0, final_lr_frac=1.0)
    params = make_params()
    zeros = jax.tree.map(np.zeros_like, params)
    p, _, _ = run_jax(params, [zeros], c)
    got, ref = flat_np(p), flat_np(params)
    for k in ref:
        factor = 1 - c.lr * c.weight_decay if ref[k].ndim >= 2 else 1.0
        np.testing.assert_allclose(got[k], ref[k] * factor, rtol=1e-6, err_msg=k)


def test_clip_disabled_and_ema_without_warmup():
    c = dataclasses.replace(CFG, clip_norm=None, ema_warmup=False, ema_decay=0.5)
    ref_c = dataclasses.replace(c, clip_norm=float("inf"))
    params = make_params()
    grads = make_grads(params, 6)
    p, state, _ = run_jax(params, grads, c, jit=False)
    rp, rema, _, _ = ref_run(params, grads, ref_c)
    got, got_ema = flat_np(p), flat_np(state.ema)
    for k in rp:
        np.testing.assert_allclose(got[k], rp[k], rtol=1e-5, atol=1e-6, err_msg=k)
        np.testing.assert_allclose(got_ema[k], rema[k], rtol=1e-5, atol=1e-6, err_msg=k)


def test_nonfinite_gradient_is_skipped():
    params = make_params()
    grads = make_grads(params, 2)
    p1, s1, _ = run_jax(params, grads[:1], CFG)
    bad = jax.tree.map(lambda g: np.full_like(g, np.nan), grads[1])
    p2, s2, m = optim.update(bad, s1, p1, CFG, TOTAL)
    assert bool(m["skipped"]) and not np.isfinite(float(m["grad_norm"]))
    assert int(s2.step) == 1
    for a, b in zip(jax.tree.leaves((p1, s1)), jax.tree.leaves((p2, s2)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # A caller's own veto (the train loop's non-finite loss) skips a finite gradient the same way;
    # ok=True changes nothing against the plain update.
    p3, s3, m3 = optim.update(grads[1], s1, p1, CFG, TOTAL, ok=jnp.asarray(False))
    assert bool(m3["skipped"]) and np.isfinite(float(m3["grad_norm"])) and int(s3.step) == 1
    for a, b in zip(jax.tree.leaves((p1, s1)), jax.tree.leaves((p3, s3)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    p4, s4, _ = optim.update(grads[1], s1, p1, CFG, TOTAL, ok=jnp.asarray(True))
    p5, s5, _ = optim.update(grads[1], s1, p1, CFG, TOTAL)
    assert int(s4.step) == 2
    for a, b in zip(jax.tree.leaves((p4, s4)), jax.tree.leaves((p5, s5)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_finite_gradient_whose_square_overflows_is_clipped_not_skipped():
    params = make_params()
    grads = make_grads(params, 2)
    p1, s1, _ = run_jax(params, grads[:1], CFG)
    spike = jax.tree.map(lambda g: np.asarray(g, np.float32) * np.float32(3e19), grads[1])  # sum g^2 > 3.4e38
    want = math.sqrt(sum(float(np.sum(np.square(np.asarray(g, np.float64)))) for g in jax.tree.leaves(spike)))
    with np.errstate(over="ignore"):  # the overflow this test is about
        assert not np.isfinite(sum(np.sum(np.square(np.asarray(g))) for g in jax.tree.leaves(spike)))
    norm = float(jax.jit(optim.global_norm)(spike))
    assert math.isclose(norm, want, rel_tol=1e-5)
    p2, s2, m = optim.update(spike, s1, p1, CFG, TOTAL)
    assert (
        not bool(m["skipped"])
        and int(s2.step) == 2
        and math.isclose(float(m["grad_norm"]), want, rel_tol=1e-5)
    )
    # Clipped to clip_norm, the spike's update is the update of the same direction at that norm.
    unit = jax.tree.map(lambda g: np.asarray(g, np.float64) * (CFG.clip_norm / want), spike)
    p3, s3, _ = optim.update(jax.tree.map(lambda g: g.astype(np.float32), unit), s1, p1, CFG, TOTAL)
    for a, b in zip(jax.tree.leaves((p2, s2)), jax.tree.leaves((p3, s3)), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-5, atol=1e-7)
    # One infinite entry is still a non-finite gradient, skipped.
    leaves, tree = jax.tree.flatten(spike)
    leaves[0] = np.asarray(leaves[0]).copy()
    leaves[0].flat[0] = np.inf
    _, s4, m4 = optim.update(jax.tree.unflatten(tree, leaves), s1, p1, CFG, TOTAL)
    assert bool(m4["skipped"]) and int(s4.step) == 1


def test_low_precision_params_keep_dtype():
    params = jax.tree.map(lambda x: jnp.asarray(x, jnp.bfloat16), make_params())
    grads = make_grads(make_params(), 3)
    p, state, _ = run_jax(params, grads, CFG)
    assert all(x.dtype == jnp.bfloat16 for x in jax.tree.leaves(p))
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(state.mu))
    assert jax.tree.structure(state.ema) == jax.tree.structure(params)


def test_config_validation_and_hashable():
    with pytest.raises(ValueError, match="b1"):
        optim.OptimConfig(b1=1.0)
    with pytest.raises(ValueError, match="warmup_steps"):
        optim.OptimConfig(warmup_steps=-1)
    # The schedule's length is the run's (train.loop's loop.steps), not a field of its own.
    assert "total_steps" not in {f.name for f in dataclasses.fields(optim.OptimConfig)}
    hash(CFG)  # static_argnames needs it
