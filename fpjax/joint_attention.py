"""The MoT layer's joint attention over the streams' tokens, in XLA or as one Pallas kernel per head.

Both implementations take each stream's raw ``qkv`` projection (B, N_s, 3 H K), apply the stream's
qk-norm (RMSNorm over K, fpjax.nn.rmsnorm) and 3-D RoPE (fpjax.attention), attend over the joint
sequence (streams concatenated in order) and return each stream's head outputs (B, N_s, H K), ready
for its output projection:

    xla     concatenate the streams, split q, k, v, norm, rotate, fpjax.attention.attend, slice back.
            Each of those is a kernel of its own on a GPU, forward and backward: at 57 tokens the
            layer's attention was about a third of the 3-step plan's ~660 kernels.
    pallas  one Triton program per (sample, head) reads that head's q, k, v rows of every stream,
            norms, rotates, takes the softmax across all streams' keys and writes the outputs: no
            concatenation, no (B, H, N, N) logits in memory. The backward pass (``jax.custom_vjp``)
            is a second kernel that recomputes the forward in registers and writes d(qkv) per stream
            and per-program partial sums of the qk-norm weights' gradients.

Numerics: the kernel keeps logits in float32 (the XLA path rounds them to the compute dtype first)
and follows the XLA path's roundings elsewhere: q and k rounded to the compute dtype after the norm
and after RoPE, softmax weights rounded before the product with v. float32 products run at TF32, as
XLA's do on a GPU by default, or at IEEE precision under ``jax_default_matmul_precision=highest``.
RoPE angles and the mask are constants: no gradient flows to them.

Selection (``backend``): "auto" is the kernel on a single GPU and XLA elsewhere; ``FPJAX_ATTENTION``
sets the default, `use_backend` overrides it while tracing. Several devices take XLA under "auto":
the kernel is a custom call the SPMD partitioner would replicate rather than split.

Triton needs power-of-two blocks: each stream's rows are read and written with row masks, padded to
the next power of two (at least 16, tl.dot's minimum). Padded keys get weight exactly 0. The head
dimension must itself be a power of two of at least 16; "auto" takes XLA for any other.

Shape legend: B batch, N_s a stream's tokens (P_s padded), H heads, K head dim, N joint tokens.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plt

from fpjax import attention as att
from fpjax import nn

BACKENDS = ("auto", "xla", "pallas")
_NEG = -1e30  # logit of a padded key: weight exactly 0 (finite, so no inf - inf)
_backend = [(os.environ.get("FPJAX_ATTENTION", "auto"), None)]


@contextlib.contextmanager
def use_backend(name: str, interpret: bool | None = None):
    """Traces inside this block use ``name`` (one of BACKENDS) unless a call passes its own;
    ``interpret=False`` lowers the kernel for Triton even off a GPU (to check its lowering)."""
    _check(name)
    _backend.append((name, interpret))
    try:
        yield
    finally:
        _backend.pop()


def _check(name: str) -> str:
    if name not in BACKENDS:
        raise ValueError(f"attention backend {name!r} is not one of {BACKENDS} (FPJAX_ATTENTION?)")
    return name


def use_pallas(backend: str | None = None) -> bool:
    name = _check(backend or _backend[-1][0])
    if name == "auto":
        return jax.default_backend() == "gpu" and jax.device_count() == 1
    return name == "pallas"


def joint_attention(qkvs, norms, ang_NxK2, mask, n_heads: int, *, backend=None, interpret=None):
    """Each stream's head outputs (B, N_s, H K) for qkvs: tuple of (B, N_s, 3 H K); norms: tuple of
    (q_weight (K,), k_weight (K,)) per stream, or None without qk-norm; ang_NxK2: RoPE angles of the
    joint sequence; mask: static bool (N, N) numpy or None (all attend). ``interpret``: None runs
    Triton on a GPU and Pallas's interpreter elsewhere."""
    name = _check(backend or _backend[-1][0])
    K = qkvs[0].shape[-1] // (3 * n_heads)
    kernel = use_pallas(name)
    if kernel and not _kernel_fits(K):
        if name == "pallas":
            raise ValueError(f"the Pallas attention needs a power-of-two head_dim >= 16, got {K}")
        kernel = False  # auto: this head size has no kernel
    if kernel:
        if interpret is None:
            interpret = _backend[-1][1]
        if interpret is None:
            interpret = jax.default_backend() != "gpu"
        return _pallas(qkvs, norms, ang_NxK2, mask, n_heads, interpret)
    return _xla(qkvs, norms, ang_NxK2, mask, n_heads)


