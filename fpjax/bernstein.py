"""Degree-7 Bernstein action space (paper Sec. III-C).

A trajectory over the horizon T is p(t) = sum_k b_k B_{k,7}(t / T) with eight control points b_k in R^3.
The first three are fixed by the state at t = 0 (paper eq. 4):

    b0 = p0,   b1 = b0 + T/7 v0,   b2 = 2 b1 - b0 + T^2/42 a0,

and the model predicts the five free points b3..b7. Derivatives are Bernstein polynomials of the
differenced control points, so velocity, acceleration and jerk are closed form.

Normalized Bernstein space (the model's action latent z^A, 5x3). The reference curve c keeps the
constrained start (c_0..c_2 = b0..b2, so it begins with p0, v0, a0) and then holds the current velocity:

    c_k = p0 + (k/7) T v0 + (m (m-1) / 84) T^2 a0 ,   m = min(k, 2),   k = 0..7,

so its acceleration returns to zero and it ends at velocity v0. With the length scale
L = max(speed, 1 m/s) * T (the distance flown at the commanded speed over the horizon) and the model's
``action_scale`` s (fpjax.base.model_spec.ACTION_SCALE: the expert's offsets over L have an RMS of about
s, so z has about the unit scale of the flow's noise),

    normalize:    z_k = (b_k - c_k) / (s L)          k = 3..7
    denormalize:  b_k = c_k + s L z_k ,

an affine bijection for every state. z = 0 means "absorb the current acceleration and hold the current
velocity": a neutral prediction never feeds back into ever larger accelerations across replans (an
offset from the constant-acceleration extrapolation would, since its z = 0 keeps accelerating).

Shapes: leading batch dims `...` are free everywhere; `_x3` is a 3-vector, `ctrl_8x3` all control points,
`free_5x3` the free points b3..b7, `t_N` sample times in seconds.

Every contraction here passes ``precision=HIGHEST``: on an Ampere or Hopper GPU a float32 dot at the
default precision rounds its inputs to TF32 (10 mantissa bits), centimetres of error on a 40 m route.
"""

from __future__ import annotations

from math import comb

import jax
import jax.numpy as jnp
import numpy as np

from fpjax.base.model_spec import DEGREE, HORIZON_S, MIN_SPEED_SCALE

HIGHEST = jax.lax.Precision.HIGHEST  # true float32 dots on every device (module docstring)
NUM_POINTS = DEGREE + 1
NUM_FIXED = 3
NUM_FREE = NUM_POINTS - NUM_FIXED


def basis(u, degree: int = DEGREE):
    """Bernstein basis B_{k,n}(u) for k = 0..n; u of shape (N,) or scalar -> (..., n+1)."""
    u = jnp.asarray(u)
    if not jnp.issubdtype(u.dtype, jnp.floating):
        u = u.astype(jnp.result_type(float))
    k = np.arange(degree + 1)
    binom = jnp.asarray([comb(degree, int(i)) for i in k], u.dtype)
    u_ = u[..., None]
    # jnp.power(0, 0) is 1, so the end points are exact.
    return binom * jnp.power(u_, k) * jnp.power(1.0 - u_, degree - k)


def constrained_points(p0_x3, v0_x3, a0_x3, horizon_s=HORIZON_S):
    """b0, b1, b2 from (p0, v0, a0, T) exactly as the paper writes them -> (..., 3, 3)."""
    p0_x3, v0_x3, a0_x3 = jnp.asarray(p0_x3), jnp.asarray(v0_x3), jnp.asarray(a0_x3)
    T = horizon_s
    b0 = p0_x3
    b1 = b0 + T / 7.0 * v0_x3
    b2 = 2.0 * b1 - b0 + T * T / 42.0 * a0_x3
    return jnp.stack([b0, b1, b2], axis=-2)


def full_points(p0_x3, v0_x3, a0_x3, free_5x3, horizon_s=HORIZON_S):
    """All eight control points: the constrained three followed by the five free ones -> (..., 8, 3)."""
    fixed_3x3 = constrained_points(p0_x3, v0_x3, a0_x3, horizon_s)
    free_5x3 = jnp.asarray(free_5x3)
    fixed_3x3 = jnp.broadcast_to(fixed_3x3, free_5x3.shape[:-2] + (3, 3))
    return jnp.concatenate([fixed_3x3, free_5x3], axis=-2)


def _difference(ctrl_Kx3, order: int):
    for _ in range(order):
        ctrl_Kx3 = ctrl_Kx3[..., 1:, :] - ctrl_Kx3[..., :-1, :]
    return ctrl_Kx3


def derivative(ctrl_8x3, t, order: int, horizon_s=HORIZON_S):
    """d^order p / dt^order at times t (seconds): (..., 8, 3), (N,) -> (..., N, 3); scalar t -> (..., 3)."""
    ctrl_8x3 = jnp.asarray(ctrl_8x3)
    n = ctrl_8x3.shape[-2] - 1
    if not 0 <= order <= n:
        raise ValueError(f"derivative order must be in [0, {n}], got {order}")
    t = jnp.asarray(t, ctrl_8x3.dtype)
    scalar = t.ndim == 0
    t_N = jnp.atleast_1d(t)
    # n! / (n - order)! / T^order, e.g. 7/T, 42/T^2, 210/T^3 for degree 7.
    falling = float(np.prod(np.arange(n - order + 1, n + 1))) if order else 1.0
    coef = falling / horizon_s**order
    diff_Kx3 = _difference(ctrl_8x3, order)
    B_NxK = basis(t_N / horizon_s, n - order)
    out_Nx3 = coef * jnp.einsum("nk,...kd->...nd", B_NxK, diff_Kx3, precision=HIGHEST)
    return out_Nx3[..., 0, :] if scalar else out_Nx3


