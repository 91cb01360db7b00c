"""AdamW with warmup-cosine schedule, global-norm clipping and parameter EMA, in plain JAX.

One update, for the t-th step (t = 1, 2, ...; ``lr_t = learning_rate(t - 1, cfg, total_steps)``)::

    g      = grads * min(1, clip_norm / (||grads||_2 + 1e-6))    # global norm over all leaves
    m      = b1 * m + (1 - b1) * g
    v      = b2 * v + (1 - b2) * g**2
    p      = p * (1 - lr_t * weight_decay * mask)                 # decoupled, mask = ndim >= 2
    p      = p - (lr_t / (1 - b1**t)) * m / (sqrt(v) / sqrt(1 - b2**t) + eps)
    ema    = d_t * ema + (1 - d_t) * p
    d_t    = ema_decay, or min(ema_decay, (1 + t) / (10 + t)) with ema_warmup

This is ``torch.optim.AdamW`` step for step (same eps placement, same clip formula as
``torch.nn.utils.clip_grad_norm_``). Hyper-parameters live in a frozen, hashable
``OptimConfig``, so ``jax.jit(update, static_argnames="cfg")`` works. The schedule's length
``total_steps`` is not one of them: it is the run's length (train.loop passes ``loop.steps``), so
it has one home and cannot disagree with it.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

PyTree = Any

# torch.nn.utils.clip_grad_norm_ adds this to the norm; kept so the two agree to float rounding.
_CLIP_EPS = 1e-6


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """Hyper-parameters of AdamW, its learning-rate schedule, clipping and EMA."""

    lr: float = 3e-4  # peak learning rate, reached at the end of warmup
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    weight_decay: float = 0.01  # applied only to leaves with ndim >= 2
    warmup_steps: int = 1000  # the cosine then runs to the run's last step (update's total_steps)
    # The warmup is at most this fraction of the schedule's length: a time cap that shortens the run
    # (train.loop refits total_steps to it) shortens the warmup with it instead of ending mid-ramp.
    warmup_frac: float = 1.0
    final_lr_frac: float = 0.1  # floor of the cosine, as a fraction of lr
    clip_norm: float | None = 1.0  # None or <= 0 disables clipping
    ema_decay: float = 0.999
    ema_warmup: bool = True  # ramp the decay up as (1 + t) / (10 + t), capped at ema_decay
    skip_nonfinite: bool = True  # a NaN/inf gradient leaves params and moments untouched

    def __post_init__(self):
        checks = {
            "lr must be >= 0": self.lr >= 0,
            "b1 must be in [0, 1)": 0 <= self.b1 < 1,
            "b2 must be in [0, 1)": 0 <= self.b2 < 1,
            "eps must be > 0": self.eps > 0,
            "weight_decay must be >= 0": self.weight_decay >= 0,
            "warmup_steps must be >= 0": self.warmup_steps >= 0,
            "warmup_frac must be in (0, 1]": 0 < self.warmup_frac <= 1,
            "final_lr_frac must be in [0, 1]": 0 <= self.final_lr_frac <= 1,
            "ema_decay must be in [0, 1]": 0 <= self.ema_decay <= 1,
        }
        failed = [msg for msg, ok in checks.items() if not ok]
        if failed:
            raise ValueError("invalid OptimConfig: " + "; ".join(failed))


class OptState(NamedTuple):
    """Optimizer state: a pytree, so it jits, shards and checkpoints like the params."""

    step: jax.Array  # int32 scalar: number of updates applied so far
    mu: PyTree  # first moment, float32, same tree as params
    nu: PyTree  # second moment, float32
    ema: PyTree  # exponential moving average of params, params' dtype


def decay_mask(params: PyTree) -> PyTree:
    """Tree of bools: True where weight decay applies (matrices and up, not biases/norm gains)."""
    return jax.tree.map(lambda p: jnp.ndim(p) >= 2, params)


def learning_rate(step, cfg: OptimConfig, total_steps) -> jax.Array:
    """Learning rate of the update with 0-based index ``step`` in a run of ``total_steps`` updates.

    Linear warmup ``lr * (step + 1) / W`` over ``W = min(warmup_steps, ceil(warmup_frac *
    total_steps))`` updates (so the first update is not wasted on lr = 0), then cosine from ``lr``
    down to ``lr * final_lr_frac`` at ``total_steps``; the lr stays at the floor afterwards.
    ``total_steps`` may be traced.
    """
    step = jnp.asarray(step, jnp.float32)
    total = jnp.asarray(total_steps, jnp.float32)
    warm = jnp.minimum(float(cfg.warmup_steps), jnp.ceil(cfg.warmup_frac * total))
    warmup = cfg.lr * jnp.minimum(step + 1.0, jnp.maximum(warm, 1.0)) / jnp.maximum(warm, 1.0)
    span = jnp.maximum(total - warm, 1.0)
    progress = jnp.clip((step - warm) / span, 0.0, 1.0)
    frac = cfg.final_lr_frac + (1.0 - cfg.final_lr_frac) * 0.5 * (1.0 + jnp.cos(math.pi * progress))
    return jnp.where(step < warm, warmup, cfg.lr * frac)


def ema_decay_at(step, cfg: OptimConfig) -> jax.Array:
    """EMA decay used after ``step`` updates (1-based count of the update just applied)."""
    if not cfg.ema_warmup:
        return jnp.asarray(cfg.ema_decay, jnp.float32)
    t = jnp.asarray(step, jnp.float32)
    return jnp.minimum(cfg.ema_decay, (1.0 + t) / (10.0 + t))


def global_norm(tree: PyTree) -> jax.Array:
    """L2 norm of all leaves together, accumulated in float32. Finite gradients whose squares
    overflow float32 (entries past ~1.8e19, or many past 1e17) still get their finite norm, from the
    leaves scaled by their largest entry (computed only then): the spike is clipped, not skipped as
    non-finite. Only a NaN or infinite entry gives a non-finite norm."""
    leaves = [x.astype(jnp.float32) for x in jax.tree.leaves(tree)]
    if not leaves:
        return jnp.zeros((), jnp.float32)
    sq = sum(jnp.sum(jnp.square(x)) for x in leaves)

    def rescaled():
        big = functools.reduce(jnp.maximum, [jnp.max(jnp.abs(x)) for x in leaves])
        scale = jnp.where((big > 0) & jnp.isfinite(big), big, 1.0)
        return big * jnp.sqrt(sum(jnp.sum(jnp.square(x / scale)) for x in leaves))

    return jax.lax.cond(jnp.isfinite(sq), lambda: jnp.sqrt(sq), rescaled)


def clip_by_global_norm(grads: PyTree, max_norm: float | None) -> tuple[PyTree, jax.Array]:
    """Scale ``grads`` so their global norm is at most ``max_norm``; returns (grads, norm)."""
    norm = global_norm(grads)
    if max_norm is None or max_norm <= 0:
        return grads, norm
    scale = jnp.minimum(1.0, max_norm / (norm + _CLIP_EPS))
    return jax.tree.map(lambda g: (g.astype(jnp.float32) * scale).astype(g.dtype), grads), norm


def init(params: PyTree, cfg: OptimConfig) -> OptState:
    """Zero moments, EMA equal to the initial params."""
    del cfg  # the state layout does not depend on hyper-parameters; kept for a uniform API
    zeros = jax.tree.map(lambda p: jnp.zeros(jnp.shape(p), jnp.float32), params)
    return OptState(
        step=jnp.zeros((), jnp.int32),
        mu=zeros,
        nu=jax.tree.map(jnp.copy, zeros),
        # A copy, not an alias: donating params to jit must not also donate the EMA buffers.
        ema=jax.tree.map(lambda p: jnp.array(p, copy=True), params),
    )


def update(
    grads: PyTree,
    state: OptState,
    params: PyTree,
    cfg: OptimConfig,
    total_steps,
    ok=None,
    decay: PyTree | None = None,
) -> tuple[PyTree, OptState, dict[str, jax.Array]]:
    """One AdamW step of a run of ``total_steps`` (the schedule's length, see `learning_rate`).
    Returns (new_params, new_state, metrics with grad_norm, lr, skipped).

    The step is skipped (params, moments, EMA and step count untouched) where ``ok``, a boolean
    scalar, is False, or, with ``cfg.skip_nonfinite``, where the gradient norm is not finite. The
    choice is made element-wise inside each leaf's update (one guard for a caller that has its own
    reasons to skip, e.g. the train loop's non-finite loss, instead of a second pass over the trees).
    ``decay`` (default `decay_mask(params)`) holds, per leaf, a bool or a bool array of the leaf's
    shape: where weight decay applies (fpjax.flat's buffers mix decayed and undecayed elements).
    """
    grads, grad_norm = clip_by_global_norm(grads, cfg.clip_norm)
    guard = ok
    if cfg.skip_nonfinite:
        # One bad batch (NaN loss) would otherwise poison the moments for good; skip it instead.
        finite = jnp.isfinite(grad_norm)
        guard = finite if guard is None else jnp.logical_and(guard, finite)
    t = state.step + 1
    tf = t.astype(jnp.float32)
    lr = learning_rate(state.step, cfg, total_steps)
    # Bias corrections folded into two scalars, in the order torch applies them.
    step_size = lr / (1.0 - cfg.b1**tf)
    bc2_sqrt = jnp.sqrt(1.0 - cfg.b2**tf)
    wd_rate = lr * cfg.weight_decay
    ema_d = ema_decay_at(t, cfg)

    def leaf(g, m, v, p, e, wd):
        g32 = g.astype(jnp.float32)
        m_new = cfg.b1 * m + (1.0 - cfg.b1) * g32
        v_new = cfg.b2 * v + (1.0 - cfg.b2) * jnp.square(g32)
        p32 = p.astype(jnp.float32)
        if isinstance(wd, bool | np.bool_):
            p32 = p32 * (1.0 - wd_rate) if wd else p32
        else:
            p32 = p32 * jnp.where(wd, 1.0 - wd_rate, 1.0)
        p32 = p32 - step_size * m_new / (jnp.sqrt(v_new) / bc2_sqrt + cfg.eps)
        p_new = p32.astype(p.dtype)
        e_new = (ema_d * e.astype(jnp.float32) + (1.0 - ema_d) * p_new.astype(jnp.float32)).astype(e.dtype)
        out = (p_new, m_new, v_new, e_new)
        if guard is None:
            return out
        return tuple(jnp.where(guard, new, old) for new, old in zip(out, (p, m, v, e), strict=True))

    treedef = jax.tree.structure(params)
    flat = [
        leaf(*args)
        for args in zip(
            treedef.flatten_up_to(grads),
            treedef.flatten_up_to(state.mu),
            treedef.flatten_up_to(state.nu),
            treedef.flatten_up_to(params),
            treedef.flatten_up_to(state.ema),
            treedef.flatten_up_to(decay_mask(params) if decay is None else decay),
            strict=True,
        )
    ]
    new_params, mu, nu, ema = (treedef.unflatten([f[i] for f in flat]) for i in range(4))
    if guard is None:
        skipped = jnp.zeros((), bool)
    else:
        t = jnp.where(guard, t, state.step)
        skipped = jnp.logical_not(guard)
    new_state = OptState(step=t, mu=mu, nu=nu, ema=ema)
    metrics = {"grad_norm": grad_norm, "lr": lr, "skipped": skipped}
    return new_params, new_state, metrics


def ema_params(state: OptState) -> PyTree:
    """The EMA weights (evaluate and export these, train the raw ones)."""
    return state.ema
