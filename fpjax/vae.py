"""Causal 3-D convolutional VAE for depth video, our stand-in for the frozen Wan2.2 VAE (Sec. III-B).

Compression: spatial 16x (four stride-2 stages), temporal 4x with a causal first frame (two stages
with temporal stride 2): 1 + 4n frames -> 1 + n latent frames, so the 9 x 96 x 160 clip becomes a
3 x 6 x 10 x latent_channels latent. Latent frame 0 depends on depth frame 0 alone, latent frame j on
frames <= 4j; ``encode_frame`` of the conditioning frame is therefore exactly latent frame 0 of the
clip, and V_c / V of the model are ``mean[:, :1]`` / ``mean[:, 1:]``.

Precision: the convolutions run in the weights' dtype (`compute_dtype`: bfloat16 under a bf16 train
loop), the two output heads in float32.

Input encoding: two channels, depth / max_range (0 where invalid) and the validity mask, because an
invalid pixel (0 m) is "no return", not "very near". The decoder outputs depth in metres,
max_range * (1 + y) / 2, unclipped. The loss is L1 in metres on valid pixels (depth > 0) plus a KL
term per latent element.

API (params are nested dicts, torch-compatible names, see fpjax/conv.py):
    init(key, cfg) -> params
    encode(params, cfg, depth_BxTxHxW) -> (mean, logvar), each (B, 1 + (T-1)//4, H/16, W/16, Cz)
    encode_frame(params, cfg, depth_BxHxW) -> mean (B, H/16, W/16, Cz)
    decode(params, cfg, z_BxTzxhxwxC) -> depth_BxTxHxW, T = 1 + 4 (Tz - 1)
    loss(params, cfg, key, depth_BxTxHxW) -> (scalar, metrics)
    latent_stats(z_xC) -> {"shift", "scale"};  standardize / unstandardize(z, stats)
        (per-channel standardisation of latents before they enter the flow model)

Shape legend: B batch, T frames, H, W pixels, Tz latent frames, h, w latent grid, Cz latent channels.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from fpjax import conv, nn

LOGVAR_RANGE = (-30.0, 20.0)


@dataclasses.dataclass(frozen=True)
class VAEConfig:
    latent_channels: int = 16
    widths: tuple[int, ...] = (16, 32, 64, 64)  # one stage per entry, each halves H and W
    temporal_down: tuple[bool, ...] = (False, True, True, False)  # stages that also halve time
    max_range: float = 6.0  # metres, the sensor's range (DESIGN.md)
    kl_weight: float = 1e-4
    conv3d: str = "stacked"  # how causal 3-D convolutions run (fpjax.conv.causal_conv3d): not the model

    def __post_init__(self):
        if len(self.widths) != len(self.temporal_down):
            raise ValueError("widths and temporal_down need one entry per stage")
        if self.conv3d not in conv.CONV3D_IMPLS:
            raise ValueError(f"VAEConfig.conv3d={self.conv3d!r}: one of {', '.join(conv.CONV3D_IMPLS)}")

    @property
    def spatial_factor(self) -> int:
        return 2 ** len(self.widths)

    @property
    def temporal_factor(self) -> int:
        return 2 ** sum(self.temporal_down)


PRESETS = {
    "tiny": VAEConfig(widths=(4, 8, 8, 8)),
    "small": VAEConfig(widths=(8, 16, 32, 32)),
    "base": VAEConfig(widths=(32, 64, 128, 128)),
}


def latent_frames(cfg: VAEConfig, n_frames: int) -> int:
    if (n_frames - 1) % cfg.temporal_factor:
        raise ValueError(f"need 1 + k * {cfg.temporal_factor} frames, got {n_frames}")
    return 1 + (n_frames - 1) // cfg.temporal_factor


def init(key, cfg: VAEConfig):
    w = cfg.widths
    keys = iter(jax.random.split(key, 4 * len(w) + 8))
    enc = {"conv_in": conv.conv_init(next(keys), 2, w[0], (3, 3, 3)), "down": {}}
    c = w[0]
    for i, (ci, td) in enumerate(zip(w, cfg.temporal_down, strict=True)):
        enc["down"][str(i)] = {
            "res": conv.resblock_init(next(keys), c, ci),
            "conv": conv.conv_init(next(keys), ci, ci, (3 if td else 1, 3, 3)),
        }
        c = ci
    enc["mid"] = conv.resblock_init(next(keys), c, c)
    enc["norm_out"] = nn.rmsnorm_init(c)
    enc["conv_out"] = conv.conv_init(next(keys), c, 2 * cfg.latent_channels, (3, 3, 3))

    dec = {"conv_in": conv.conv_init(next(keys), cfg.latent_channels, c, (3, 3, 3))}
    dec["mid"] = conv.resblock_init(next(keys), c, c)
    dec["up"] = {}
    for i in reversed(range(len(w))):
        stage = {"res": conv.resblock_init(next(keys), c, w[i])}
        if cfg.temporal_down[i]:
            stage["time_conv"] = conv.conv_init(next(keys), w[i], 2 * w[i], (3, 1, 1))
        stage["conv"] = conv.conv_init(next(keys), w[i], w[i], (1, 3, 3))
        dec["up"][str(i)] = stage
        c = w[i]
    dec["norm_out"] = nn.rmsnorm_init(c)
    dec["conv_out"] = conv.conv_init(next(keys), c, 1, (3, 3, 3))
    return {"encoder": enc, "decoder": dec}


def compute_dtype(part):
    """The dtype the convolutions of `part` (the encoder's or the decoder's params) run in: its
    weights' (train.loop casts them to its compute dtype).
    Inputs are cast to it; the two output heads (mean / log-variance, decoded depth) run in float32
    on the same weights, so latents and metres keep float32 resolution."""
    return part["conv_in"]["weight"].dtype


def depth_to_input(cfg: VAEConfig, depth_x):
    """(..., H, W) metres -> (..., H, W, 2): depth / max_range (0 if invalid) and the valid mask."""
    valid = (depth_x > 0).astype(jnp.float32)
    return jnp.stack([depth_x * valid / cfg.max_range, valid], axis=-1)


def encode(params, cfg: VAEConfig, depth_BxTxHxW):
    """Posterior mean and log-variance of a depth clip of 1 + 4k frames (or a single frame)."""
    latent_frames(cfg, depth_BxTxHxW.shape[1])
    p, impl = params["encoder"], cfg.conv3d
    conv3 = functools.partial(conv.causal_conv3d, impl=impl)
    x = conv3(p["conv_in"], depth_to_input(cfg, depth_BxTxHxW).astype(compute_dtype(p)))
    for i, td in enumerate(cfg.temporal_down):
        stage = p["down"][str(i)]
        x = conv.resblock(stage["res"], x, impl)
        x = conv3(stage["conv"], x, stride=(2 if td else 1, 2, 2))
    x = conv.resblock(p["mid"], x, impl)
    x = conv3(p["conv_out"], jax.nn.silu(nn.rmsnorm(p["norm_out"], x)).astype(jnp.float32))  # head: f32
    mean, logvar = jnp.split(x, 2, axis=-1)
    return mean, jnp.clip(logvar, *LOGVAR_RANGE)


def encode_frame(params, cfg: VAEConfig, depth_BxHxW):
    """Latent of the conditioning frame alone; equal to latent frame 0 of any clip starting with it."""
    return encode(params, cfg, depth_BxHxW[:, None])[0][:, 0]


def decode(params, cfg: VAEConfig, z_BxTzxhxwxC):
    """Latent clip -> depth in metres (B, 1 + 4 (Tz - 1), H, W)."""
    p, impl = params["decoder"], cfg.conv3d
    conv3 = functools.partial(conv.causal_conv3d, impl=impl)
    x = conv.resblock(p["mid"], conv3(p["conv_in"], z_BxTzxhxwxC.astype(compute_dtype(p))), impl)
    for i in reversed(range(len(cfg.widths))):
        stage = p["up"][str(i)]
        x = conv.resblock(stage["res"], x, impl)
        if "time_conv" in stage:
            x = conv.upsample_time(stage["time_conv"], x, impl)
        x = conv3(stage["conv"], conv.upsample_space(x))
    y = conv3(p["conv_out"], jax.nn.silu(nn.rmsnorm(p["norm_out"], x)).astype(jnp.float32))[..., 0]
    return cfg.max_range * 0.5 * (1.0 + y)


def sample_latent(key, mean, logvar):
    """Reparameterised draw mean + exp(logvar / 2) * eps."""
    return mean + jnp.exp(0.5 * logvar) * jax.random.normal(key, mean.shape, mean.dtype)


def l1_valid(depth_hat, depth):
    """Mean |depth_hat - depth| in metres over valid target pixels (depth > 0)."""
    valid = (depth > 0).astype(depth_hat.dtype)
    return jnp.sum(jnp.abs(depth_hat - depth) * valid) / jnp.maximum(jnp.sum(valid), 1.0)


EDGE_JUMP_M = 0.5  # a depth step this large between neighbouring pixels is an object boundary


def edge_mask(depth):
    """Pixels within one pixel (4-neighbourhood) of an object boundary of the target: a depth jump of
    at least EDGE_JUMP_M between valid neighbours, or a valid pixel beside an invalid (too far) one."""
    d, valid = depth, depth > 0
    jump_x = (jnp.abs(d[..., :, 1:] - d[..., :, :-1]) >= EDGE_JUMP_M) | (
        valid[..., :, 1:] != valid[..., :, :-1]
    )
    jump_y = (jnp.abs(d[..., 1:, :] - d[..., :-1, :]) >= EDGE_JUMP_M) | (
        valid[..., 1:, :] != valid[..., :-1, :]
    )
    lead = [(0, 0)] * (d.ndim - 2)

    def pad(a, rows, cols):  # a pair's flag onto each of its two pixels
        return jnp.pad(a, lead + [rows, cols])

    m = pad(jump_x, (0, 0), (0, 1)) | pad(jump_x, (0, 0), (1, 0))
    m = m | pad(jump_y, (0, 1), (0, 0)) | pad(jump_y, (1, 0), (0, 0))
    return m & valid


def edge_l1(depth_hat, depth):
    """Mean |depth_hat - depth| in metres over the target's boundary pixels (`edge_mask`): blurred
    edges, invisible in a frame-wide mean dominated by smooth ground and sky, show here."""
    m = edge_mask(depth).astype(depth_hat.dtype)
    return jnp.sum(jnp.abs(depth_hat - depth) * m) / jnp.maximum(jnp.sum(m), 1.0)


def kl_divergence(mean, logvar):
    """KL(N(mean, exp(logvar)) || N(0, 1)) per latent element, averaged."""
    return 0.5 * jnp.mean(jnp.square(mean) + jnp.exp(logvar) - 1.0 - logvar)


def loss(params, cfg: VAEConfig, key, depth_BxTxHxW):
    """L1 (metres, valid pixels) + kl_weight * KL; metrics carry both pieces."""
    mean, logvar = encode(params, cfg, depth_BxTxHxW)
    recon = decode(params, cfg, sample_latent(key, mean, logvar))
    l1 = l1_valid(recon, depth_BxTxHxW)
    kl = kl_divergence(mean, logvar)
    return l1 + cfg.kl_weight * kl, {"l1_m": l1, "kl": kl}


def latent_stats(z_xC):
    """Per-channel mean and standard deviation over all leading axes, for ``standardize``."""
    axes = tuple(range(z_xC.ndim - 1))
    return {"shift": jnp.mean(z_xC, axis=axes), "scale": jnp.maximum(jnp.std(z_xC, axis=axes), 1e-6)}


def standardize(z_xC, stats):
    return (z_xC - stats["shift"]) / stats["scale"]


def unstandardize(z_xC, stats):
    return z_xC * stats["scale"] + stats["shift"]
