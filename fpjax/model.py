"""The dual-stream mixture-of-transformers of FlowPilot (paper Sec. III-B, Fig. 2).

Tokens, in the joint attention order (static slices, see ``layout``):

    video stream   V_c  conditioning-frame latent, clean, patchified     (gh * gw tokens, t = 0)
                   V    future latents, noisy, patchified                (F * gh * gw tokens, t = 1..F)
    action stream  P    state-goal vector s (25)                          1 token
                   S    commanded speed c                                 1 token
                   T_p  previous plan, 8 control points in the body frame 1 token, or the learned
                        null embedding where ``prev_use`` is False (no plan, or the p = 0.2 training drop)
                   A    the five noisy normalized free control points     5 tokens
                   R    register tokens                                   n_registers

Video tokens carry 3-D RoPE over (t, h, w) in patch units; action tokens sit at position 0 (identity
rotation) and are told apart by their own embeddings. Each layer applies, per stream, AdaLN-Zero
modulation by the stream's flow-time embedding (t_v for video, t_a for action), its own QKV and output
projections and FFN; the two streams meet in one joint attention. The heads of both streams share the
attention width n_heads * head_dim, while the stream widths d_video, d_action may differ.

Attention masks (True = may attend):
    "full"    all tokens attend to all (Phase 2, inference).
    "phase1"  V_c, V and P attend only among themselves; S, T_p, A and R are invisible to them (Phase 1).
              S, T_p, A, R rows stay unrestricted: their outputs are unused there. P is modulated by
              t_a, so Phase 1 passes a constant t_a (the flow module uses 1: the action is pure noise).

Variants: ``ModelConfig(video=False)`` is the paper's action-only model: no future-depth stream and no
video weights; V_c tokens are embedded into and processed by the action stream; v_video is None.
Depth-frozen inference is a sampler mode (fpjax.flow): V held at noise with t_v = 1.

Conditioning comes in SI units, exactly as DESIGN.md's training sample, and is scaled here
(``normalize_conditioning``), so the exported model carries it too. The state-goal vector uses fixed
scales (STATE_SCALE: 10 m, 10 m/s, 10 m/s^2, 10 m/s^3; the goal position then clipped to norm GOAL_CLIP,
so a far goal reads "far in that direction"), never the commanded speed: P is visible in Phase 1, where
the speed must stay hidden from the world tokens. Speed is divided by SPEED_SCALE; the previous plan
becomes its offset from the current state's reference curve over L = max(speed, 1 m/s) * T,
like the action latent (fpjax.bernstein). Latents (V_c, V) are taken as given: standardise them per
channel first (fpjax.vae.latent_stats, fpjax.vae.standardize).

API:
    init(key, cfg) -> params
    apply(params, cfg, *, cond_latent, noisy_video, t_video, state_goal, speed_cmd, prev_ctrl,
          prev_use, noisy_action, t_action, mask_mode="full", mods=None) -> (v_video | None, v_action)
    modulations(params, cfg, t_video, t_action) -> every AdaLN output (precomputable for fixed times)
    attention_mask(cfg, mode) -> bool (N, N) numpy, layout(cfg) -> {name: slice}
Costs live in fpjax.model_cost; presets in PRESETS.

Shape legend: B batch, F future latent frames, h, w latent grid, C latent channels, N joint tokens,
D stream width, gh = h / ph, gw = w / pw patch grid.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from fpjax import attention as att
from fpjax import bernstein, nn, statevec
from fpjax import joint_attention as ja

# The configs, presets, constants and token layout live in the JAX-free fpjax.base.model_spec, which the
# onboard exporter reads too; this module re-exports what its callers use under their names here.
from fpjax.base.model_spec import (  # noqa: F401
    GOAL_CLIP,
    N_FREE,
    N_PREV,
    SPEED_SCALE,
    STATE_DIM,
    STATE_SCALE,
    ModelConfig,
    attention_mask,
    layout,
    positions,
)
from fpjax.base.model_spec import MODEL_PRESETS as PRESETS  # noqa: F401


def patchify(cfg: ModelConfig, z_BxTxhxwxC):
    """(B, T, h, w, C) -> (B, T * gh * gw, ph * pw * C), tokens t-major then h, w."""
    B, T, h, w, C = z_BxTxhxwxC.shape
    (ph, pw), (gh, gw) = cfg.patch, cfg.grid
    z = z_BxTxhxwxC.reshape(B, T, gh, ph, gw, pw, C).transpose(0, 1, 2, 4, 3, 5, 6)
    return z.reshape(B, T * gh * gw, ph * pw * C)


def unpatchify(cfg: ModelConfig, x_BxNxP, n_frames: int):
    """Inverse of ``patchify``."""
    B = x_BxNxP.shape[0]
    (ph, pw), (gh, gw) = cfg.patch, cfg.grid
    z = x_BxNxP.reshape(B, n_frames, gh, gw, ph, pw, cfg.latent_channels)
    return z.transpose(0, 1, 2, 4, 3, 5, 6).reshape(B, n_frames, gh * ph, gw * pw, -1)


def normalize_conditioning(cfg: ModelConfig, state_goal, speed_cmd, prev_ctrl):
    """SI conditioning -> scaled model inputs: state (B, 25), speed (B, 1), previous plan (B, 24)."""
    f = statevec.split(state_goal)
    goal = f["pg"] / STATE_SCALE
    goal = goal / jnp.maximum(1.0, jnp.linalg.norm(goal, axis=-1, keepdims=True) / GOAL_CLIP)
    parts = [f["p0"], f["v0"], f["a0"], f["j0"]]
    parts = [x / STATE_SCALE for x in parts] + [f["q"], goal]
    parts += [f["vg"] / STATE_SCALE, f["ag"] / STATE_SCALE]
    state = jnp.concatenate(parts, axis=-1)
    T = cfg.horizon_s
    base = bernstein.reference_points(f["p0"], f["v0"], f["a0"], T)
    # The previous plan as offsets over L, without the action latent's action_scale: an input, whose
    # scale the embedding absorbs, and Phase 1 (which sees it) stays independent of that scale.
    prev = (prev_ctrl - base) / bernstein.length_scale(speed_cmd, T)
    return state, (speed_cmd / SPEED_SCALE)[:, None], prev.reshape(prev_ctrl.shape[0], 3 * N_PREV)


def _block_init(key, cfg: ModelConfig, d: int):
    ka, km, kf = jax.random.split(key, 3)
    return {
        "adaln": nn.adaln_init(ka, d, d, 6),
        "attn": att.mha_init(km, d, cfg.n_heads, cfg.head_dim, qk_norm=cfg.qk_norm),
        "mlp": nn.mlp_init(kf, d, cfg.hidden(d), kind=cfg.ffn),
    }


def _head_init(key, d: int, d_out: int):
    """DiT's final layer: LayerNorm without affine, AdaLN (shift, scale), zero-initialised linear."""
    return {"adaln": nn.adaln_init(key, d, d, 2), "linear": nn.linear_init(key, d, d_out, zero=True)}