def _kernel_fits(head_dim: int) -> bool:
    """Triton blocks are powers of two, and tl.dot needs 16 or more along every axis."""
    return head_dim >= 16 and head_dim & (head_dim - 1) == 0


def _xla(qkvs, norms, ang_NxK2, mask, n_heads: int):
    sizes = [x.shape[1] for x in qkvs]
    q, k, v = att.split_qkv(jnp.concatenate(qkvs, axis=1), n_heads)
    if norms is not None:  # each token's own stream weights
        rows = lambda j: jnp.concatenate(  # noqa: E731
            [jnp.broadcast_to(w[j], (n, w[j].shape[0])) for w, n in zip(norms, sizes, strict=True)]
        )[:, None]
        q, k = nn.rmsnorm({"weight": rows(0)}, q), nn.rmsnorm({"weight": rows(1)}, k)
    m = None if mask is None else jnp.asarray(mask)
    o = att.attend(att.apply_rope(q, ang_NxK2), att.apply_rope(k, ang_NxK2), v, m)
    B, N, H, K = o.shape
    starts = np.cumsum([0] + sizes)
    return tuple(o[:, a:b].reshape(B, b - a, H * K) for a, b in zip(starts[:-1], starts[1:], strict=True))


# ---------------------------------------------------------------------------------------------
# The kernels. Static layout: `sizes` (N_s), `pads` (P_s), `starts` (joint offsets).


def _pad(n: int) -> int:
    return max(16, 1 << max(0, int(n - 1).bit_length()))


def _rows(ref, j, n, p):
    """Rows 0..p of q (j=0), k (1) or v (2) of a (N_s, 3, K) block as float32 (p, K), zeros past n."""
    valid = jnp.arange(p)[:, None, None] < n
    x = plt.load(ref.at[pl.ds(0, p), pl.ds(j, 1), :], mask=valid, other=0.0)
    return x.reshape(p, x.shape[-1]).astype(jnp.float32)


def _store_rows(ref, j, x, n):
    p, k = x.shape
    valid = jnp.arange(p)[:, None, None] < n
    plt.store(ref.at[pl.ds(0, p), pl.ds(j, 1), :], x.reshape(p, 1, k).astype(ref.dtype), mask=valid)


def _table(ref, n, p):
    """(p, K/2) rows of a cos or sin table, zeros past n."""
    return plt.load(ref.at[pl.ds(0, p), :], mask=jnp.arange(p)[:, None] < n, other=0.0)


