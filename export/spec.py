"""What the exported model is, without JAX or torch: config mirrors, constants, token layout.

The deployment side (Jetson, ROS 2 node) runs torch, onnxruntime or TensorRT but not JAX, so the
exporter cannot build its modules from ``fpjax.model.ModelConfig`` itself. ``MoTConfig`` and
``EncoderConfig`` mirror ``fpjax.model.ModelConfig`` and ``fpjax.distill.DistillConfig`` field for
field, and ``from_dict`` refuses a config with fields this exporter does not know (a model change it
would silently get wrong) or lacks. The constants mirror fpjax's; tests/test_export.py checks both
against fpjax, and the torch-vs-JAX parity tests check the arithmetic.

Shape legend: N joint tokens, K head dim.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Mapping

import numpy as np

# fpjax.model
N_FREE, N_PREV, STATE_DIM = 5, 8, 25
SPEED_SCALE, STATE_SCALE, GOAL_CLIP = 10.0, 10.0, 4.0
# fpjax.bernstein
HORIZON_S, MIN_SPEED_SCALE, N_POINTS = 1.6, 1.0, 8
# fpjax.nn / fpjax.attention
NORM_EPS, TIME_SCALE, TIME_MAX_PERIOD = 1e-6, 1000.0, 10000.0
MASK_VALUE = -30000.0  # finite: an fp16 softmax over a masked row stays finite
# The depth image of DESIGN.md
DEPTH_HW = (96, 160)


class ConfigMismatchError(ValueError):
    """A checkpoint or exported file whose config does not fit this exporter or its arrays."""


@dataclasses.dataclass(frozen=True)
class MoTConfig:
    """Mirror of fpjax.model.ModelConfig (same fields, same derived sizes)."""

    d_video: int = 64
    d_action: int = 64
    n_layers: int = 2
    n_heads: int = 2
    head_dim: int = 32
    mlp_ratio: float = 4.0
    ffn: str = "swiglu"
    qk_norm: bool = True
    latent_channels: int = 16
    latent_hw: tuple[int, int] = (6, 10)
    future_frames: int = 2
    patch: tuple[int, int] = (2, 2)
    n_registers: int = 4
    time_freq_dim: int = 256
    rope_theta: float = 10000.0
    horizon_s: float = HORIZON_S
    video: bool = True

    def __post_init__(self):
        (h, w), (ph, pw) = self.latent_hw, self.patch
        if h % ph or w % pw:
            raise ConfigMismatchError(f"latent grid {self.latent_hw} not divisible by patch {self.patch}")
        if self.ffn not in ("swiglu", "gelu"):
            raise ConfigMismatchError(f"unknown ffn {self.ffn!r}")
        if self.head_dim % 2:
            raise ConfigMismatchError(f"RoPE needs an even head_dim, got {self.head_dim}")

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
        if self.ffn == "swiglu":  # fpjax.nn.swiglu_hidden: 2/3 of ratio * d, rounded up to 32
            h = int(2 * self.mlp_ratio * d / 3)
            return 32 * ((h + 31) // 32)
        return int(self.mlp_ratio * d)

    @property
    def video_noise_shape(self) -> tuple[int, ...]:
        return (self.future_frames, *self.latent_hw, self.latent_channels) if self.video else ()


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    """Mirror of fpjax.distill.DistillConfig."""

    latent_channels: int = 16
    widths: tuple[int, ...] = (16, 32, 48, 64)
    max_range: float = 6.0

    def latent_hw(self, depth_hw=DEPTH_HW) -> tuple[int, int]:
        f = 2 ** len(self.widths)  # each stage: stride-2 conv with padding 1, ceil division
        return -(-depth_hw[0] // f), -(-depth_hw[1] // f)


def from_dict(cls, data: Mapping, what: str):
    """``cls`` from a JSON dict with exactly its fields (JSON lists become tuples)."""
    if not isinstance(data, Mapping):
        raise ConfigMismatchError(
            f"{what}: expected a dict of {cls.__name__} fields, got {type(data).__name__}"
        )
    names = {f.name for f in dataclasses.fields(cls)}
    unknown, missing = sorted(set(data) - names), sorted(names - set(data))
    if unknown or missing:
        parts = [f"unknown fields {unknown} (the model changed: extend export/ first)"] if unknown else []
        parts += [f"missing fields {missing}"] if missing else []
        raise ConfigMismatchError(
            f"{what} does not match this exporter's {cls.__name__}: " + "; ".join(parts)
        )
    hints = typing.get_type_hints(cls)
    kw = {}
    for name, value in data.items():
        if typing.get_origin(hints[name]) is tuple:
            value = tuple(value)
        elif hints[name] is float and isinstance(value, int):
            value = float(value)
        kw[name] = value
    return cls(**kw)


def check_compatible(model: MoTConfig, enc: EncoderConfig, latent_mean, latent_std) -> None:
    """The encoder must produce the model's V_c latent, and the statistics must fit its channels."""
    problems = []
    if enc.latent_channels != model.latent_channels:
        problems.append(f"encoder latent_channels={enc.latent_channels}, model {model.latent_channels}")
    if enc.latent_hw() != tuple(model.latent_hw):
        problems.append(f"encoder latent grid {enc.latent_hw()} from {DEPTH_HW}, model {model.latent_hw}")
    for name, x in (("mean", latent_mean), ("std", latent_std)):
        if np.shape(x) != (model.latent_channels,):
            problems.append(f"latent {name} has shape {np.shape(x)}, want ({model.latent_channels},)")
    if np.shape(latent_std) == (model.latent_channels,) and not np.all(np.asarray(latent_std) > 0):
        problems.append("latent std must be > 0")
    if problems:
        raise ConfigMismatchError("encoder, latent statistics and model do not fit: " + "; ".join(problems))


