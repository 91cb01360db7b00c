"""Convolutions for the depth VAE and the distilled encoder: 2-D, causal 3-D, residual blocks.

Activations are channels-last (B, T, H, W, C) / (B, H, W, C); weights keep PyTorch's layout
(O, I, kT, kH, kW) / (O, I, kH, kW) with bias (O,), so they copy straight into nn.Conv3d / nn.Conv2d.

Causal 3-D convolution: the time axis is padded with kT - 1 zero frames in front and none behind,
so output frame j sees input frames <= j * stride only (Wan's CausalConv3d; in PyTorch: F.pad then
Conv3d(padding=0)). Space is padded symmetrically by k // 2. With kT = 3, stride 2 a sequence of
1 + 2m frames becomes 1 + m frames and frame 0 is encoded from itself alone.

Normalisation is RMSNorm over channels at every (t, h, w), never over time, which would leak the
future into the past (GroupNorm would).

Shape legend: B batch, T frames, H, W pixels, C channels.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from fpjax import nn

_DN2 = ("NHWC", "OIHW", "NHWC")
_DN3 = ("NDHWC", "OIDHW", "NDHWC")


def conv_init(key, c_in: int, c_out: int, kernel: tuple[int, ...]):
    """LeCun-normal weight (O, I, *kernel) and zero bias."""
    fan_in = c_in * math.prod(kernel)
    w = nn.normal(key, (c_out, c_in, *kernel), 1.0 / math.sqrt(fan_in))
    return {"weight": w, "bias": jnp.zeros((c_out,), jnp.float32)}


def conv2d(p, x_BxHxWxC, stride: int = 1):
    """Zero-padded ('same' for stride 1) 2-D convolution."""
    kh, kw = p["weight"].shape[2:]
    y = jax.lax.conv_general_dilated(
        x_BxHxWxC,
        p["weight"].astype(x_BxHxWxC.dtype),
        window_strides=(stride, stride),
        padding=((kh // 2, kh // 2), (kw // 2, kw // 2)),
        dimension_numbers=_DN2,
    )
    return y + p["bias"].astype(y.dtype)


CONV3D_IMPLS = ("stacked", "native")


def causal_conv3d(p, x_BxTxHxWxC, stride: tuple[int, int, int] = (1, 1, 1), impl: str = "stacked"):
    """3-D convolution, causal in time (kT - 1 zero frames in front), 'same' padding in space.

    ``impl`` says how, never what (the same sum of the same weights): "stacked" is one 2-D
    convolution over frames stacked kT deep along channels, which XLA:CPU runs about 4x faster than
    its 3-D convolution (forward and backward) at the price of kT copies of the input; "native" is
    XLA's 3-D convolution (cuDNN's on a GPU). train.bench --vae times both on the device at hand.
    """
    w = p["weight"]
    O, I, kt, kh, kw = w.shape
    st, sh, sw = stride
    B, T, H, W, C = x_BxTxHxWxC.shape
    xp = jnp.pad(x_BxTxHxWxC, ((0, 0), (kt - 1, 0), (0, 0), (0, 0), (0, 0)))
    space_pad = ((kh // 2, kh // 2), (kw // 2, kw // 2))
    if impl == "native":
        y = jax.lax.conv_general_dilated(
            xp, w.astype(xp.dtype), window_strides=stride, padding=((0, 0), *space_pad),
            dimension_numbers=_DN3,
        )  # fmt: skip
        return y + p["bias"].astype(y.dtype)
    if impl != "stacked":
        raise ValueError(f"causal_conv3d impl={impl!r}: one of {', '.join(CONV3D_IMPLS)}")
    To = (T - 1) // st + 1
    taps = [xp[:, d : d + st * (To - 1) + 1 : st] for d in range(kt)]  # tap d: frame t*st-(kt-1)+d
    stacked = jnp.concatenate(taps, axis=-1).reshape(B * To, H, W, kt * C)
    w2 = w.transpose(0, 2, 1, 3, 4).reshape(O, kt * I, kh, kw).astype(stacked.dtype)
    y = jax.lax.conv_general_dilated(
        stacked, w2, window_strides=(sh, sw), padding=space_pad, dimension_numbers=_DN2
    )
    return y.reshape(B, To, *y.shape[1:]) + p["bias"].astype(y.dtype)


def resblock_init(key, c_in: int, c_out: int, kernel=(3, 3, 3)):
    """Pre-norm residual block: norm1, conv1, norm2, conv2, plus a 1x1x1 shortcut if widths differ."""
    k1, k2, k3 = jax.random.split(key, 3)
    p = {
        "norm1": nn.rmsnorm_init(c_in),
        "conv1": conv_init(k1, c_in, c_out, kernel),
        "norm2": nn.rmsnorm_init(c_out),
        "conv2": conv_init(k2, c_out, c_out, kernel),
    }
    if c_in != c_out:
        p["shortcut"] = conv_init(k3, c_in, c_out, (1,) * len(kernel))
    return p


def resblock(p, x, impl: str = "stacked"):
    """x + conv2(silu(norm2(conv1(silu(norm1(x)))))); 3-D causal (computed as `impl`, see
    `causal_conv3d`) or 2-D by the kernel's rank."""
    if p["conv1"]["weight"].ndim == 5:
        conv = functools.partial(causal_conv3d, impl=impl)
    else:
        conv = conv2d
    h = conv(p["conv1"], jax.nn.silu(nn.rmsnorm(p["norm1"], x)))
    h = conv(p["conv2"], jax.nn.silu(nn.rmsnorm(p["norm2"], h)))
    skip = conv(p["shortcut"], x) if "shortcut" in p else x
    return skip + h


def upsample_time(p, x_BxTxHxWxC, impl: str = "stacked"):
    """Causal temporal 2x: 1 + m frames -> 1 + 2m. A causal conv doubles the channels; frame 0 keeps
    the first half only and every later frame j yields frames 2j - 1 and 2j (Wan's decoder)."""
    y = causal_conv3d(p, x_BxTxHxWxC, impl=impl)
    B, T, H, W, C2 = y.shape
    c = C2 // 2
    first = y[:, :1, ..., :c]
    rest = y[:, 1:].reshape(B, T - 1, H, W, 2, c).transpose(0, 1, 4, 2, 3, 5)
    return jnp.concatenate([first, rest.reshape(B, 2 * (T - 1), H, W, c)], axis=1)


def upsample_space(x_BxTxHxWxC):
    """Nearest-neighbour 2x in H and W."""
    return jnp.repeat(jnp.repeat(x_BxTxHxWxC, 2, axis=-3), 2, axis=-2)
