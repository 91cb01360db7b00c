"""fpjax.nn and fpjax.attention against float64 numpy references written here, independently."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import erf

from fpjax import attention as att
from fpjax import nn

TOL = dict(rtol=2e-5, atol=2e-5)


def f64(tree):
    return jax.tree.map(lambda a: np.asarray(a, np.float64), tree)


def rand(seed, *shape):
    return np.random.default_rng(seed).standard_normal(shape).astype(np.float32)


# ---------------------------------------------------------------- numpy references
def ref_linear(p, x):
    y = x @ p["weight"].T
    return y + p["bias"] if "bias" in p else y


def ref_layernorm(x, w=None, b=None, eps=1e-6):
    mu = x.mean(-1, keepdims=True)
    y = (x - mu) / np.sqrt(((x - mu) ** 2).mean(-1, keepdims=True) + eps)
    return y if w is None else y * w + b


def ref_silu(x):
    return x / (1.0 + np.exp(-x))


def ref_gelu(x):
    return 0.5 * x * (1.0 + erf(x / math.sqrt(2.0)))


def ref_rope_complex(x, ang):
    """Rotation as complex multiplication of channel pairs: independent of the real-valued code."""
    z = x[..., 0::2] + 1j * x[..., 1::2]
    z = z * np.exp(1j * ang)[:, None, :]
    out = np.empty_like(x)
    out[..., 0::2], out[..., 1::2] = z.real, z.imag
    return out


def ref_angles_3d(pos, K, theta=10000.0):
    hw = 2 * (K // 6)
    parts = []
    for axis, d in enumerate((K - 2 * hw, hw, hw)):
        freqs = np.array([theta ** (-(2.0 * i) / d) for i in range(d // 2)])
        parts.append(np.outer(pos[:, axis], freqs))
    return np.concatenate(parts, -1)


def ref_attention(q, k, v, mask):
    B, N, H, K = q.shape
    out = np.zeros_like(q)
    for b in range(B):
        for h in range(H):
            s = q[b, :, h] @ k[b, :, h].T / math.sqrt(K)
            s = np.where(mask, s, -np.inf)
            s = np.exp(s - s.max(-1, keepdims=True))
            out[b, :, h] = (s / s.sum(-1, keepdims=True)) @ v[b, :, h]
    return out


# ---------------------------------------------------------------- layers
def test_linear_layernorm_rmsnorm_match_reference():
    key = jax.random.PRNGKey(0)
    x = rand(1, 2, 5, 7)
    p = nn.linear_init(key, 7, 4)
    p["bias"] = jnp.asarray(rand(2, 4))
    assert p["weight"].shape == (4, 7)  # torch layout (out, in)
    np.testing.assert_allclose(nn.linear(p, x), ref_linear(f64(p), x.astype(np.float64)), **TOL)

    w, b = rand(3, 7), rand(4, 7)
    ln = {"weight": jnp.asarray(w), "bias": jnp.asarray(b)}
    np.testing.assert_allclose(nn.layernorm(ln, x), ref_layernorm(x.astype(float), w, b), **TOL)
    np.testing.assert_allclose(nn.layernorm({}, x), ref_layernorm(x.astype(float)), **TOL)
    assert nn.layernorm_init(7, affine=False) == {}
    assert set(nn.layernorm_init(7)) == {"weight", "bias"}

    x64 = x.astype(float)
    ref = x64 / np.sqrt((x64**2).mean(-1, keepdims=True) + 1e-6) * w
    np.testing.assert_allclose(nn.rmsnorm({"weight": jnp.asarray(w)}, x), ref, **TOL)


def test_mlps_match_reference():
    x = rand(5, 3, 6)
    for kind, names in (("gelu", {"fc1", "fc2"}), ("swiglu", {"w1", "w2", "w3"})):
        p = nn.mlp_init(jax.random.PRNGKey(1), 6, 10, kind=kind, d_out=4)
        assert set(p) == names
        q = f64(p)
        if kind == "gelu":
            ref = ref_linear(q["fc2"], ref_gelu(ref_linear(q["fc1"], x.astype(float))))
        else:
            h = ref_silu(x @ q["w1"]["weight"].T) * (x @ q["w3"]["weight"].T)
            ref = h @ q["w2"]["weight"].T
            # w1 and w3 joined into one matrix (the sampler's weights): the same function
            joined = nn.join_swiglu(p)
            assert set(joined) == {"w13", "w2"} and joined["w13"]["weight"].shape == (20, 6)
            np.testing.assert_allclose(nn.mlp(joined, x), ref, **TOL)
        np.testing.assert_allclose(nn.mlp(p, x), ref, **TOL)


def test_timestep_embedding_matches_dit_formula():
    t = np.array([0.0, 0.3, 1.0])
    dim = 8
    ref = np.zeros((3, dim))
    for row, tv in enumerate(t):
        for i in range(dim // 2):
            arg = 1000.0 * tv * 10000.0 ** (-i / (dim // 2))
            ref[row, i], ref[row, i + dim // 2] = math.cos(arg), math.sin(arg)
    np.testing.assert_allclose(nn.timestep_sinusoid(t, dim), ref, rtol=1e-5, atol=1e-4)

    p = nn.time_embed_init(jax.random.PRNGKey(2), 5, freq_dim=dim)
    q = f64(p)
    want = ref_linear(q["fc2"], ref_silu(ref_linear(q["fc1"], ref)))
    np.testing.assert_allclose(nn.time_embed(p, t), want, rtol=1e-4, atol=1e-5)


def test_adaln_zero_is_identity_at_init_and_still_learns():
    key = jax.random.PRNGKey(3)
    ka, km = jax.random.split(key)
    D, C = 8, 6
    pa = nn.adaln_init(ka, C, D, 3)
    pm = att.mha_init(km, D, 2, 4)
    x, c = jnp.asarray(rand(4, 2, 5, D)), jnp.asarray(rand(5, 2, C))

    def block(pa, x):
        shift, scale, gate = nn.adaln(pa, c, 3)
        h = nn.modulate(nn.layernorm({}, x), shift, scale)
        return x + gate[:, None, :] * att.mha(pm, h, 2)

    np.testing.assert_array_equal(block(pa, x), x)
    # Zero init must not block learning: the gate's gradient is non-zero at init.
    g = jax.grad(lambda pa: jnp.sum(block(pa, x) ** 2))(pa)
    assert float(jnp.abs(g["linear"]["weight"]).max()) > 1e-4


# ---------------------------------------------------------------- rope
def test_rope_matches_complex_reference_1d_and_3d():
    K = 12
    x = rand(6, 2, 5, 3, K)
    pos1 = np.arange(5) * 1.5
    freqs = np.array([10000.0 ** (-(2.0 * i) / K) for i in range(K // 2)])
    ang1 = np.outer(pos1, freqs)
    np.testing.assert_allclose(att.rope_angles(pos1, K), ang1, rtol=1e-6)
    got = att.apply_rope(jnp.asarray(x), att.rope_angles(pos1, K))
    np.testing.assert_allclose(got, ref_rope_complex(x.astype(float), ang1), **TOL)

    pos3 = np.array([[0, 0, 0], [1, 2, 3], [2, 5, 9], [0, 1, 0], [3, 0, 4]])
    assert att.rope_split_3d(K) == (4, 4, 4)
    assert att.rope_split_3d(64) == (24, 20, 20)
    ang3 = ref_angles_3d(pos3, K)
    np.testing.assert_allclose(att.rope_angles(pos3, K), ang3, rtol=1e-6)
    got = att.apply_rope(jnp.asarray(x), att.rope_angles(pos3, K))
    np.testing.assert_allclose(got, ref_rope_complex(x.astype(float), ang3), **TOL)


@pytest.mark.parametrize("axes", [1, 3])
def test_rope_dot_product_depends_only_on_position_difference(axes):
    K = 24
    rng = np.random.default_rng(7)
    q, k = rng.standard_normal((2, 1, 1, 1, K)).astype(np.float32)
    shape = (1,) if axes == 1 else (3,)
    m, n, delta = (rng.integers(-20, 20, shape).astype(np.float32) for _ in range(3))

    def dot(pm, pn):
        qa = att.apply_rope(jnp.asarray(q), att.rope_angles(pm[None], K))
        ka = att.apply_rope(jnp.asarray(k), att.rope_angles(pn[None], K))
        return float(jnp.sum(qa * ka))

    assert dot(m, n) == pytest.approx(dot(m + delta, n + delta), rel=1e-4, abs=1e-4)
    assert dot(m, n) == pytest.approx(dot(m - n, np.zeros_like(n)), rel=1e-4, abs=1e-4)
    # ...and it does depend on the difference.
    assert abs(dot(m, n) - dot(m + delta, n)) > 1e-3
    # Position 0 is the identity rotation.
    z = np.zeros(shape, np.float32)
    np.testing.assert_allclose(att.apply_rope(jnp.asarray(q), att.rope_angles(z[None], K)), q)


# ---------------------------------------------------------------- attention
def random_mask(seed, N):
    m = np.random.default_rng(seed).random((N, N)) < 0.5
    m[np.arange(N), np.arange(N)] = True  # every row keeps at least one key for the -inf reference
    return m


def test_mha_with_mask_rope_and_qknorm_matches_reference():
    B, N, D, H, Kh = 2, 6, 10, 2, 6
    p = att.mha_init(jax.random.PRNGKey(4), D, H, Kh, d_out=7, qk_norm=True)
    p["q_norm"]["weight"] = jnp.asarray(rand(8, Kh))
    x = rand(9, B, N, D)
    mask = random_mask(10, N)
    pos = np.stack([np.arange(N) % 2, np.arange(N) // 2, np.arange(N) % 3], -1)
    got = att.mha(p, jnp.asarray(x), H, mask=jnp.asarray(mask), rope_NxK2=att.rope_angles(pos, Kh))

    q = f64(p)
    qkv = ref_linear(q["qkv"], x.astype(float)).reshape(B, N, 3, H, Kh)
    qh, kh, vh = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]

    def rms(a, w):
        return a / np.sqrt((a**2).mean(-1, keepdims=True) + 1e-6) * w

    qh, kh = rms(qh, q["q_norm"]["weight"]), rms(kh, q["k_norm"]["weight"])
    ang = ref_angles_3d(pos.astype(float), Kh)
    o = ref_attention(ref_rope_complex(qh, ang), ref_rope_complex(kh, ang), vh, mask)
    want = ref_linear(q["proj"], o.reshape(B, N, H * Kh))
    assert got.shape == (B, N, 7)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)


def test_masked_keys_have_no_influence_and_full_mask_is_finite_in_fp16():
    B, N, H, K = 1, 5, 2, 4
    q, k, v = (jnp.asarray(rand(s, B, N, H, K)) for s in (11, 12, 13))
    mask = np.ones((N, N), bool)
    mask[:2, 3:] = False  # queries 0, 1 may not see keys 3, 4
    out = att.attend(q, k, v, jnp.asarray(mask))
    k2 = k.at[:, 3:].add(100.0)
    v2 = v.at[:, 3:].add(100.0)
    out2 = att.attend(q, k2, v2, jnp.asarray(mask))
    np.testing.assert_array_equal(out[:, :2], out2[:, :2])
    assert float(jnp.abs(out[:, 2:] - out2[:, 2:]).max()) > 1.0

    # A row with no allowed key gives a uniform average, not NaN, also in fp16.
    mask[0] = False
    for dtype in (jnp.float32, jnp.float16):
        o = att.attend(q.astype(dtype), k.astype(dtype), v.astype(dtype), jnp.asarray(mask))
        assert o.dtype == dtype and bool(jnp.all(jnp.isfinite(o)))
        np.testing.assert_allclose(o[0, 0], v.astype(dtype)[0].mean(0), rtol=5e-3, atol=5e-3)
    assert np.isfinite(np.float16(att.MASK_VALUE))


def test_layers_jit_and_bf16():
    p = nn.mlp_init(jax.random.PRNGKey(5), 8, 16, kind="swiglu")
    x = jnp.asarray(rand(14, 3, 8))
    y = jax.jit(nn.mlp)(p, x)
    pb = jax.tree.map(lambda a: a.astype(jnp.bfloat16), p)
    yb = nn.mlp(pb, x.astype(jnp.bfloat16))
    assert yb.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(yb, np.float32), y, rtol=0.1, atol=0.1)
    ln = nn.layernorm({}, x.astype(jnp.bfloat16))
    assert ln.dtype == jnp.bfloat16