def _rotate(x, cos, sin):
    """RoPE on consecutive channel pairs of x (p, K); (cos, -sin) undoes it."""
    p, k = x.shape
    a, b = jnp.unstack(x.reshape(p, k // 2, 2), axis=-1)
    return jnp.stack([a * cos - b * sin, a * sin + b * cos], axis=-1).reshape(p, k)


def _dot(a, b, dt, trans_b=False, ieee=False):
    """a @ b (or a @ b^T) from inputs rounded to the compute dtype, float32 accumulation; float32
    inputs at TF32 like XLA's GPU default, or at IEEE precision (``ieee``)."""
    b = b.T if trans_b else b
    prec = jax.lax.Precision.HIGHEST if ieee and dt == jnp.float32 else None
    return jnp.dot(a.astype(dt), b.astype(dt), precision=prec, preferred_element_type=jnp.float32)


def _full_precision() -> bool:
    """float32 products at IEEE precision when JAX's default matmul precision asks for it."""
    return str(jax.config.jax_default_matmul_precision).lower() in ("highest", "float32")


def _mask_block(mask_ref, lay, r, s):
    """Stream r's queries x stream s's keys of the mask, laid out on the padded rows (True = attend)."""
    pads, pstarts = lay[1], np.cumsum((0,) + lay[1])
    return mask_ref[pl.ds(int(pstarts[r]), pads[r]), pl.ds(int(pstarts[s]), pads[s])] > 0


def _forward_tiles(x_refs, cos_refs, sin_refs, w_ref, mask_ref, *, lay, dt, eps, scale, ieee):
    """Recomputes q, k (normed, rotated, rounded), v and the softmax weights of one (b, h)."""
    sizes, pads, starts, qk_norm = lay
    S = len(sizes)
    raw, qs, ks, vs = [], [], [], []
    for s in range(S):
        n, p = sizes[s], pads[s]
        cos, sin = _table(cos_refs[s], n, p), _table(sin_refs[s], n, p)
        q, k = _rows(x_refs[s], 0, n, p), _rows(x_refs[s], 1, n, p)
        raw.append((q, k))
        out = []
        for j, x in enumerate((q, k)):
            if qk_norm:
                w = w_ref[s, j, :].astype(jnp.float32)[None, :]
                x = x * jax.lax.rsqrt(jnp.mean(x * x, axis=1, keepdims=True) + eps) * w
                x = x.astype(dt).astype(jnp.float32)
            out.append(_rotate(x, cos, sin).astype(dt).astype(jnp.float32))
        qs.append(out[0])
        ks.append(out[1])
        vs.append(_rows(x_refs[s], 2, n, p))
    probs = []  # probs[r][s]: (P_r, P_s) float32, rows sum to 1 over all streams' real keys
    for r in range(S):
        logits = []
        for s in range(S):
            lg = _dot(qs[r], ks[s], dt, True, ieee) * scale
            if mask_ref is not None:
                allowed = _mask_block(mask_ref, lay, r, s)
                lg = jnp.where(allowed, lg, att.MASK_VALUE)
            lg = jnp.where(jnp.arange(pads[s])[None, :] < sizes[s], lg, _NEG)
            logits.append(lg)
        m = functools.reduce(jnp.maximum, [jnp.max(lg, axis=1, keepdims=True) for lg in logits])
        e = [jnp.exp(lg - m) for lg in logits]
        total = functools.reduce(jnp.add, [jnp.sum(x, axis=1, keepdims=True) for x in e])
        probs.append([x / total for x in e])
    return raw, qs, ks, vs, probs


def _split_refs(refs, S: int, has_mask: bool):
    """The kernels' common inputs (x, cos, sin per stream, the norm weights, the mask or None), then
    the rest: the kernel's own inputs and outputs."""
    x_refs, cos_refs, sin_refs, w_ref = refs[:S], refs[S : 2 * S], refs[2 * S : 3 * S], refs[3 * S]
    mask_ref = refs[3 * S + 1] if has_mask else None
    return (x_refs, cos_refs, sin_refs, w_ref, mask_ref), refs[3 * S + 1 + has_mask :]


def _fwd_kernel(*refs, has_mask, lay, dt, eps, scale, ieee):
    S = len(lay[0])
    common, o_refs = _split_refs(refs, S, has_mask)
    _, _, _, vs, probs = _forward_tiles(*common, lay=lay, dt=dt, eps=eps, scale=scale, ieee=ieee)
    for r in range(S):
        o = functools.reduce(jnp.add, [_dot(probs[r][s], vs[s], dt, ieee=ieee) for s in range(S)])
        _store_rows(o_refs[r], 0, o, lay[0][r])


def _bwd_kernel(*refs, has_mask, lay, dt, eps, scale, ieee):
    sizes, pads, _, qk_norm = lay
    S = len(sizes)
    common, rest = _split_refs(refs, S, has_mask)
    _, cos_refs, sin_refs, w_ref, mask_ref = common
    do_refs, dx_refs, dw_ref = rest[:S], rest[S : 2 * S], rest[2 * S]
    raw, qs, ks, vs, probs = _forward_tiles(*common, lay=lay, dt=dt, eps=eps, scale=scale, ieee=ieee)
    dos = [_rows(do_refs[r], 0, sizes[r], pads[r]) for r in range(S)]
    dq = [jnp.zeros_like(q) for q in qs]
    dk = [jnp.zeros_like(k) for k in ks]
    dv = [jnp.zeros_like(v) for v in vs]
    for r in range(S):
        dps = [_dot(dos[r], vs[s], dt, True, ieee) for s in range(S)]
        delta = functools.reduce(
            jnp.add, [jnp.sum(probs[r][s] * dps[s], axis=1, keepdims=True) for s in range(S)]
        )
        for s in range(S):
            ds = probs[r][s] * (dps[s] - delta)
            if mask_ref is not None:  # a masked logit is a constant: no gradient to q or k
                allowed = _mask_block(mask_ref, lay, r, s)
                ds = jnp.where(allowed, ds, 0.0)
            dv[s] = dv[s] + _dot(probs[r][s].T, dos[r], dt, ieee=ieee)
            dq[r] = dq[r] + _dot(ds, ks[s], dt, ieee=ieee) * scale
            dk[s] = dk[s] + _dot(ds.T, qs[r], dt, ieee=ieee) * scale
    for s in range(S):
        n, p = sizes[s], pads[s]
        cos, sin = _table(cos_refs[s], n, p), _table(sin_refs[s], n, p)
        for j, g in enumerate((dq[s], dk[s])):
            g = _rotate(g, cos, -sin)  # RoPE is a rotation: its transpose turns back
            x = raw[s][j]
            if qk_norm:
                w = w_ref[s, j, :].astype(jnp.float32)[None, :]
                rs = jax.lax.rsqrt(jnp.mean(x * x, axis=1, keepdims=True) + eps)
                dw_ref[s, j, :] = jnp.sum(g * x * rs, axis=0)
                gw = g * w
                g = rs * gw - x * (rs * rs * rs) * jnp.mean(gw * x, axis=1, keepdims=True)
            else:
                dw_ref[s, j, :] = jnp.zeros((x.shape[1],), jnp.float32)
            _store_rows(dx_refs[s], j, g, n)
        _store_rows(dx_refs[s], 2, dv[s], n)


def _whole(shape):
    return pl.BlockSpec(shape, lambda b, h: (0,) * len(shape))


# Warps per Triton program, per kernel, read when a layout is first built (`_build` caches: to try
# others, set them and call `_build.cache_clear()` before tracing).
# Four: more warps per program slowed the large-batch forward and did not speed up the backward or
# the batch-1 kernel.
NUM_WARPS = {"joint_attention_fwd": 4, "joint_attention_bwd": 4}


def _call(kernel, grid, in_specs, out_specs, out_shape, interpret, name):
    params = None
    if not interpret:  # Triton's parameters also pick the Triton backend (not Mosaic GPU)
        params = plt.CompilerParams(num_warps=NUM_WARPS[name], num_stages=1)
    return pl.pallas_call(kernel, grid=grid, in_specs=in_specs, out_specs=out_specs, out_shape=out_shape,
                          interpret=interpret, compiler_params=params, name=name)  # fmt: skip


@functools.cache
def _build(sizes, n_heads, head_dim, dtype_name, qk_norm, mask_key, interpret, ieee):
    """The custom-VJP attention of one static layout: f(xs, w, coss, sins) -> per-stream outputs."""
    S, K, H = len(sizes), head_dim, n_heads
    dt = jnp.dtype(dtype_name)
    starts = tuple(int(x) for x in np.cumsum((0,) + sizes)[:-1])
    lay = (sizes, tuple(_pad(n) for n in sizes), starts, qk_norm)
    mask = None
    if mask_key is not None:  # onto the padded rows and columns of every stream
        full = np.frombuffer(mask_key[1], bool).reshape(mask_key[0])
        pstarts = np.cumsum((0,) + lay[1])[:-1]
        rows = np.concatenate([np.arange(n) + a for n, a in zip(sizes, starts, strict=True)])
        at = np.concatenate([np.arange(n) + a for n, a in zip(sizes, pstarts, strict=True)])
        mask = np.zeros((sum(lay[1]),) * 2, bool)
        mask[np.ix_(at, at)] = full[np.ix_(rows, rows)]
    kw = dict(lay=lay, dt=dt, eps=nn.NORM_EPS, scale=1.0 / math.sqrt(K), ieee=ieee, has_mask=mask is not None)
    per_head = lambda n, j: pl.BlockSpec((None, n, j, None, K), lambda b, h: (b, 0, 0, h, 0))  # noqa: E731

    def inputs(xs, w, coss, sins):
        """The kernels' common inputs: each stream's (N_s, 3, K) block of its (B, N_s, 3, H, K) view,
        the RoPE tables, the qk-norm weights (S, 2, K) and the mask (a constant)."""
        args = [*xs, *coss, *sins, w]
        specs = [per_head(n, 3) for n in sizes] + [_whole(a.shape) for a in args[S:]]
        if mask is not None:
            args.append(jnp.asarray(mask, jnp.int32))
            specs.append(_whole(mask.shape))
        return args, specs

    def forward(xs, w, coss, sins):
        args, specs = inputs(xs, w, coss, sins)
        B = xs[0].shape[0]
        o_shape = [jax.ShapeDtypeStruct((B, n, 1, H, K), dt) for n in sizes]
        call = _call(functools.partial(_fwd_kernel, **kw), (B, H), specs, [per_head(n, 1) for n in sizes],
                     o_shape, interpret, "joint_attention_fwd")  # fmt: skip
        return tuple(call(*args))

    @jax.custom_vjp
    def f(xs, w, coss, sins):
        return forward(xs, w, coss, sins)

    def f_fwd(xs, w, coss, sins):
        return forward(xs, w, coss, sins), (xs, w, coss, sins)

    def f_bwd(res, dos):
        xs, w, coss, sins = res
        args, specs = inputs(xs, w, coss, sins)
        B = xs[0].shape[0]
        dw_spec = pl.BlockSpec((None, None, S, 2, K), lambda b, h: (b, h, 0, 0, 0))
        out_shape = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in xs]
        out_shape.append(jax.ShapeDtypeStruct((B, H, S, 2, K), jnp.float32))
        call = _call(functools.partial(_bwd_kernel, **kw), (B, H), specs + [per_head(n, 1) for n in sizes],
                     [per_head(n, 3) for n in sizes] + [dw_spec], out_shape, interpret,
                     "joint_attention_bwd")  # fmt: skip
        *dxs, dw = call(*args, *[d.astype(dt) for d in dos])
        no_grad = lambda t: tuple(jnp.zeros_like(x) for x in t)  # noqa: E731  RoPE tables: constants
        return tuple(dxs), jnp.sum(dw, axis=(0, 1)).astype(w.dtype), no_grad(coss), no_grad(sins)

    f.defvjp(f_fwd, f_bwd)
    return f


def _pallas(qkvs, norms, ang_NxK2, mask, n_heads: int, interpret: bool):
    sizes = tuple(int(x.shape[1]) for x in qkvs)
    B, K = qkvs[0].shape[0], qkvs[0].shape[2] // (3 * n_heads)
    dt = qkvs[0].dtype
    if any(x.dtype != dt for x in qkvs):
        raise ValueError(f"streams' qkv dtypes differ: {[x.dtype for x in qkvs]}")
    xs = tuple(x.reshape(B, n, 3, n_heads, K) for x, n in zip(qkvs, sizes, strict=True))
    if norms is None:
        w = jnp.ones((len(sizes), 2, K), jnp.float32)
    else:
        w = jnp.stack(
            [jnp.stack([jnp.asarray(q, jnp.float32), jnp.asarray(k, jnp.float32)]) for q, k in norms]
        )
    ang = jax.lax.stop_gradient(jnp.asarray(ang_NxK2, jnp.float32))
    starts = np.cumsum((0,) + sizes)
    coss = tuple(jnp.cos(ang[a:b]) for a, b in zip(starts[:-1], starts[1:], strict=True))
    sins = tuple(jnp.sin(ang[a:b]) for a, b in zip(starts[:-1], starts[1:], strict=True))
    mask_key = None
    if mask is not None:
        m = np.asarray(mask, bool)
        if m.shape != (starts[-1],) * 2:
            raise ValueError(f"attention mask shape {m.shape}, expected {(starts[-1],) * 2}")
        mask_key = (m.shape, m.tobytes())
    f = _build(sizes, n_heads, K, dt.name, norms is not None, mask_key, bool(interpret), _full_precision())
    outs = f(xs, w, coss, sins)
    return tuple(o.reshape(B, n, n_heads * K) for o, n in zip(outs, sizes, strict=True))
