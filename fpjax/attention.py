"""Multi-head attention with a boolean mask and rotary position embeddings (1-D and 3-D).

RoPE convention (RoFormer / Wan2.x): consecutive channel pairs (x[2i], x[2i+1]) of a head are rotated
by the angle pos * f_i, f_i = theta^(-2i / d). For 3-D positions (t, h, w) the head dimension K is split
as Wan does: h and w get 2 * (K // 6) channels each, t gets the rest; each part uses its own frequency
ladder and its own coordinate, and the angles are concatenated. Position 0 is the identity rotation,
so q . k after rotation depends only on the position difference.

Masks are boolean, True = the query may attend to the key. Masked logits are replaced (not offset) by
the finite MASK_VALUE, never -inf: a fully masked row then softmaxes to a uniform row instead of NaN,
and the constant is representable in fp16 for the exported model. Softmax runs in float32.

Parameters (torch names): ``qkv`` linear (3 H K, D) with q, k, v stacked in that order, ``proj``
linear (D, H K), and with qk-norm ``q_norm`` / ``k_norm`` RMSNorm over K (applied before RoPE).

Shape legend: B batch, N tokens, H heads, K head dim, D model width, A position axes (1 or 3).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from fpjax import nn
from fpjax.base.model_spec import MASK_VALUE, rope_split_3d


def rope_inv_freq(dim: int, theta: float = 10000.0):
    """f_i = theta^(-2i/dim) for i < dim/2 (numpy, static)."""
    if dim % 2:
        raise ValueError(f"RoPE needs an even dimension, got {dim}")
    return theta ** (-np.arange(0, dim, 2, dtype=np.float64) / dim)


def rope_angles(pos_NxA, head_dim: int, theta: float = 10000.0):
    """Rotation angles (N, K/2) for integer or real positions with A = 1 (1-D) or A = 3 (t, h, w)."""
    pos = jnp.asarray(pos_NxA, jnp.float32)
    if pos.ndim == 1:
        pos = pos[:, None]
    dims = (head_dim,) if pos.shape[-1] == 1 else rope_split_3d(head_dim)
    if pos.shape[-1] != len(dims):
        raise ValueError(f"positions must have 1 or 3 axes, got {pos.shape[-1]}")
    parts = [
        pos[:, a : a + 1] * jnp.asarray(rope_inv_freq(d, theta), jnp.float32) for a, d in enumerate(dims)
    ]
    return jnp.concatenate(parts, axis=-1)


def apply_rope(x_BxNxHxK, ang_NxK2):
    """Rotates each channel pair (x[2i], x[2i+1]) of every head by ang[n, i]."""
    x = x_BxNxHxK.astype(jnp.float32)
    x2 = x.reshape(x.shape[:-1] + (x.shape[-1] // 2, 2))
    cos = jnp.cos(ang_NxK2)[:, None, :]
    sin = jnp.sin(ang_NxK2)[:, None, :]
    a, b = x2[..., 0], x2[..., 1]
    out = jnp.stack([a * cos - b * sin, a * sin + b * cos], axis=-1)
    return out.reshape(x.shape).astype(x_BxNxHxK.dtype)


def attend(q_BxNxHxK, k_BxMxHxK, v_BxMxHxK, mask=None):
    """softmax(q k^T / sqrt(K)) v per head. ``mask``: bool, broadcastable to (B, H, N, M)."""
    scale = 1.0 / math.sqrt(q_BxNxHxK.shape[-1])
    logits = jnp.einsum("bnhk,bmhk->bhnm", q_BxNxHxK, k_BxMxHxK).astype(jnp.float32) * scale
    if mask is not None:
        logits = jnp.where(mask, logits, MASK_VALUE)
    w = jax.nn.softmax(logits, axis=-1).astype(v_BxMxHxK.dtype)
    return jnp.einsum("bhnm,bmhk->bnhk", w, v_BxMxHxK)


def mha_init(key, d: int, n_heads: int, head_dim: int, *, d_out: int | None = None, qk_norm=False):
    """QKV and output projections; the attention width H K may differ from the stream width d."""
    k1, k2 = jax.random.split(key)
    d_attn = n_heads * head_dim
    p = {
        "qkv": nn.linear_init(k1, d, 3 * d_attn),
        "proj": nn.linear_init(k2, d_attn, d if d_out is None else d_out),
    }
    if qk_norm:
        p["q_norm"] = nn.rmsnorm_init(head_dim)
        p["k_norm"] = nn.rmsnorm_init(head_dim)
    return p


def split_qkv(qkv_BxNx3HK, n_heads: int):
    """The stacked output of a ``qkv`` linear -> q, k, v heads, each (B, N, H, K)."""
    B, N, _ = qkv_BxNx3HK.shape
    qkv = qkv_BxNx3HK.reshape(B, N, 3, n_heads, -1)
    return qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]


def project_qkv(p, x_BxNxD, n_heads: int):
    """The q, k, v heads of x, each (B, N, H, K), with qk-norm when the params carry it."""
    q, k, v = split_qkv(nn.linear(p["qkv"], x_BxNxD), n_heads)
    if "q_norm" in p:
        q, k = nn.rmsnorm(p["q_norm"], q), nn.rmsnorm(p["k_norm"], k)
    return q, k, v


def project_out(p, o_BxNxHxK):
    """Merges the heads and applies the output projection: (B, N, H, K) -> (B, N, D)."""
    B, N, H, K = o_BxNxHxK.shape
    return nn.linear(p["proj"], o_BxNxHxK.reshape(B, N, H * K))


def mha(p, x_BxNxD, n_heads: int, *, mask=None, rope_NxK2=None):
    """Self-attention of one stream: project, optional RoPE on q and k, attend, project out."""
    q, k, v = project_qkv(p, x_BxNxD, n_heads)
    if rope_NxK2 is not None:
        q, k = apply_rope(q, rope_NxK2), apply_rope(k, rope_NxK2)
    return project_out(p, attend(q, k, v, mask))
