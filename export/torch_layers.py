"""PyTorch twins of fpjax's layers (fpjax/nn.py, attention.py, conv.py) and the distilled encoder.

Each module's parameter names equal the JAX tree's keys (``nn.Linear`` weight (out, in), Conv2d
OIHW), so a state dict is the checkpoint's arrays under '.'-joined keys (export/names.py maps them,
fpjax.base.model_spec gives their shapes).
Norms, the timestep sinusoid, RoPE and the softmax run in float32 and cast back, as fpjax does, so a
half-precision copy keeps the same numerics where fp16 would lose them.

Shape legend: B batch, N tokens, H heads, K head dim, D width, C channels, h x w pixels.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from fpjax.base import model_spec as ms


class RMSNorm(nn.Module):
    """x / sqrt(mean(x^2) + eps) * weight over ``dim`` (-1 for tokens, 1 for NCHW channels)."""

    def __init__(self, d: int, dim: int = -1):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(d))
        self.dim = dim

    def forward(self, x):
        xf = x.float()
        y = xf * torch.rsqrt(torch.mean(xf * xf, dim=self.dim, keepdim=True) + ms.NORM_EPS)
        w = self.weight.float()
        if self.dim == 1:
            w = w[:, None, None]
        return (y * w).to(x.dtype)


def layernorm(x):
    """LayerNorm over the last axis without affine (biased variance), in float32."""
    xf = x.float()
    mu = xf.mean(-1, keepdim=True)
    var = ((xf - mu) ** 2).mean(-1, keepdim=True)
    return ((xf - mu) * torch.rsqrt(var + ms.NORM_EPS)).to(x.dtype)


def modulate(x, shift, scale):
    return x * (1.0 + scale[:, None]) + shift[:, None]


class MLP(nn.Module):
    """SwiGLU w2(silu(w1 x) * w3 x) (bias-free, LLaMA names) or GELU fc2(gelu(fc1 x)) with exact erf."""

    def __init__(self, d: int, hidden: int, kind: str):
        super().__init__()
        self.kind = kind
        if kind == "swiglu":
            self.w1 = nn.Linear(d, hidden, bias=False)
            self.w2 = nn.Linear(hidden, d, bias=False)
            self.w3 = nn.Linear(d, hidden, bias=False)
        else:
            self.fc1 = nn.Linear(d, hidden)
            self.fc2 = nn.Linear(hidden, d)

    def forward(self, x):
        if self.kind == "swiglu":
            return self.w2(F.silu(self.w1(x)) * self.w3(x))
        return self.fc2(F.gelu(self.fc1(x)))


class TimeEmbed(nn.Module):
    """DiT's sinusoid of 1000 sigma, then Linear-SiLU-Linear: (B,) -> (B, D)."""

    def __init__(self, d: int, freq_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(freq_dim, d)
        self.fc2 = nn.Linear(d, d)
        half = freq_dim // 2
        freqs = torch.exp(-math.log(ms.TIME_MAX_PERIOD) * torch.arange(half, dtype=torch.float32) / half)
        self.register_buffer("freqs", freqs, persistent=False)
        self.odd = freq_dim % 2 == 1

    def forward(self, t_B):
        args = ms.TIME_SCALE * t_B.float()[:, None] * self.freqs
        emb = torch.cat([torch.cos(args), torch.sin(args)], -1)
        if self.odd:
            emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], -1)
        emb = emb.to(self.fc1.weight.dtype)
        return self.fc2(F.silu(self.fc1(emb)))


class AdaLN(nn.Module):
    """SiLU(c) -> linear -> n chunks (shift, scale, gate, ...), as fpjax.nn.adaln (AdaLN-Zero)."""

    def __init__(self, d: int, n_chunks: int):
        super().__init__()
        self.linear = nn.Linear(d, n_chunks * d)
        self.n_chunks = n_chunks

    def forward(self, c):
        return self.linear(F.silu(c)).chunk(self.n_chunks, dim=-1)


