"""The distilled conditioning-frame encoder (paper: VAE encoder 21 ms -> 1.5 ms onboard).

A small 2-D CNN regresses the VAE posterior mean of the conditioning frame, ``vae.encode_frame``,
so deployment skips the 3-D VAE encoder. Each stage halves H and W with a stride-2 3x3 conv followed
by a 3x3 residual block; a 1x1 conv maps to the latent channels. The input encoding is the VAE's
(depth / max_range and the validity mask), so both encoders see the same two channels.

API:
    init(key, cfg) -> params                       (Conv2d-compatible names)
    apply(params, cfg, depth_BxHxW) -> latent (B, H/16, W/16, Cz)
    loss(params, cfg, depth_BxHxW, target_BxhxwxC) -> (mse, metrics)

Shape legend: B batch, H, W pixels, h, w latent grid, Cz latent channels.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fpjax import conv, nn

# The config and its presets live in the JAX-free fpjax.base.model_spec, which the exporter reads too.
from fpjax.base.model_spec import ENCODER_PRESETS as PRESETS  # noqa: F401
from fpjax.base.model_spec import DistillConfig


def init(key, cfg: DistillConfig):
    keys = iter(jax.random.split(key, 2 * len(cfg.widths) + 1))
    stages, c = {}, 2
    for i, w in enumerate(cfg.widths):
        stages[str(i)] = {
            "down": conv.conv_init(next(keys), c, w, (3, 3)),
            "res": conv.resblock_init(next(keys), w, w, (3, 3)),
        }
        c = w
    return {
        "stages": stages,
        "norm_out": nn.rmsnorm_init(c),
        "conv_out": conv.conv_init(next(keys), c, cfg.latent_channels, (1, 1)),
    }


def apply(params, cfg: DistillConfig, depth_BxHxW):
    """Depth (B, H, W) m -> latent (B, h, w, C) float32; the convolutions run in the weights' dtype
    (bf16 under a bf16 train loop), the output head in float32."""
    valid = (depth_BxHxW > 0).astype(jnp.float32)
    x = jnp.stack([depth_BxHxW * valid / cfg.max_range, valid], axis=-1)
    x = x.astype(params["stages"]["0"]["down"]["weight"].dtype)
    for i in range(len(cfg.widths)):
        stage = params["stages"][str(i)]
        x = conv.resblock(stage["res"], jax.nn.silu(conv.conv2d(stage["down"], x, stride=2)))
    return conv.conv2d(params["conv_out"], jax.nn.silu(nn.rmsnorm(params["norm_out"], x)).astype(jnp.float32))


def loss(params, cfg: DistillConfig, depth_BxHxW, target_BxhxwxC):
    """Mean squared error to the teacher's latent, and the teacher-relative error as a metric."""
    pred = apply(params, cfg, depth_BxHxW)
    mse = jnp.mean(jnp.square(pred - target_BxhxwxC))
    rel = mse / jnp.maximum(jnp.mean(jnp.square(target_BxhxwxC)), 1e-12)
    return mse, {"mse": mse, "relative_mse": rel}
