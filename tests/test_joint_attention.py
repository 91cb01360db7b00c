"""fpjax.joint_attention: the Pallas kernel (Pallas's interpreter on the CPU) against a float64 numpy
reference and against the XLA path's autodiff; the model's Phase-1 mask through the kernel; the
kernel's Triton lowering for a GPU; backend selection."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fpjax import attention as att
from fpjax import flow, nn
from fpjax import joint_attention as ja
from fpjax import model as M
from tests.test_model import make_inputs, randomize

CFG = M.PRESETS["tiny"]
SIZES = tuple(CFG.stream_sizes().values())  # (45, 10): neither a power of two
H, K = CFG.n_heads, CFG.head_dim
ANG = att.rope_angles(jnp.asarray(M.positions(CFG)), K, CFG.rope_theta)
PHASE1 = M.attention_mask(CFG, "phase1")


def inputs(seed=0, B=2, dtype=jnp.float32):
    rng = np.random.default_rng(seed)
    qkvs = tuple(jnp.asarray(rng.standard_normal((B, n, 3 * H * K)), dtype) for n in SIZES)
    norms = tuple(
        (jnp.asarray(1 + 0.3 * rng.standard_normal(K)), jnp.asarray(1 + 0.3 * rng.standard_normal(K)))
        for _ in SIZES
    )
    return qkvs, norms


def reference(qkvs, norms, mask):
    """float64 numpy: concatenate, RMSNorm with each token's stream weights, RoPE, masked softmax."""
    x = np.concatenate([np.asarray(a, np.float64) for a in qkvs], axis=1)
    B, N, _ = x.shape
    q, k, v = x.reshape(B, N, 3, H, K).transpose(2, 0, 1, 3, 4)
    ang = np.asarray(ANG, np.float64)
    cos, sin = np.cos(ang)[:, None], np.sin(ang)[:, None]

    def prep(t, j):
        if norms is not None:
            w = np.concatenate(
                [
                    np.broadcast_to(np.asarray(n[j], np.float64), (m, K))
                    for n, m in zip(norms, SIZES, strict=True)
                ]
            )
            t = t / np.sqrt(np.mean(t**2, axis=-1, keepdims=True) + nn.NORM_EPS) * w[:, None]
        out = np.empty_like(t)
        a, b = t[..., 0::2], t[..., 1::2]
        out[..., 0::2], out[..., 1::2] = a * cos - b * sin, a * sin + b * cos
        return out

    logits = np.einsum("bnhk,bmhk->bhnm", prep(q, 0), prep(k, 1)) / np.sqrt(K)
    if mask is not None:
        logits = np.where(mask, logits, att.MASK_VALUE)
    w = np.exp(logits - logits.max(-1, keepdims=True))
    o = np.einsum("bhnm,bmhk->bnhk", w / w.sum(-1, keepdims=True), v).reshape(B, N, H * K)
    return np.split(o, np.cumsum(SIZES)[:-1], axis=1)


@pytest.mark.parametrize("mask", [None, PHASE1], ids=["full", "phase1"])
@pytest.mark.parametrize("qk_norm", [True, False])
def test_kernel_matches_float64_reference(mask, qk_norm):
    qkvs, norms = inputs()
    norms = norms if qk_norm else None
    got = ja.joint_attention(qkvs, norms, ANG, mask, H, backend="pallas")
    xla = ja.joint_attention(qkvs, norms, ANG, mask, H, backend="xla")
    for g, x, r, n in zip(got, xla, reference(qkvs, norms, mask), SIZES, strict=True):
        assert g.shape == (2, n, H * K)
        np.testing.assert_allclose(np.asarray(g), r, atol=2e-5)
        np.testing.assert_allclose(np.asarray(x), r, atol=2e-5)


def test_bfloat16_kernel_is_close_to_float64():
    qkvs, norms = inputs(seed=3, dtype=jnp.bfloat16)
    got = ja.joint_attention(qkvs, norms, ANG, None, H, backend="pallas")
    for g, r in zip(got, reference(qkvs, norms, None), strict=True):
        assert g.dtype == jnp.bfloat16
        # q, k rounded to bf16 after the norm and RoPE, the weights before the product with v
        np.testing.assert_allclose(np.asarray(g, np.float64), r, atol=0.05 * np.abs(r).max())


@pytest.mark.parametrize("mask", [None, PHASE1], ids=["full", "phase1"])
def test_kernel_gradients_match_xla_autodiff(mask):
    qkvs, norms = inputs(seed=1)
    cot = [jnp.asarray(np.random.default_rng(2).standard_normal((2, n, H * K)), jnp.float32) for n in SIZES]

    def loss(backend, qkvs, norms):
        outs = ja.joint_attention(qkvs, norms, ANG, mask, H, backend=backend)
        return sum(jnp.sum(o * c) for o, c in zip(outs, cot, strict=True))

    got = jax.grad(lambda q, n: loss("pallas", q, n), argnums=(0, 1))(qkvs, norms)
    want = jax.grad(lambda q, n: loss("xla", q, n), argnums=(0, 1))(qkvs, norms)
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        scale = float(jnp.abs(w).max())
        assert scale > 1e-3  # every input, the norm weights included, gets a real gradient
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), atol=2e-5 * scale)


