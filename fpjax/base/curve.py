"""The degree-7 Bernstein curve in numpy, float64: the host-side twin of fpjax.bernstein.

Used where JAX is absent or unwanted (the onboard runtime, the shard writer). Derivatives are
Bernstein polynomials of the differenced control points. Shapes as in fpjax.bernstein.
"""

from __future__ import annotations

from math import comb

import numpy as np

from fpjax.base.model_spec import HORIZON_S

_FALLING = {0: 1.0, 1: 7.0, 2: 42.0, 3: 210.0}  # 7! / (7 - r)!


def constrained_points(p0_x3, v0_x3, a0_x3, T: float = HORIZON_S):
    """b0 = p0, b1 = b0 + T/7 v0, b2 = 2 b1 - b0 + T^2/42 a0 (paper eq. 4) -> (..., 3, 3)."""
    b0 = np.asarray(p0_x3, np.float64)
    b1 = b0 + T / 7.0 * np.asarray(v0_x3, np.float64)
    b2 = 2.0 * b1 - b0 + T * T / 42.0 * np.asarray(a0_x3, np.float64)
    return np.stack([b0, b1, b2], -2)


def full_points(p0_x3, v0_x3, a0_x3, free_5x3, T: float = HORIZON_S):
    """The eight control points: the constrained three, then the five free ones -> (..., 8, 3)."""
    free = np.asarray(free_5x3, np.float64)
    fixed = np.broadcast_to(constrained_points(p0_x3, v0_x3, a0_x3, T), free.shape[:-2] + (3, 3))
    return np.concatenate([fixed, free], -2)


def derivative(ctrl_8x3, t_N, order: int, T: float = HORIZON_S):
    """d^order p / dt^order at times t (s, clipped to [0, T]): (..., 8, 3), (N,) -> (..., N, 3)."""
    if order not in _FALLING:
        raise ValueError(f"order must be 0..3 (position..jerk), got {order}")
    d = np.asarray(ctrl_8x3, np.float64)
    for _ in range(order):
        d = d[..., 1:, :] - d[..., :-1, :]
    n = d.shape[-2] - 1
    u = np.clip(np.atleast_1d(np.asarray(t_N, np.float64)), 0.0, T)[:, None] / T
    k = np.arange(n + 1)
    basis = np.array([comb(n, int(i)) for i in k]) * u**k * (1.0 - u) ** (n - k)
    return _FALLING[order] / T**order * np.einsum("nk,...kd->...nd", basis, d)
