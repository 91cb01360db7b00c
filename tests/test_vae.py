"""Causal convolutions against numpy loops, VAE shapes/causality/loss pieces, the distilled encoder."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fpjax import conv, distill, optim, vae

CFG = vae.PRESETS["tiny"]


def rand(seed, *shape):
    return np.random.default_rng(seed).standard_normal(shape).astype(np.float32)


def ref_causal_conv3d(x, w, b, stride):
    """Direct loops: output frame t reads input frames t*s - (kT-1) .. t*s, zeros before frame 0."""
    B, T, H, W, _ = x.shape
    O, _, kt, kh, kw = w.shape
    st, sh, sw = stride
    pad = np.pad(x.astype(np.float64), ((0, 0), (kt - 1, 0), (kh // 2,) * 2, (kw // 2,) * 2, (0, 0)))
    To, Ho, Wo = (T - 1) // st + 1, (H + 2 * (kh // 2) - kh) // sh + 1, (W + 2 * (kw // 2) - kw) // sw + 1
    out = np.zeros((B, To, Ho, Wo, O))
    for t in range(To):
        for i in range(Ho):
            for j in range(Wo):
                patch = pad[:, t * st : t * st + kt, i * sh : i * sh + kh, j * sw : j * sw + kw]
                out[:, t, i, j] = np.einsum("bdhwc,ocdhw->bo", patch, w) + b
    return out


def test_causal_conv3d_and_conv2d_match_loops():
    x = rand(0, 2, 5, 6, 8, 3)
    for kernel, stride in (((3, 3, 3), (1, 1, 1)), ((3, 3, 3), (2, 2, 2)), ((1, 3, 3), (1, 2, 2))):
        p = conv.conv_init(jax.random.PRNGKey(1), 3, 4, kernel)
        p["bias"] = jnp.asarray(rand(2, 4))
        want = ref_causal_conv3d(x, np.asarray(p["weight"], float), np.asarray(p["bias"]), stride)
        for impl in conv.CONV3D_IMPLS:
            got = conv.causal_conv3d(p, jnp.asarray(x), stride, impl=impl)
            np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4, err_msg=impl)
    with pytest.raises(ValueError, match="impl='cudnn'"):
        conv.causal_conv3d(p, jnp.asarray(x), impl="cudnn")
    # 2-D is the kT = 1 special case of the same loops.
    p2 = conv.conv_init(jax.random.PRNGKey(3), 3, 4, (3, 3))
    got = conv.conv2d(p2, jnp.asarray(x[:, 0]), stride=2)
    want = ref_causal_conv3d(x[:, :1], np.asarray(p2["weight"])[:, :, None], 0.0, (1, 2, 2))[:, 0]
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


def test_vae_conv3d_impls_agree_forward_and_gradient():
    # The impl is how, not what: the whole VAE's loss and every parameter's gradient agree.
    cfg = vae.VAEConfig(latent_channels=4, widths=(4, 8), temporal_down=(True, True))
    params = vae.init(jax.random.PRNGKey(0), cfg)
    depth = jnp.asarray(np.abs(rand(5, 2, 5, 32, 48)) * 3.0)
    out = {}
    for impl in conv.CONV3D_IMPLS:
        c = dataclasses.replace(cfg, conv3d=impl)
        out[impl] = jax.value_and_grad(lambda p, c=c: vae.loss(p, c, jax.random.PRNGKey(1), depth)[0])(params)
    (l0, g0), (l1, g1) = out["stacked"], out["native"]
    assert float(l0) == pytest.approx(float(l1), rel=1e-5)
    for a, b in zip(jax.tree.leaves(g0), jax.tree.leaves(g1), strict=True):
        np.testing.assert_allclose(a, b, rtol=2e-4, atol=2e-6 * float(jnp.max(jnp.abs(a))))
    with pytest.raises(ValueError, match="conv3d='cudnn'"):
        vae.VAEConfig(conv3d="cudnn")


def test_upsample_time_orders_frames():
    c = 2
    w = np.zeros((2 * c, c, 3, 1, 1), np.float32)
    w[:c, :, 2, 0, 0] = np.eye(c)  # tap 2 is the current frame of a causal kernel
    w[c:, :, 2, 0, 0] = 2 * np.eye(c)
    p = {"weight": jnp.asarray(w), "bias": jnp.zeros(2 * c)}
    x = rand(4, 1, 3, 2, 2, c)
    y = np.asarray(conv.upsample_time(p, jnp.asarray(x)))
    want = np.stack([x[:, 0], x[:, 1], 2 * x[:, 1], x[:, 2], 2 * x[:, 2]], axis=1)
    np.testing.assert_allclose(y, want, rtol=1e-6)


@pytest.fixture(scope="module")
def tiny_vae():
    params = vae.init(jax.random.PRNGKey(0), CFG)
    depth = np.abs(rand(5, 1, 9, 96, 160)) * 2.0
    depth[depth < 0.2] = 0.0  # some invalid pixels
    enc = jax.jit(lambda p, d: vae.encode(p, CFG, d))
    dec = jax.jit(lambda p, z: vae.decode(p, CFG, z))
    return params, jnp.asarray(depth), enc, dec


def test_vae_shapes(tiny_vae):
    params, depth, enc, dec = tiny_vae
    mean, logvar = enc(params, depth)
    assert mean.shape == logvar.shape == (1, 3, 6, 10, 16)
    assert dec(params, mean).shape == (1, 9, 96, 160)
    assert vae.latent_frames(CFG, 9) == 3 and vae.latent_frames(CFG, 1) == 1
    with pytest.raises(ValueError):
        vae.latent_frames(CFG, 8)


def test_vae_is_causal_and_frame_encoder_matches_latent_zero(tiny_vae):
    params, depth, enc, dec = tiny_vae
    mean, _ = enc(params, depth)
    # Changing frames 5..8 leaves latent frames 0, 1 untouched but not frame 2; frames 1..4 -> 0 only.
    for first, untouched in ((5, 2), (1, 1)):
        m2, _ = enc(params, depth.at[:, first:].add(1.5))
        np.testing.assert_array_equal(m2[:, :untouched], mean[:, :untouched])
        assert float(jnp.abs(m2[:, untouched:] - mean[:, untouched:]).max()) > 1e-4
    frame = vae.encode_frame(params, CFG, depth[:, 0])
    np.testing.assert_allclose(frame, mean[:, 0], rtol=1e-5, atol=1e-5)

    out = dec(params, mean)
    out2 = dec(params, mean.at[:, 2].add(1.0))  # latent 2 decodes to frames 5..8 only
    np.testing.assert_array_equal(out2[:, :5], out[:, :5])
    assert float(jnp.abs(out2[:, 5:] - out[:, 5:]).max()) > 1e-4


def test_l1_valid_and_kl_closed_forms():
    depth = np.array([[0.0, 1.0], [2.0, 0.0]], np.float32)
    pred = np.array([[9.0, 1.5], [1.0, -7.0]], np.float32)
    assert float(vae.l1_valid(pred, depth)) == pytest.approx((0.5 + 1.0) / 2)
    assert float(vae.l1_valid(pred, np.zeros_like(depth))) == 0.0  # nothing valid, no NaN

    mean, logvar = rand(6, 50), rand(7, 50)
    sd = np.exp(0.5 * logvar.astype(float))
    want = np.mean(np.log(1.0 / sd) + (sd**2 + mean.astype(float) ** 2) / 2.0 - 0.5)
    assert float(vae.kl_divergence(mean, logvar)) == pytest.approx(want, rel=1e-5)
    assert float(vae.kl_divergence(np.zeros(4), np.zeros(4))) == 0.0


def test_latent_standardization_round_trip():
    z = rand(10, 3, 2, 6, 10, 4) * np.array([1.0, 2.0, 0.5, 3.0], np.float32) + 5.0
    stats = vae.latent_stats(jnp.asarray(z))
    flat = z.reshape(-1, 4).astype(np.float64)
    np.testing.assert_allclose(stats["shift"], flat.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats["scale"], flat.std(0), rtol=1e-4)
    s = np.asarray(vae.standardize(jnp.asarray(z), stats)).reshape(-1, 4)
    np.testing.assert_allclose(s.mean(0), 0.0, atol=1e-4)
    np.testing.assert_allclose(s.std(0), 1.0, rtol=1e-4)
    np.testing.assert_allclose(vae.unstandardize(vae.standardize(z, stats), stats), z, rtol=1e-5)


def test_vae_loss_decreases_when_training():
    cfg = vae.VAEConfig(widths=(4, 4, 4, 4), latent_channels=4)
    params = vae.init(jax.random.PRNGKey(1), cfg)
    rng = np.random.default_rng(2)
    depth = np.full((2, 5, 32, 32), 2.0, np.float32) + rng.random((2, 5, 32, 32), np.float32)
    ocfg = optim.OptimConfig(lr=3e-3, warmup_steps=0, weight_decay=0.0, clip_norm=None)

    @jax.jit
    def step(params, state, key):
        loss, g = jax.value_and_grad(lambda p: vae.loss(p, cfg, key, depth)[0])(params)
        return *optim.update(g, state, params, ocfg, 40)[:2], loss

    state = optim.init(params, ocfg)
    losses = []
    for i in range(40):
        params, state, loss = step(params, state, jax.random.PRNGKey(i))
        losses.append(float(loss))
    assert losses[0] > 0.1 and losses[-1] < 0.5 * losses[0]


def test_distilled_encoder_shapes_and_regresses_teacher():
    cfg = distill.DistillConfig(widths=(4, 8, 8, 8), latent_channels=4)
    params = distill.init(jax.random.PRNGKey(4), cfg)
    depth = jnp.asarray(np.abs(rand(8, 4, 32, 48)) + 0.5)
    assert distill.apply(params, cfg, jnp.zeros((1, 96, 160))).shape == (1, 6, 10, 4)
    target = jnp.asarray(rand(9, 4, 2, 3, 4)) * 0.5 + jnp.tanh(depth[:, ::16, ::16, None])
    ocfg = optim.OptimConfig(lr=1e-2, warmup_steps=0, weight_decay=0.0, clip_norm=None)

    @jax.jit
    def step(params, state):
        loss, g = jax.value_and_grad(lambda p: distill.loss(p, cfg, depth, target)[0])(params)
        return *optim.update(g, state, params, ocfg, 80)[:2], loss

    state = optim.init(params, ocfg)
    losses = []
    for _ in range(80):
        params, state, loss = step(params, state)
        losses.append(float(loss))
    assert losses[-1] < 0.3 * losses[0]
    assert math.isfinite(losses[-1])


def test_edge_mask_and_edge_l1_match_a_numpy_reference():
    rng = np.random.default_rng(3)
    d = np.full((2, 12, 16), 5.0, np.float32)
    d[:, 3:9, 4:7] = 1.5  # a trunk: jumps of 3.5 m at its sides
    d[:, :, 12:] = 0.0  # beyond range (invalid)
    d += rng.normal(0, 0.05, d.shape).astype(np.float32) * (d > 0)  # texture below the jump threshold
    want = np.zeros(d.shape, bool)
    H, W = d.shape[1:]
    for b in range(2):
        for y in range(H):
            for x in range(W):
                for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
                    yy, xx = y + dy, x + dx
                    if 0 <= yy < H and 0 <= xx < W:
                        a, c = d[b, y, x], d[b, yy, xx]
                        if abs(a - c) >= vae.EDGE_JUMP_M or (a > 0) != (c > 0):
                            want[b, y, x] = d[b, y, x] > 0
    got = np.asarray(vae.edge_mask(jnp.asarray(d)))
    np.testing.assert_array_equal(got, want)
    assert want[:, 3:9, 3].all() and want[:, 3:9, 4].all() and not want[:, 5, 5].any()  # both sides
    assert want[:, :, 11].all() and not want[:, :, 12].any()  # the valid side of the range limit
    hat = d + rng.normal(0, 0.3, d.shape).astype(np.float32)
    ref = np.abs(hat - d)[want].mean()
    np.testing.assert_allclose(float(vae.edge_l1(jnp.asarray(hat), jnp.asarray(d))), ref, rtol=1e-5)


def test_bf16_weights_run_bf16_convolutions_with_float32_heads():
    """Under a bf16 train loop (weights cast to bf16) the convolutions are bf16, not float32 convs of
    bf16-rounded weights; the mean / log-variance head and the decoded depth stay float32; the loss
    is the float32 loss to bf16's resolution."""
    import re

    params = vae.init(jax.random.PRNGKey(0), CFG)
    p16 = jax.tree.map(lambda a: a.astype(jnp.bfloat16), params)
    depth = jnp.asarray(np.random.default_rng(0).uniform(0.0, 6.0, (2, 9, 96, 160)), jnp.float32)
    depth = jnp.where(depth < 0.3, 0.0, depth)  # some invalid pixels
    txt = jax.jit(lambda p, d: vae.loss(p, CFG, jax.random.PRNGKey(1), d)[0]).lower(p16, depth).as_text()
    outs = re.findall(r"stablehlo\.convolution\(.*?\) -> tensor<[0-9x]+x(\w+)>", txt)
    assert len(outs) > 20 and outs.count("f32") == 2 and set(outs) == {"bf16", "f32"}, outs
    mean, logvar = vae.encode(p16, CFG, depth)
    assert mean.dtype == logvar.dtype == vae.decode(p16, CFG, mean).dtype == jnp.float32
    l16 = float(vae.loss(p16, CFG, jax.random.PRNGKey(1), depth)[0])
    l32 = float(
        vae.loss(jax.tree.map(lambda a: a.astype(jnp.float32), p16), CFG, jax.random.PRNGKey(1), depth)[0]
    )
    assert l16 == pytest.approx(l32, rel=2e-2) and l16 > 0.1


def test_distilled_encoder_runs_bf16_convolutions_under_bf16_weights():
    dcfg = distill.PRESETS["tiny"]
    p16 = jax.tree.map(lambda a: a.astype(jnp.bfloat16), distill.init(jax.random.PRNGKey(0), dcfg))
    depth = jnp.asarray(np.random.default_rng(1).uniform(0.5, 6.0, (2, 96, 160)), jnp.float32)
    import re

    txt = jax.jit(lambda p, d: distill.apply(p, dcfg, d)).lower(p16, depth).as_text()
    outs = re.findall(r"stablehlo\.convolution\(.*?\) -> tensor<[0-9x]+x(\w+)>", txt)
    assert outs[-1] == "f32" and outs[:-1] and set(outs[:-1]) == {"bf16"}, outs
    p32 = jax.tree.map(lambda a: a.astype(jnp.float32), p16)
    got, want = distill.apply(p16, dcfg, depth), distill.apply(p32, dcfg, depth)
    assert got.dtype == jnp.float32
    assert float(jnp.linalg.norm(got - want) / jnp.linalg.norm(want)) < 3e-2
