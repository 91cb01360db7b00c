"""Flow matching for both streams (paper Sec. III-E). The one statement of the convention:

    z_sigma = (1 - sigma) z0 + sigma eps,   eps ~ N(0, I),   sigma = 0 is data, sigma = 1 is noise;
    target  u = eps - z0 = d z_sigma / d sigma;  the model predicts v ~ u given z_sigma and sigma,
    and its flow-time inputs are sigma itself: t_a = sigma_A, t_v = sigma_V.

Training draws sigma = s r / (1 + (s - 1) r), r ~ U(0, 1), s = SHIFT = 5, which concentrates on high
noise, independently for the action (sigma_A) and the video (sigma_V) of every sample, so all
world-model / policy regimes are covered (UniDiffuser). The loss is L = L_action + lam * L_video with
each term the mean squared error over its elements (the paper's squared norm divided by the element
count, so ``lam`` weighs per-element errors). The action latent z0^A is the expert's free points in
fpjax.bernstein's normalized space; z0^V the future-depth latents (V_c stays clean).

Phase 1 (``action_loss=False``): no action labels; the action is pure noise at sigma_A = 1, the
constant t_a the Phase-1 mask relies on (fpjax.model). The previous-plan token is dropped to the null
embedding with probability ``p_drop_prev`` (0.2), classifier-free style.

Sampling integrates d z / d sigma = v with Euler steps on a static grid from sigma = 1 to 0,
z <- z + (sigma_next - sigma) v, default SAMPLE_STEPS = 3 steps on a uniform grid (SAMPLE_SHIFT = 1: with
3 steps the training shift would leave one big final step from 0.71 that lands between modes). A
trained run records its own (train.wam.WAMTrainConfig.sample_steps, sample_shift), and evaluation and
export read them from there. ``mode="full"`` denoises action and future video jointly;
``mode="frozen"`` holds the video latents at their initial noise with t_v = 1 and integrates the action
alone (the paper's depth-frozen ablation); its returned future latent is the one-step estimate
eps - v_V of the last evaluation. ``mode="video_first"`` (2 x steps evaluations) integrates the video
alone first with the action at t_a = 1, then the action with the imagined future held clean at
t_v = 0: the independent noise levels of training cover both regimes. The free points are
denormalized and completed to all 8 control points through fpjax.bernstein.

API:
    loss(params, cfg, key, batch, *, lam, mask_mode, action_loss, video_loss, p_drop_prev)
        -> (scalar, metrics); batch keys: cond_latent, future_latent, state_goal, speed_cmd,
        prev_ctrl, prev_valid, label_free (label_free only with action_loss)
    sample(params, cfg, key, *, cond_latent, state_goal, speed_cmd, prev_ctrl, prev_valid, steps,
        mode, shift, folded=None) -> {"free_norm", "free", "ctrl", "future_latent"}
    fold_schedule(params, cfg, steps, mode, shift) -> folded: the AdaLN modulations of every step of
        that static grid (fpjax.model.modulations at batch 1, stacked into an fpjax.packed.Packed),
        computed once per checkpoint; `sample` given them skips the time embeddings and AdaLN
        linears, with the same result.
    sampling_weights(params) -> the weights as `sample` reads them fastest, once per checkpoint:
        w1 and w3 joined (fpjax.model.inference_params) and packed into a few stacked arrays, so a
        jitted plan takes ~34 argument buffers instead of ~200 (each costs the runtime host work
        per call). `sample` takes either form.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fpjax import bernstein
from fpjax import model as M
from fpjax.base import geometry as geo
from fpjax.base.model_spec import MIN_SPEED_SCALE, SAMPLE_SHIFT, SAMPLE_STEPS, shift_sigma, sigma_grid
from fpjax.packed import Packed, unpacked

SHIFT = 5.0
P_DROP_PREV = 0.2
V_REF = 5.5  # m/s, the middle of the commanded speeds (3-8): weight 1 in `speed_weight`


def speed_weight(speed_B, power: float):
    """(max(v, MIN_SPEED_SCALE) / V_REF)^power per sample; power 0 gives ones."""
    v = jnp.maximum(jnp.asarray(speed_B, jnp.float32).reshape(-1), MIN_SPEED_SCALE)
    return (v / V_REF) ** power


def sample_sigma(key, shape, s: float = SHIFT):
    """Shifted-uniform noise levels."""
    return shift_sigma(jax.random.uniform(key, shape), s)


def _bcast(sigma_B, z):
    return jnp.reshape(sigma_B, sigma_B.shape + (1,) * (z.ndim - sigma_B.ndim))


def interpolate(z0, eps, sigma_B):
    """z_sigma = (1 - sigma) z0 + sigma eps with a per-sample sigma."""
    s = _bcast(sigma_B, z0)
    return (1.0 - s) * z0 + s * eps


def velocity_target(z0, eps):
    return eps - z0


def _conditioning(batch):
    return {k: batch[k] for k in ("cond_latent", "state_goal", "speed_cmd", "prev_ctrl")}


def _ego_state(state_goal):
    return state_goal[..., geo.P0], state_goal[..., geo.V0], state_goal[..., geo.A0]


def loss(
    params,
    cfg: M.ModelConfig,
    key,
    batch,
    *,
    lam: float = 1.0,
    mask_mode: str = "full",
    action_loss: bool = True,
    video_loss: bool = True,
    p_drop_prev: float = P_DROP_PREV,
    action_speed_power: float = 0.0,
    apply_fn=None,
):
    """L_action + lam * L_video for one batch; flags and mask are static. Returns (loss, metrics).

    ``action_speed_power`` p weighs each sample's action error by (max(v, 1) / V_REF)^p: the latent
    is the offsets over L = v T, so equal latent errors are p = 2's equal errors in metres (a fast
    sample's latent error costs proportionally more clearance). The metric ``loss_action`` stays
    the unweighted mean."""
    apply_fn = M.apply if apply_fn is None else apply_fn
    k_sa, k_sv, k_ea, k_ev, k_drop = jax.random.split(key, 5)
    B = batch["state_goal"].shape[0]
    eps_a = jax.random.normal(k_ea, (B, M.N_FREE, 3))
    if action_loss:
        p0, v0, a0 = _ego_state(batch["state_goal"])
        z0_a = bernstein.normalize(
            batch["label_free"], p0, v0, a0, batch["speed_cmd"], cfg.horizon_s, cfg.action_scales()
        )
        sigma_a = sample_sigma(k_sa, (B,))
    else:
        z0_a, sigma_a = jnp.zeros_like(eps_a), jnp.ones((B,))
    keep_prev = jax.random.uniform(k_drop, (B,)) >= p_drop_prev
    inputs = dict(
        _conditioning(batch),
        prev_use=jnp.logical_and(batch["prev_valid"], keep_prev),
        noisy_action=interpolate(z0_a, eps_a, sigma_a),
        t_action=sigma_a,
        noisy_video=None,
        t_video=None,
    )
    if cfg.video:
        z0_v = batch["future_latent"]
        eps_v = jax.random.normal(k_ev, z0_v.shape, z0_v.dtype)
        sigma_v = sample_sigma(k_sv, (B,))
        inputs.update(noisy_video=interpolate(z0_v, eps_v, sigma_v), t_video=sigma_v)
    v_video, v_action = apply_fn(params, cfg, **inputs, mask_mode=mask_mode)

    total, metrics = jnp.zeros((), jnp.float32), {}
    if action_loss:
        err_B = jnp.mean(jnp.square(v_action.astype(jnp.float32) - velocity_target(z0_a, eps_a)), axis=(1, 2))
        l_a = jnp.mean(err_B)
        w_B = speed_weight(batch["speed_cmd"], action_speed_power)
        total, metrics["loss_action"] = total + jnp.mean(w_B * err_B), l_a
    if cfg.video and video_loss:
        l_v = jnp.mean(jnp.square(v_video.astype(jnp.float32) - velocity_target(z0_v, eps_v)))
        total, metrics["loss_video"] = total + lam * l_v, l_v
    metrics["loss"] = total
    return total, metrics


SAMPLE_MODES = ("full", "frozen", "video_first")


def _step_times(steps: int, mode: str, shift: float):
    """(t_a, t_v, action step, video step) of every model evaluation of the static grid."""
    if mode not in SAMPLE_MODES:
        raise ValueError(f"unknown sampler mode {mode!r}; choose from {SAMPLE_MODES}")
    grid = sigma_grid(steps, shift)
    g = [(float(grid[i]), float(grid[i + 1] - grid[i])) for i in range(steps)]
    if mode == "full":
        return [(sig, sig, d, d) for sig, d in g]
    if mode == "frozen":
        return [(sig, 1.0, d, 0.0) for sig, d in g]
    return [(1.0, sig, 0.0, d) for sig, d in g] + [(sig, 0.0, d, 0.0) for sig, d in g]


def fold_schedule(
    params, cfg: M.ModelConfig, steps: int = SAMPLE_STEPS, mode: str = "full", shift: float = SAMPLE_SHIFT
):
    """The per-step AdaLN modulations of `sample`'s grid, batch 1 (they broadcast over any batch),
    as a `Packed` tuple of steps: a few stacked arrays rather than hundreds of (1, D) leaves, each of
    which a jitted call would take as its own argument buffer."""
    return Packed.pack(
        tuple(
            M.modulations(params, cfg, jnp.full((1,), t_v), jnp.full((1,), t_a))
            for t_a, t_v, _, _ in _step_times(steps, mode, shift)
        )
    )


def sampling_weights(params) -> Packed:
    """`params` for `sample`, joined and packed once per checkpoint (see the module docstring)."""
    return Packed.pack(M.inference_params(params))


def sample(
    params,
    cfg: M.ModelConfig,
    key,
    *,
    cond_latent,
    state_goal,
    speed_cmd,
    prev_ctrl,
    prev_valid,
    steps: int = SAMPLE_STEPS,
    mode: str = "full",
    shift: float = SAMPLE_SHIFT,
    apply_fn=None,
    folded=None,
):
    """Euler sampler (static ``steps``, ``mode`` and ``shift``); see the module docstring.
    ``folded``: `fold_schedule(params, cfg, steps, mode, shift)`, computed beforehand."""
    times = _step_times(steps, mode, shift)
    params, folded = unpacked(params), unpacked(folded)
    if folded is not None and len(folded) != len(times):
        n = len(times)
        raise ValueError(f"folded holds {len(folded)} evaluations' modulations, the sampler takes {n}")
    apply_fn = M.apply if apply_fn is None else apply_fn
    B = state_goal.shape[0]
    k_a, k_v = jax.random.split(key)
    z_a = jax.random.normal(k_a, (B, M.N_FREE, 3))
    z_v = None
    if cfg.video:
        h, w = cfg.latent_hw
        z_v = jax.random.normal(k_v, (B, cfg.future_frames, h, w, cfg.latent_channels))
    eps_v = z_v
    cond = dict(cond_latent=cond_latent, state_goal=state_goal, speed_cmd=speed_cmd, prev_ctrl=prev_ctrl)
    v_v = None
    for i, (t_a, t_v, d_a, d_v) in enumerate(times):
        extra = {} if folded is None else {"mods": folded[i]}
        v_v, v_a = apply_fn(
            params,
            cfg,
            **cond,
            prev_use=prev_valid,
            noisy_video=z_v,
            t_video=jnp.full((B,), t_v),
            noisy_action=z_a,
            t_action=jnp.full((B,), t_a),
            mask_mode="full",
            **extra,
        )
        if d_a:
            z_a = z_a + d_a * v_a
        if cfg.video and d_v:
            z_v = z_v + d_v * v_v
    if cfg.video and mode == "frozen":
        z_v = eps_v - v_v  # one-step clean estimate at sigma_V = 1, for diagnostics only
    p0, v0, a0 = _ego_state(state_goal)
    free = bernstein.denormalize(z_a, p0, v0, a0, speed_cmd, cfg.horizon_s, cfg.action_scales())
    return {
        "free_norm": z_a,
        "free": free,
        "ctrl": bernstein.full_points(p0, v0, a0, free, cfg.horizon_s),
        "future_latent": z_v,
    }