def init(key, cfg: ModelConfig):
    keys = iter(jax.random.split(key, 16 + 2 * cfg.n_layers))
    da = cfg.d_action
    p = {
        "t_embed_action": nn.time_embed_init(next(keys), da, cfg.time_freq_dim),
        "state_in": nn.linear_init(next(keys), STATE_DIM, da),
        "speed_in": nn.linear_init(next(keys), 1, da),
        "prev_in": nn.linear_init(next(keys), 3 * N_PREV, da),
        "prev_null": nn.normal(next(keys), (da,), 0.02),
        "action_in": nn.linear_init(next(keys), 3, da),
        "action_pos": nn.normal(next(keys), (N_FREE, da), 0.02),
        "registers": nn.normal(next(keys), (cfg.n_registers, da), 0.02),
        "action_out": _head_init(next(keys), da, 3),
    }
    if cfg.video:
        dv = cfg.d_video
        p["video_in"] = nn.linear_init(next(keys), cfg.patch_dim, dv)
        p["video_type"] = nn.normal(next(keys), (2, dv), 0.02)  # 0: clean V_c, 1: noisy V
        p["t_embed_video"] = nn.time_embed_init(next(keys), dv, cfg.time_freq_dim)
        p["video_out"] = _head_init(next(keys), dv, cfg.patch_dim)
    else:
        p["cond_in"] = nn.linear_init(next(keys), cfg.patch_dim, da)
    dims = {"video": cfg.d_video, "action": da}
    p["blocks"] = {
        str(i): {s: _block_init(next(keys), cfg, dims[s]) for s in cfg.streams} for i in range(cfg.n_layers)
    }
    return p


def modulations(params, cfg: ModelConfig, t_video, t_action):
    """Every AdaLN output for flow times (t_video, t_action), each (B,) (t_video unused without video):
    {"blocks": {layer: {stream: 6 arrays (B, D)}}, "action_out": 2 arrays, "video_out": 2 arrays}.

    They depend on the flow times and the weights only, so a sampler on a fixed sigma grid can compute
    them once per step and per checkpoint (fpjax.flow.fold_schedule) instead of in every plan: the
    AdaLN linears hold about a third of the base model's weights.
    """
    cs = {"action": nn.time_embed(params["t_embed_action"], t_action)}
    if cfg.video:
        cs["video"] = nn.time_embed(params["t_embed_video"], t_video)
    out = {
        "blocks": {
            str(i): {s: nn.adaln(params["blocks"][str(i)][s]["adaln"], cs[s], 6) for s in cfg.streams}
            for i in range(cfg.n_layers)
        },
        "action_out": nn.adaln(params["action_out"]["adaln"], cs["action"], 2),
    }
    if cfg.video:
        out["video_out"] = nn.adaln(params["video_out"]["adaln"], cs["video"], 2)
    return out


def inference_params(params):
    """The weights as a sampler reads them: every SwiGLU's w1 and w3 joined into one matrix
    (nn.join_swiglu), once per checkpoint rather than in every call; the same outputs as `params`."""

    def block(b):
        return {
            s: dict(p, mlp=nn.join_swiglu(p["mlp"]) if "w1" in p["mlp"] else p["mlp"]) for s, p in b.items()
        }

    return dict(params, blocks={i: block(b) for i, b in params["blocks"].items()})