def position(ctrl_8x3, t, horizon_s=HORIZON_S):
    return derivative(ctrl_8x3, t, 0, horizon_s)


def velocity(ctrl_8x3, t, horizon_s=HORIZON_S):
    return derivative(ctrl_8x3, t, 1, horizon_s)


def acceleration(ctrl_8x3, t, horizon_s=HORIZON_S):
    return derivative(ctrl_8x3, t, 2, horizon_s)


def jerk(ctrl_8x3, t, horizon_s=HORIZON_S):
    return derivative(ctrl_8x3, t, 3, horizon_s)


def reference_points(p0_x3, v0_x3, a0_x3, horizon_s=HORIZON_S):
    """Control points c_0..c_7 of the normalization's reference curve (module docstring) -> (..., 8, 3)."""
    dtype = jnp.result_type(p0_x3, float)
    k = jnp.arange(NUM_POINTS, dtype=dtype)[:, None]
    m = jnp.minimum(k, 2.0)
    T = horizon_s
    p0, v0, a0 = (jnp.asarray(x)[..., None, :] for x in (p0_x3, v0_x3, a0_x3))
    return p0 + (k / 7.0) * T * v0 + (m * (m - 1.0) / 84.0) * T * T * a0


def length_scale(speed, horizon_s=HORIZON_S, scale=1.0):
    """s L = scale * max(speed, 1 m/s) * T, broadcast to (..., 1, 1) for the 5x3 latent; ``scale`` a
    number or a (5, 3) array (ModelConfig.action_scales: one per element, giving (..., 5, 3))."""
    speed = jnp.asarray(speed)
    return jnp.asarray(scale) * (jnp.maximum(speed, MIN_SPEED_SCALE) * horizon_s)[..., None, None]


def normalize(free_5x3, p0_x3, v0_x3, a0_x3, speed, horizon_s=HORIZON_S, scale=1.0):
    """Free points b3..b7 (metres) -> normalized latent z (see module docstring); ``scale``: the
    model's action_scale s."""
    c_5x3 = reference_points(p0_x3, v0_x3, a0_x3, horizon_s)[..., NUM_FIXED:, :]
    return (jnp.asarray(free_5x3) - c_5x3) / length_scale(speed, horizon_s, scale)


def denormalize(z_5x3, p0_x3, v0_x3, a0_x3, speed, horizon_s=HORIZON_S, scale=1.0):
    """Normalized latent z -> free points b3..b7 in metres; exact inverse of `normalize`."""
    c_5x3 = reference_points(p0_x3, v0_x3, a0_x3, horizon_s)[..., NUM_FIXED:, :]
    return c_5x3 + length_scale(speed, horizon_s, scale) * jnp.asarray(z_5x3)


def transform_points(ctrl_Kx3, R_3x3, t_3):
    """Control points under the rigid map p' = R p + t. A Bernstein curve is affine invariant, so the
    mapped points describe exactly the mapped curve."""
    return (
        jnp.einsum("...ij,...kj->...ki", R_3x3, ctrl_Kx3, precision=HIGHEST) + jnp.asarray(t_3)[..., None, :]
    )


def yaw_rotation(yaw):
    """Rotation about +z by yaw -> (..., 3, 3)."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack([jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1), jnp.stack([z, z, o], -1)], -2)


def to_ego_frame(ctrl_Kx3, origin_x3, yaw):
    """World-frame points -> the ego frame anchored at `origin` with heading `yaw` (DESIGN.md)."""
    R_wb = yaw_rotation(yaw)
    R_bw = jnp.swapaxes(R_wb, -1, -2)
    return transform_points(
        ctrl_Kx3, R_bw, -jnp.einsum("...ij,...j->...i", R_bw, origin_x3, precision=HIGHEST)
    )


def fit_free_points(t_N, path_Nx3, p0_x3, v0_x3, a0_x3, horizon_s=HORIZON_S, weights_N=None):
    """Least-squares b3..b7 of a sampled path under the three start constraints.

    Minimises sum_i w_i |p(t_i) - path_i|^2 over the free points with b0..b2 fixed by (p0, v0, a0).
    Needs at least five distinct sample times in (0, T]. -> (..., 5, 3).
    """
    t_N = jnp.asarray(t_N)
    path_Nx3 = jnp.asarray(path_Nx3)
    B_NxK = basis(t_N / horizon_s, DEGREE).astype(path_Nx3.dtype)
    if t_N.ndim == 1:
        B_NxK = jnp.broadcast_to(B_NxK, path_Nx3.shape[:-1] + (NUM_POINTS,))
    fixed_3x3 = constrained_points(p0_x3, v0_x3, a0_x3, horizon_s)
    resid_Nx3 = path_Nx3 - jnp.einsum(
        "...nk,...kd->...nd", B_NxK[..., :NUM_FIXED], fixed_3x3, precision=HIGHEST
    )
    A_Nx5 = B_NxK[..., NUM_FIXED:]
    w_N = jnp.ones(A_Nx5.shape[:-1], A_Nx5.dtype) if weights_N is None else jnp.asarray(weights_N)
    gram_5x5 = jnp.einsum("...ni,...n,...nj->...ij", A_Nx5, w_N, A_Nx5, precision=HIGHEST)
    rhs_5x3 = jnp.einsum("...ni,...n,...nd->...id", A_Nx5, w_N, resid_Nx3, precision=HIGHEST)
    return jnp.linalg.solve(gram_5x5, rhs_5x3)