class Attention(nn.Module):
    """Per-stream projections of the joint attention: qkv (3 H K, D) stacked q, k, v; proj; qk-norm."""

    def __init__(self, d: int, n_heads: int, head_dim: int, qk_norm: bool):
        super().__init__()
        self.n_heads = n_heads
        self.qkv = nn.Linear(d, 3 * n_heads * head_dim)
        self.proj = nn.Linear(n_heads * head_dim, d)
        if qk_norm:
            self.q_norm = RMSNorm(head_dim)
            self.k_norm = RMSNorm(head_dim)
        self.qk_norm = qk_norm

    def project_qkv(self, x):
        B, N, _ = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.n_heads, -1)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        if self.qk_norm:
            q, k = self.q_norm(q), self.k_norm(k)
        return q, k, v

    def project_out(self, o_BxNxHxK):
        B, N, H, K = o_BxNxHxK.shape
        return self.proj(o_BxNxHxK.reshape(B, N, H * K))


def apply_rope(x_BxNxHxK, cos_NxK2, sin_NxK2):
    """Rotates each channel pair (x[2i], x[2i+1]) by the angle whose cos/sin are given, in float32."""
    x = x_BxNxHxK.float()
    B, N, H, K = x.shape
    x2 = x.reshape(B, N, H, K // 2, 2)
    a, b = x2[..., 0], x2[..., 1]
    cos, sin = cos_NxK2[:, None], sin_NxK2[:, None]
    out = torch.stack([a * cos - b * sin, a * sin + b * cos], -1)
    return out.reshape(B, N, H, K).to(x_BxNxHxK.dtype)


def rope_tables(cfg: ms.ModelConfig):
    """cos, sin (N, K/2) of the 3-D RoPE angles, each axis on its own frequency ladder (fpjax)."""
    pos = torch.from_numpy(ms.positions(cfg))
    parts = []
    for a, d in enumerate(ms.rope_split_3d(cfg.head_dim)):
        inv = torch.from_numpy(cfg.rope_theta ** (-np.arange(0, d, 2, dtype=np.float64) / d)).float()
        parts.append(pos[:, a : a + 1] * inv)
    ang = torch.cat(parts, -1)
    return torch.cos(ang), torch.sin(ang)


def attend(q, k, v, mask=None):
    """softmax(q k^T / sqrt(K)) v per head over (B, N, H, K); masked logits replaced by MASK_VALUE."""
    scale = 1.0 / math.sqrt(q.shape[-1])
    logits = torch.matmul(q.permute(0, 2, 1, 3), k.permute(0, 2, 3, 1)).float() * scale
    if mask is not None:
        logits = torch.where(mask, logits, torch.full_like(logits, ms.MASK_VALUE))
    w = torch.softmax(logits, dim=-1).to(v.dtype)
    return torch.matmul(w, v.permute(0, 2, 1, 3)).permute(0, 2, 1, 3)


class ResBlock2d(nn.Module):
    """x + conv2(silu(norm2(conv1(silu(norm1(x)))))) with channel RMSNorm (fpjax.conv.resblock)."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.norm1 = RMSNorm(c_in, dim=1)
        self.conv1 = nn.Conv2d(c_in, c_out, 3, padding=1)
        self.norm2 = RMSNorm(c_out, dim=1)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1)
        self.shortcut = nn.Conv2d(c_in, c_out, 1) if c_in != c_out else None

    def forward(self, x):
        h = self.conv1(F.silu(self.norm1(x)))
        h = self.conv2(F.silu(self.norm2(h)))
        return (x if self.shortcut is None else self.shortcut(x)) + h


class DistilledEncoder(nn.Module):
    """fpjax.distill: depth (B, H, W) metres -> VAE posterior-mean estimate (B, H/16, W/16, C)."""

    def __init__(self, cfg: ms.DistillConfig):
        super().__init__()
        self.cfg = cfg
        stages, c = {}, 2
        for i, w in enumerate(cfg.widths):
            stages[str(i)] = nn.ModuleDict(
                {"down": nn.Conv2d(c, w, 3, stride=2, padding=1), "res": ResBlock2d(w, w)}
            )
            c = w
        self.stages = nn.ModuleDict(stages)
        self.norm_out = RMSNorm(c, dim=1)
        self.conv_out = nn.Conv2d(c, cfg.latent_channels, 1)

    def forward(self, depth_BxHxW):
        # The VAE's input encoding: an invalid pixel (0 m) is "no return", hence the validity channel.
        valid = (depth_BxHxW > 0).float()
        x = torch.stack([depth_BxHxW.float() * valid / self.cfg.max_range, valid], 1)
        x = x.to(self.conv_out.weight.dtype)
        for stage in self.stages.values():
            x = stage["res"](F.silu(stage["down"](x)))
        z = self.conv_out(F.silu(self.norm_out(x)))
        return z.permute(0, 2, 3, 1)
