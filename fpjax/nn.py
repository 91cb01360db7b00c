"""Pure functional layers: init/apply pairs over nested-dict parameters.

Every ``*_init(key, ...)`` returns a plain dict of jnp arrays; every apply function is pure. Parameter
names map one-to-one onto PyTorch modules so the exporter can copy weights without renaming:

=================  =====================================  ==========================================
layer              params                                 PyTorch counterpart
=================  =====================================  ==========================================
linear             weight (out, in), bias (out,)          nn.Linear
layernorm          weight (d,), bias (d,) or {}           nn.LayerNorm(elementwise_affine=...)
rmsnorm            weight (d,)                            nn.RMSNorm
mlp (gelu)         fc1, fc2 (linear)                      fc2(GELU(fc1(x))), exact erf GELU
mlp (swiglu)       w1 (gate), w3 (up), w2 (down)          w2(silu(w1(x)) * w3(x)), LLaMA naming
time_embed         fc1, fc2 (linear)                      fc2(SiLU(fc1(sinusoid(t))))
adaln              linear (zero-initialised)              Linear(SiLU(c)) chunked, as DiT
=================  =====================================  ==========================================

Random init draws from a numpy generator seeded by the jax key (``rng_from_key``): deterministic per
key and instant, where XLA:CPU compiles a threefry kernel per new shape (about a second each on a
small machine). Inits therefore run eagerly, not under jit; apply functions are jit-safe.

Norms and the sinusoid are computed in float32 and cast back, so bf16/fp16 compute stays stable.

Shape legend: B batch, T tokens, D model width, C conditioning width, F frequency width, ``...`` any
leading dims.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from fpjax.base.model_spec import NORM_EPS, TIME_MAX_PERIOD, TIME_SCALE


def rng_from_key(key) -> np.random.Generator:
    """A numpy generator seeded by the bits of a (concrete) jax key."""
    bits = np.asarray(jax.random.key_data(key), np.uint32).ravel()
    return np.random.default_rng([int(b) for b in bits])


def normal(key, shape, std: float = 1.0):
    """N(0, std^2) float32 array of ``shape`` from ``key``."""
    return jnp.asarray(std * rng_from_key(key).standard_normal(shape), jnp.float32)


def _xavier_uniform(key, d_out: int, d_in: int):
    limit = math.sqrt(6.0 / (d_in + d_out))
    return jnp.asarray(rng_from_key(key).uniform(-limit, limit, (d_out, d_in)), jnp.float32)


def linear_init(key, d_in: int, d_out: int, *, bias: bool = True, zero: bool = False, std=None):
    """Xavier-uniform weight (as DiT), zero bias; ``zero``: zero weight; ``std``: N(0, std^2) weight."""
    if zero:
        w = jnp.zeros((d_out, d_in), jnp.float32)
    elif std is not None:
        w = normal(key, (d_out, d_in), std)
    else:
        w = _xavier_uniform(key, d_out, d_in)
    p = {"weight": w}
    if bias:
        p["bias"] = jnp.zeros((d_out,), jnp.float32)
    return p


def linear(p, x_xI):
    """y = x W^T + b, torch layout: (..., in) -> (..., out)."""
    y = x_xI @ p["weight"].T
    if "bias" in p:
        y = y + p["bias"]
    return y


def layernorm_init(d: int, *, affine: bool = True):
    if not affine:
        return {}
    return {"weight": jnp.ones((d,), jnp.float32), "bias": jnp.zeros((d,), jnp.float32)}


def layernorm(p, x_xD, eps: float = NORM_EPS):
    """LayerNorm over the last axis (biased variance, as torch); ``p == {}`` means no affine."""
    x = x_xD.astype(jnp.float32)
    mu = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x - mu), axis=-1, keepdims=True)
    y = (x - mu) * jax.lax.rsqrt(var + eps)
    if "weight" in p:
        y = y * p["weight"].astype(jnp.float32) + p["bias"].astype(jnp.float32)
    return y.astype(x_xD.dtype)


def rmsnorm_init(d: int):
    return {"weight": jnp.ones((d,), jnp.float32)}


def rmsnorm(p, x_xD, eps: float = NORM_EPS):
    """x / sqrt(mean(x^2) + eps) * weight over the last axis."""
    x = x_xD.astype(jnp.float32)
    y = x * jax.lax.rsqrt(jnp.mean(jnp.square(x), axis=-1, keepdims=True) + eps)
    return (y * p["weight"].astype(jnp.float32)).astype(x_xD.dtype)


def mlp_init(key, d: int, hidden: int, *, kind: str = "gelu", d_out: int | None = None):
    """Two-layer MLP; ``kind`` is "gelu" (fc1, fc2) or "swiglu" (w1, w2, w3)."""
    d_out = d if d_out is None else d_out
    k1, k2, k3 = jax.random.split(key, 3)
    if kind == "gelu":
        return {"fc1": linear_init(k1, d, hidden), "fc2": linear_init(k2, hidden, d_out)}
    if kind == "swiglu":
        return {
            "w1": linear_init(k1, d, hidden, bias=False),
            "w2": linear_init(k2, hidden, d_out, bias=False),
            "w3": linear_init(k3, d, hidden, bias=False),
        }
    raise ValueError(f"unknown mlp kind {kind!r}")


def mlp(p, x_xD):
    """Applies either MLP kind; the kind is read from the parameter names, so no static flag is needed.
    A SwiGLU may come with w1 and w3 joined (``w13``, `join_swiglu`): one matmul instead of two."""
    if "w13" in p:
        a, b = jnp.split(linear(p["w13"], x_xD), 2, axis=-1)
        return linear(p["w2"], jax.nn.silu(a) * b)
    if "w1" in p:
        return linear(p["w2"], jax.nn.silu(linear(p["w1"], x_xD)) * linear(p["w3"], x_xD))
    return linear(p["fc2"], jax.nn.gelu(linear(p["fc1"], x_xD), approximate=False))


def join_swiglu(p):
    """A SwiGLU's {w1, w2, w3} -> {w13, w2}, w13 = [w1; w3] stacked on the output axis: the same
    function as one matmul. For inference: XLA would otherwise join them anew in every call."""
    w13 = jnp.concatenate([p["w1"]["weight"], p["w3"]["weight"]], axis=0)
    return {"w13": {"weight": w13}, "w2": p["w2"]}


def timestep_sinusoid(t_B, dim: int, *, max_period: float = TIME_MAX_PERIOD, scale: float = TIME_SCALE):
    """DiT's embedding [cos(s t f_i), sin(s t f_i)], f_i = max_period^(-i/half): (B,) -> (B, dim).

    ``scale`` maps flow time sigma in [0, 1] onto the 0..1000 range the frequencies were designed for.
    """
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    args = scale * jnp.asarray(t_B, jnp.float32)[..., None] * freqs
    emb = jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)
    if dim % 2:
        emb = jnp.concatenate([emb, jnp.zeros_like(emb[..., :1])], axis=-1)
    return emb


def time_embed_init(key, d: int, freq_dim: int = 256):
    k1, k2 = jax.random.split(key)
    return {"fc1": linear_init(k1, freq_dim, d, std=0.02), "fc2": linear_init(k2, d, d, std=0.02)}


def time_embed(p, t_B):
    """Sinusoid then Linear-SiLU-Linear: (B,) -> (B, D); the frequency width comes from fc1's shape."""
    freq_dim = p["fc1"]["weight"].shape[1]
    emb = timestep_sinusoid(t_B, freq_dim).astype(p["fc1"]["weight"].dtype)
    return linear(p["fc2"], jax.nn.silu(linear(p["fc1"], emb)))


def adaln_init(key, d_cond: int, d: int, n_chunks: int):
    """AdaLN-Zero: a zero-initialised linear from the conditioning to n_chunks modulation vectors.

    Zero init makes every gate 0 at the start, so each residual block begins as the identity (DiT).
    """
    del key  # zero-initialised; kept for the uniform init signature
    return {"linear": linear_init(None, d_cond, n_chunks * d, zero=True)}


def adaln(p, c_BxC, n_chunks: int):
    """SiLU(c) -> linear -> n_chunks arrays of shape (B, D), in DiT's order (shift, scale, gate, ...)."""
    out = linear(p["linear"], jax.nn.silu(c_BxC))
    return tuple(jnp.split(out, n_chunks, axis=-1))


def modulate(x_BxTxD, shift_BxD, scale_BxD):
    """x * (1 + scale) + shift, broadcast over tokens."""
    return x_BxTxD * (1.0 + scale_BxD[:, None, :]) + shift_BxD[:, None, :]
