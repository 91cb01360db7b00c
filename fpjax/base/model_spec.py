"""What the model is, without JAX: its configs, constants, token layout and parameter shapes.

The one home of every number the JAX model (fpjax.model, fpjax.distill, fpjax.bernstein, fpjax.nn,
fpjax.attention, fpjax.flow) and the onboard exporter (export/, torch and onnxruntime, no JAX) must
agree on: ``ModelConfig`` (the mixture-of-transformers, with its derived sizes and validation),
``DistillConfig`` (the distilled depth encoder), their presets, the conditioning scales, the
numerical constants of the layers, the sampler's defaults, the token layout and masks, and the shape
of every parameter leaf. fpjax.model and fpjax.distill re-export the configs under their names.

Shape legend: N joint tokens, K head dim, F future latent frames, h, w latent grid, C latent channels.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from fpjax.base import geometry

# The action space (fpjax.bernstein): degree-7 Bernstein curves over the horizon.
DEGREE = 7
N_POINTS = DEGREE + 1  # control points b0..b7
N_FREE = N_POINTS - 3  # free control points b3..b7 (b0..b2 are fixed by the state)
N_PREV = N_POINTS  # control points of the previous plan
HORIZON_S = 1.6  # s, DESIGN.md
MIN_SPEED_SCALE = 1.0  # m/s; keeps the action normalization finite when hovering
# The expert's free points, as offsets from the reference curve over L (fpjax.bernstein), have an RMS of
# 0.14 (elements 0.01-0.26; envs.generate's flights, 3-8 m/s). Flow matching draws unit-variance noise,
# so at that scale a 3-step sampler's last step starts where the action is still buried in noise and
# lands on the conditional mean: dodge-left and dodge-right averaged into the trunk. Dividing by this
# gives the action latent about the noise's unit scale; 1.0 leaves the offsets over L unscaled.
ACTION_SCALE = 0.15
# The same offsets' standard deviation element by element (free points b3..b7 x axes x, y, z of the ego
# frame), on 7,002 samples of envs.generate's expert flights at 3-8 m/s: b3's are about a tenth of
# b7's, and the vertical axis's less than half the horizontal ones, so one scale leaves the first
# points and the vertical axis near the noise floor of the sampler's last step. As the model's
# action_scale_5x3 (with action_scale 1) every element of z^A gets about unit scale; not the default
# (results/action_scale_ab_cpu.json compares the two forms in closed loop).
ACTION_SCALE_5x3 = (
    (0.037, 0.040, 0.018),
    (0.087, 0.098, 0.046),
    (0.139, 0.159, 0.073),
    (0.181, 0.207, 0.090),
    (0.219, 0.243, 0.095),
)

# Conditioning scales (fpjax.model.normalize_conditioning).
STATE_DIM = geometry.DIM
SPEED_SCALE = 10.0  # m/s
STATE_SCALE = 10.0  # m, m/s, m/s^2, m/s^3 for the state-goal entries
GOAL_CLIP = 4.0  # goal distance cap after scaling (40 m)

# Layers (fpjax.nn, fpjax.attention).
NORM_EPS = 1e-6
TIME_SCALE = 1000.0  # flow time sigma in [0, 1] -> the 0..1000 range of DiT's sinusoid
TIME_MAX_PERIOD = 10000.0
MASK_VALUE = -30000.0  # finite (fp16 max is 65504): a masked row of an fp16 softmax stays finite

# The sampler (fpjax.flow): the one default; a run saves its own.
SAMPLE_STEPS = 3  # Euler steps (paper: 3)
SAMPLE_SHIFT = 1.0  # the sampler grid's shift (1: uniform)

DEPTH_HW = (96, 160)  # the depth image of DESIGN.md


def swiglu_hidden(d: int, ratio: float = 4.0, multiple: int = 32) -> int:
    """LLaMA's hidden width: 2/3 of ratio*d (same parameter count as a GELU MLP), rounded up."""
    h = int(2 * ratio * d / 3)
    return multiple * ((h + multiple - 1) // multiple)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    d_video: int = 64
    d_action: int = 64
    n_layers: int = 2
    n_heads: int = 2
    head_dim: int = 32
    mlp_ratio: float = 4.0
    ffn: str = "swiglu"  # or "gelu"
    qk_norm: bool = True
    latent_channels: int = 16
    latent_hw: tuple[int, int] = (6, 10)
    future_frames: int = 2
    patch: tuple[int, int] = (2, 2)
    n_registers: int = 4
    time_freq_dim: int = 256
    rope_theta: float = 10000.0
    horizon_s: float = HORIZON_S
    video: bool = True  # False: the action-only variant
    action_scale: float = ACTION_SCALE  # z^A = (b - c) / (action_scale L) (fpjax.bernstein)
    # Per-element factors of action_scale, 15 numbers (b3..b7 x x, y, z, row-major); empty: one scale.
    action_scale_5x3: tuple[float, ...] = ()

    def __post_init__(self):
        (h, w), (ph, pw) = self.latent_hw, self.patch
        if h % ph or w % pw:
            raise ValueError(f"latent grid {self.latent_hw} not divisible by patch {self.patch}")
        if self.ffn not in ("swiglu", "gelu"):
            raise ValueError(f"unknown ffn {self.ffn!r}")
        if self.head_dim % 2:
            raise ValueError(f"RoPE needs an even head_dim, got {self.head_dim}")
        if not self.action_scale > 0:
            raise ValueError(f"ModelConfig.action_scale={self.action_scale!r} must be > 0")
        per = self.action_scale_5x3
        if per and (len(per) != N_FREE * 3 or not all(x > 0 for x in per)):
            raise ValueError(
                f"ModelConfig.action_scale_5x3={per!r}: empty or {N_FREE * 3} positive numbers "
                "(free points b3..b7 x axes, row-major)"
            )

    def action_scales(self) -> np.ndarray:
        """The action latent's scale s of z^A = (b - c) / (s L): float32 (5, 3), or (1, 1) for one scale."""
        s = np.float32(self.action_scale)
        if not self.action_scale_5x3:
            return np.full((1, 1), s, np.float32)
        return s * np.asarray(self.action_scale_5x3, np.float32).reshape(N_FREE, 3)

    @property
    def grid(self) -> tuple[int, int]:
        return self.latent_hw[0] // self.patch[0], self.latent_hw[1] // self.patch[1]

    @property
    def patch_dim(self) -> int:
        return self.patch[0] * self.patch[1] * self.latent_channels

    @property
    def n_cond(self) -> int:
        return self.grid[0] * self.grid[1]

    @property
    def n_future(self) -> int:
        return self.future_frames * self.n_cond if self.video else 0

    @property
    def n_action(self) -> int:
        return 3 + N_FREE + self.n_registers

    @property
    def n_tokens(self) -> int:
        return self.n_cond + self.n_future + self.n_action

    @property
    def streams(self) -> tuple[str, ...]:
        return ("video", "action") if self.video else ("action",)

    def stream_sizes(self) -> dict[str, int]:
        if self.video:
            return {"video": self.n_cond + self.n_future, "action": self.n_action}
        return {"action": self.n_cond + self.n_action}

    def hidden(self, d: int) -> int:
        if self.ffn == "swiglu":
            return swiglu_hidden(d, self.mlp_ratio)
        return int(self.mlp_ratio * d)

    @property
    def video_noise_shape(self) -> tuple[int, ...]:
        return (self.future_frames, *self.latent_hw, self.latent_channels) if self.video else ()


MODEL_PRESETS = {
    # CI: seconds on a CPU.
    "tiny": ModelConfig(
        d_video=32, d_action=32, n_layers=2, n_heads=2, head_dim=16, n_registers=2, time_freq_dim=32
    ),
    # Minutes on a CPU.
    "small": ModelConfig(d_video=128, d_action=96, n_layers=4, n_heads=4, head_dim=32, time_freq_dim=128),
    # GPU / Jetson Orin NX: 62.3 M parameters, 2.76 GFLOP per denoising step, about 10 ms for the
    # 3-step plan plus the distilled encoder on an Orin NX (estimate: fpjax.model_cost.summary).
    "base": ModelConfig(d_video=512, d_action=384, n_layers=8, n_heads=8, head_dim=64),
}


@dataclasses.dataclass(frozen=True)
class DistillConfig:
    latent_channels: int = 16
    widths: tuple[int, ...] = (16, 32, 48, 64)  # one stride-2 stage each: 16x for four stages
    max_range: float = 6.0

    def latent_hw(self, depth_hw=DEPTH_HW) -> tuple[int, int]:
        """The latent grid of a depth image: each stage a stride-2 conv with padding 1 (ceil division)."""
        f = 2 ** len(self.widths)
        return -(-depth_hw[0] // f), -(-depth_hw[1] // f)


ENCODER_PRESETS = {
    "tiny": DistillConfig(widths=(4, 8, 8, 8)),
    "small": DistillConfig(widths=(8, 16, 32, 32)),
    "base": DistillConfig(),
}


# ------------------------------------------------------------------ token layout
def layout(cfg: ModelConfig) -> dict[str, slice]:
    """Static slices of every token group in the joint sequence (video stream first)."""
    sizes = [
        ("V_c", cfg.n_cond),
        ("V", cfg.n_future),
        ("P", 1),
        ("S", 1),
        ("T_p", 1),
        ("A", N_FREE),
        ("R", cfg.n_registers),
    ]
    out, start = {}, 0
    for name, n in sizes:
        out[name] = slice(start, start + n)
        start += n
    return out


def attention_mask(cfg: ModelConfig, mode: str) -> np.ndarray:
    """Boolean (N, N) mask, rows are queries (fpjax.model's docstring has the modes): "full" lets
    every token see every token; "phase1" lets V_c, V and P see only each other."""
    N = cfg.n_tokens
    mask = np.ones((N, N), bool)
    if mode == "full":
        return mask
    if mode != "phase1":
        raise ValueError(f"unknown mask mode {mode!r}")
    if not cfg.video:
        raise ValueError("the phase-1 mask needs the video stream")
    lay = layout(cfg)
    world = np.zeros(N, bool)
    for name in ("V_c", "V", "P"):
        world[lay[name]] = True
    mask[world] = world  # world queries see world keys only
    return mask


def positions(cfg: ModelConfig) -> np.ndarray:
    """(N, 3) RoPE positions (t, h, w): video patches on their grid, action tokens at 0."""
    gh, gw = cfg.grid
    t, i, j = np.meshgrid(np.arange(1 + cfg.future_frames), np.arange(gh), np.arange(gw), indexing="ij")
    grid = np.stack([t, i, j], -1).reshape(-1, 3)
    pos = np.zeros((cfg.n_tokens, 3), np.float32)
    lay = layout(cfg)
    pos[lay["V_c"]] = grid[: cfg.n_cond]
    pos[lay["V"]] = grid[cfg.n_cond : cfg.n_cond + cfg.n_future]
    return pos


def rope_split_3d(head_dim: int) -> tuple[int, int, int]:
    """Channels of (t, h, w) in a head: h = w = 2 * (K // 6), t = K - 4 * (K // 6)."""
    hw = 2 * (head_dim // 6)
    return head_dim - 2 * hw, hw, hw


def shift_sigma(sigma, s: float):
    """sigma' = s sigma / (1 + (s - 1) sigma); monotone, fixes 0 and 1, s = 1 is the identity."""
    return s * sigma / (1.0 + (s - 1.0) * sigma)


def sigma_grid(steps: int, shift: float = 1.0) -> np.ndarray:
    """The sampler's static grid sigma_0 = 1 > ... > sigma_steps = 0, optionally shifted."""
    return shift_sigma(np.linspace(1.0, 0.0, steps + 1), shift)


# ------------------------------------------------------------------ parameter shapes
def _linear(prefix: str, d_in: int, d_out: int, bias: bool = True) -> dict:
    out = {f"{prefix}/weight": (d_out, d_in)}  # (out, in), as torch stores it
    if bias:
        out[f"{prefix}/bias"] = (d_out,)
    return out


def _conv(prefix: str, c_in: int, c_out: int, k: int) -> dict:
    return {f"{prefix}/weight": (c_out, c_in, k, k), f"{prefix}/bias": (c_out,)}  # OIHW


def _block(prefix: str, cfg: ModelConfig, d: int) -> dict:
    a, f = cfg.n_heads * cfg.head_dim, cfg.hidden(d)
    out = _linear(f"{prefix}/adaln/linear", d, 6 * d)
    out |= _linear(f"{prefix}/attn/qkv", d, 3 * a) | _linear(f"{prefix}/attn/proj", a, d)
    if cfg.qk_norm:
        out |= {
            f"{prefix}/attn/q_norm/weight": (cfg.head_dim,),
            f"{prefix}/attn/k_norm/weight": (cfg.head_dim,),
        }
    if cfg.ffn == "swiglu":
        for name, (i, o) in {"w1": (d, f), "w2": (f, d), "w3": (d, f)}.items():
            out |= _linear(f"{prefix}/mlp/{name}", i, o, bias=False)
    else:
        out |= _linear(f"{prefix}/mlp/fc1", d, f) | _linear(f"{prefix}/mlp/fc2", f, d)
    return out


def _head(prefix: str, d: int, d_out: int) -> dict:
    return _linear(f"{prefix}/adaln/linear", d, 2 * d) | _linear(f"{prefix}/linear", d, d_out)


def _time_embed(prefix: str, d: int, freq_dim: int) -> dict:
    return _linear(f"{prefix}/fc1", freq_dim, d) | _linear(f"{prefix}/fc2", d, d)


def model_shapes(cfg: ModelConfig) -> dict[str, tuple[int, ...]]:
    """Every leaf of fpjax.model.init(key, cfg), '/'-joined, and its shape."""
    da, P = cfg.d_action, cfg.patch_dim
    out = _time_embed("t_embed_action", da, cfg.time_freq_dim)
    out |= _linear("state_in", STATE_DIM, da) | _linear("speed_in", 1, da)
    out |= _linear("prev_in", 3 * N_PREV, da) | {"prev_null": (da,)} | _linear("action_in", 3, da)
    out |= {"action_pos": (N_FREE, da), "registers": (cfg.n_registers, da)}
    out |= _head("action_out", da, 3)
    if cfg.video:
        dv = cfg.d_video
        out |= _linear("video_in", P, dv) | {"video_type": (2, dv)}
        out |= _time_embed("t_embed_video", dv, cfg.time_freq_dim) | _head("video_out", dv, P)
    else:
        out |= _linear("cond_in", P, da)
    dims = {"video": cfg.d_video, "action": da}
    for i in range(cfg.n_layers):
        for s in cfg.streams:
            out |= _block(f"blocks/{i}/{s}", cfg, dims[s])
    return out


def encoder_shapes(cfg: DistillConfig) -> dict[str, tuple[int, ...]]:
    """Every leaf of fpjax.distill.init(key, cfg), '/'-joined, and its shape."""
    out, c = {}, 2
    for i, w in enumerate(cfg.widths):
        out |= _conv(f"stages/{i}/down", c, w, 3)
        res = f"stages/{i}/res"
        out |= {f"{res}/norm1/weight": (w,), f"{res}/norm2/weight": (w,)}
        out |= _conv(f"{res}/conv1", w, w, 3) | _conv(f"{res}/conv2", w, w, 3)
        c = w
    return out | {"norm_out/weight": (c,)} | _conv("conv_out", c, cfg.latent_channels, 1)