def _block(p, cfg: ModelConfig, xs, mods, ang_NxK2, mask):
    """One MoT layer: per-stream modulation and projections around one joint attention
    (fpjax.joint_attention: XLA, or one Pallas kernel per head on a GPU)."""
    qkvs, norms = [], []
    for s in cfg.streams:
        shift, scale = mods[s][0], mods[s][1]
        h = nn.modulate(nn.layernorm({}, xs[s]), shift, scale)
        qkvs.append(nn.linear(p[s]["attn"]["qkv"], h))
        if cfg.qk_norm:
            norms.append((p[s]["attn"]["q_norm"]["weight"], p[s]["attn"]["k_norm"]["weight"]))
    heads = ja.joint_attention(
        tuple(qkvs), tuple(norms) if cfg.qk_norm else None, ang_NxK2, mask, cfg.n_heads
    )
    out = {}
    for s, o in zip(cfg.streams, heads, strict=True):
        _, _, gate1, shift2, scale2, gate2 = mods[s]
        x = xs[s] + gate1[:, None] * nn.linear(p[s]["attn"]["proj"], o)
        h = nn.modulate(nn.layernorm({}, x), shift2, scale2)
        out[s] = x + gate2[:, None] * nn.mlp(p[s]["mlp"], h)
    return out


def _head(p, x_BxTxD, mod):
    shift, scale = mod
    return nn.linear(p["linear"], nn.modulate(nn.layernorm({}, x_BxTxD), shift, scale))


def apply(
    params,
    cfg: ModelConfig,
    *,
    cond_latent,
    noisy_video,
    t_video,
    state_goal,
    speed_cmd,
    prev_ctrl,
    prev_use,
    noisy_action,
    t_action,
    mask_mode: str = "full",
    mods=None,
):
    """Velocity predictions (v_video (B, F, h, w, C) or None, v_action (B, 5, 3)).

    cond_latent (B, h, w, C) clean V_c; noisy_video (B, F, h, w, C) and t_video (B,) (ignored when
    cfg.video is False); state_goal (B, 25) SI, body frame; speed_cmd (B,) m/s; prev_ctrl (B, 8, 3)
    metres; prev_use (B,) bool; noisy_action (B, 5, 3) normalized; t_action (B,). mask_mode is
    static: "full" or "phase1". The compute dtype is the parameters' (cast the tree for bf16).
    ``mods``: `modulations` computed beforehand (batch 1 broadcasts); then t_video, t_action are unused.
    """
    dt = params["action_in"]["weight"].dtype
    B = state_goal.shape[0]
    state, speed, prev = normalize_conditioning(cfg, state_goal, speed_cmd, prev_ctrl)
    prev = nn.linear(params["prev_in"], prev.astype(dt))
    prev = jnp.where(prev_use[:, None], prev, params["prev_null"].astype(prev.dtype))
    x_a = jnp.concatenate(
        [
            nn.linear(params["state_in"], state.astype(dt))[:, None],
            nn.linear(params["speed_in"], speed.astype(dt))[:, None],
            prev[:, None],
            nn.linear(params["action_in"], noisy_action.astype(dt)) + params["action_pos"],
            jnp.broadcast_to(params["registers"], (B, *params["registers"].shape)).astype(dt),
        ],
        axis=1,
    )
    cond_tokens = patchify(cfg, cond_latent[:, None].astype(dt))
    xs = {"action": x_a}
    if mods is None:
        mods = modulations(params, cfg, t_video, t_action)
    if cfg.video:
        vtype = params["video_type"]
        v_c = nn.linear(params["video_in"], cond_tokens) + vtype[0]
        v = nn.linear(params["video_in"], patchify(cfg, noisy_video.astype(dt))) + vtype[1]
        xs["video"] = jnp.concatenate([v_c, v], axis=1)
    else:
        xs["action"] = jnp.concatenate([nn.linear(params["cond_in"], cond_tokens), x_a], axis=1)

    ang = att.rope_angles(jnp.asarray(positions(cfg)), cfg.head_dim, cfg.rope_theta)
    mask = None if mask_mode == "full" else attention_mask(cfg, mask_mode)
    for i in range(cfg.n_layers):
        xs = _block(params["blocks"][str(i)], cfg, xs, mods["blocks"][str(i)], ang, mask)

    a0 = 3 + (0 if cfg.video else cfg.n_cond)  # A follows P, S, T_p in the action stream
    v_action = _head(params["action_out"], xs["action"][:, a0 : a0 + N_FREE], mods["action_out"])
    if not cfg.video:
        return None, v_action
    v_tokens = _head(params["video_out"], xs["video"][:, cfg.n_cond :], mods["video_out"])
    return unpatchify(cfg, v_tokens, cfg.future_frames), v_action


def count_params(params) -> int:
    return int(sum(math.prod(x.shape) for x in jax.tree.leaves(params)))