def test_model_phase1_mask_holds_through_the_kernel():
    """Video outputs have exactly zero gradient w.r.t. the hidden action inputs, as with XLA."""
    params = randomize(M.init(jax.random.PRNGKey(0), CFG))
    batch = make_inputs(CFG)
    del batch["noisy_action"]

    def video_sum(noisy_action, backend):
        with ja.use_backend(backend):
            v, _ = M.apply(params, CFG, **batch, noisy_action=noisy_action, mask_mode="phase1")
        return jnp.sum(v * v)

    a = jnp.asarray(np.random.default_rng(1).standard_normal((2, 5, 3)), jnp.float32)
    g = jax.grad(video_sum)(a, "pallas")
    assert float(jnp.abs(g).max()) == 0.0
    np.testing.assert_allclose(float(video_sum(a, "pallas")), float(video_sum(a, "xla")), rtol=1e-5)


def test_train_step_lowers_the_kernels_to_triton_for_a_gpu():
    """The Phase-2 loss's gradient lowers for CUDA with one forward and one backward Triton kernel
    per layer, on this CPU-only machine: catches ops Triton cannot lower before a GPU run."""
    params = M.init(jax.random.PRNGKey(0), CFG)
    b = make_inputs(CFG)
    batch = dict(
        cond_latent=b["cond_latent"],
        future_latent=b["noisy_video"],
        state_goal=b["state_goal"],
        speed_cmd=b["speed_cmd"],
        prev_ctrl=b["prev_ctrl"],
        prev_valid=b["prev_use"],
        label_free=jnp.zeros((2, 5, 3)),
    )
    grad = jax.grad(lambda p: flow.loss(p, CFG, jax.random.key(0), batch)[0])
    with ja.use_backend("pallas", interpret=False):
        text = jax.jit(grad).trace(params).lower(lowering_platforms=("cuda",)).as_text()
    assert text.count("__gpu$xla.gpu.triton") == 2 * CFG.n_layers
    assert "joint_attention_fwd" in text and "joint_attention_bwd" in text


def test_backend_selection():
    assert not ja.use_pallas("auto")  # this CPU machine: XLA
    assert ja.use_pallas("pallas") and not ja.use_pallas("xla")
    with pytest.raises(ValueError, match="'triton'"):
        ja.use_pallas("triton")
    with ja.use_backend("pallas"):
        assert ja.use_pallas()
    assert not ja.use_pallas()


def test_kernel_under_vmap_matches_xla():
    """vmap (e.g. over worlds) adds a grid axis to the kernel; outputs as the XLA path's."""
    qkvs, norms = inputs(seed=4)
    stacked = tuple(jnp.stack([x, 2.0 * x]) for x in qkvs)

    def run(backend):
        return jax.vmap(lambda q: ja.joint_attention(q, norms, ANG, PHASE1, H, backend=backend))(stacked)

    for g, w in zip(run("pallas"), run("xla"), strict=True):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), atol=2e-5)


def test_head_dims_without_a_kernel():
    """A head dim Triton cannot block: "auto" keeps XLA's path, "pallas" says why it cannot."""
    rng = np.random.default_rng(5)
    qkvs = tuple(jnp.asarray(rng.standard_normal((1, n, 3 * 2 * 12)), jnp.float32) for n in SIZES)
    ang = att.rope_angles(jnp.asarray(M.positions(CFG)), 12)
    with ja.use_backend("pallas"):
        with pytest.raises(ValueError, match="head_dim >= 16, got 12"):
            ja.joint_attention(qkvs, None, ang, None, 2)
    out = ja.joint_attention(qkvs, None, ang, None, 2, backend="auto")
    assert [o.shape for o in out] == [(1, n, 24) for n in SIZES]


@pytest.mark.slow
def test_action_only_model_one_stream_matches_xla():
    """The action-only variant has one stream (V_c tokens in the action stream): same outputs and
    gradients through the kernel as through XLA."""
    cfg = dataclasses.replace(CFG, video=False)
    params = randomize(M.init(jax.random.PRNGKey(0), cfg), seed=2)
    batch = {k: v for k, v in make_inputs(cfg).items() if k not in ("noisy_video", "t_video", "noisy_action")}
    a = jnp.asarray(np.random.default_rng(2).standard_normal((2, 5, 3)), jnp.float32)

    def out(p, backend):
        with ja.use_backend(backend):
            _, v = M.apply(p, cfg, **batch, noisy_video=None, t_video=None, noisy_action=a)
        return jnp.sum(jnp.sin(v))

    np.testing.assert_allclose(float(out(params, "pallas")), float(out(params, "xla")), rtol=1e-5)
    g_p, g_x = jax.grad(out)(params, "pallas"), jax.grad(out)(params, "xla")
    for gp, gx in zip(jax.tree.leaves(g_p), jax.tree.leaves(g_x), strict=True):
        np.testing.assert_allclose(
            np.asarray(gp), np.asarray(gx), atol=1e-4 * (float(jnp.abs(gx).max()) + 1e-6)
        )