def rope_split_3d(head_dim: int) -> tuple[int, int, int]:
    """Channels of (t, h, w) in a head (fpjax.attention): h = w = 2 (K // 6), t the rest."""
    hw = 2 * (head_dim // 6)
    return head_dim - 2 * hw, hw, hw


def positions(cfg: MoTConfig) -> np.ndarray:
    """(N, 3) RoPE positions (t, h, w) in the joint order: patches on their grid, action tokens at 0."""
    gh, gw = cfg.grid
    t, i, j = np.meshgrid(np.arange(1 + cfg.future_frames), np.arange(gh), np.arange(gw), indexing="ij")
    grid = np.stack([t, i, j], -1).reshape(-1, 3)
    pos = np.zeros((cfg.n_tokens, 3), np.float32)
    pos[: cfg.n_cond] = grid[: cfg.n_cond]
    pos[cfg.n_cond : cfg.n_cond + cfg.n_future] = grid[cfg.n_cond : cfg.n_cond + cfg.n_future]
    return pos


def phase1_mask(cfg: MoTConfig) -> np.ndarray:
    """Bool (N, N), rows are queries: V_c, V and P see only each other (fpjax.model.attention_mask)."""
    if not cfg.video:
        raise ConfigMismatchError("the phase-1 mask needs the video stream")
    world = np.zeros(cfg.n_tokens, bool)
    world[: cfg.n_cond + cfg.n_future + 1] = True  # V_c, V, then P leads the action stream
    mask = np.ones((cfg.n_tokens, cfg.n_tokens), bool)
    mask[world] = world
    return mask


def sigma_grid(steps: int, shift: float = 1.0) -> list[float]:
    """fpjax.flow.sigma_grid as Python floats: 1 > ... > 0, shifted by s sigma / (1 + (s - 1) sigma)."""
    s = np.linspace(1.0, 0.0, steps + 1)
    return [float(x) for x in shift * s / (1.0 + (shift - 1.0) * s)]
