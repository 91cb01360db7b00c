"""The Planner's Euler loop with everything fixed by the sigma grid folded once, for few kernels.

At batch 1 the exported planner is bound by its kernel count, not its FLOPs: the module-by-module
MoT (export/torch_model.py) launches thousands of small kernels per plan (export.bench counts both
samplers' kernels; results/export_bench*.json hold the figures). On the fixed
grid every flow time is a constant, so `fold(planner)` computes once, from the loaded weights:
  * each step's AdaLN vectors per layer and stream (shift, 1 + scale, gate, twice) and the heads';
    a modulated LayerNorm is then one `F.layer_norm` with (1 + scale, shift) as its affine, and a
    gated residual one `addcmul`;
  * per-token tables for the joint qk-norm and RoPE: the norm's gain w (per stream) is folded into
    the rotation, rope(x * w) = x * (w cos) + swap(x) * (swap(w) sin), so q and k of every stream
    take one RMS normalisation and one rotation per layer;
  * SwiGLU's w1 and w3 joined into one (2 hidden, D) matrix per layer and stream (a copy of the two,
    so the state dict keeps its names): one matmul where the module makes two.
The conditioning tokens (state, speed, previous plan, registers, V_c) are computed once per plan, not
per step; attention is `F.scaled_dot_product_attention` (decomposed to MatMul/Softmax in ONNX, except
that a half-precision ONNX export keeps export/torch_layers.attend's float32 softmax).

Same function as `Planner.denoise_reference` (tests: the two agree, and both match fpjax). The
folded constants are buffers of `FoldedSampler` (float32 but for the gates), outside the state
dict; `Planner` refolds after a load, a move or a dtype change, and refuses to run on weights
changed since (checked per call).

Shape legend: S steps, L layers, B batch, N tokens (joint), H heads, K head dim, D stream width.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from export import torch_layers as tl
from fpjax.base import model_spec as ms


def _weights_token(module: nn.Module) -> tuple:
    """Identity of the current weights: each parameter's storage and in-place version counter."""
    return tuple((p.data_ptr(), p._version, p.dtype, p.device) for p in module.parameters())


def _swap_pairs(x):
    """(x[2i], x[2i+1]) -> (x[2i+1], x[2i]) along the last axis."""
    *lead, K = x.shape
    return x.reshape(*lead, K // 2, 2).flip(-1).reshape(*lead, K)


class FoldedSampler(nn.Module):
    """Buffers: ``mod_<stream>`` (S, L, 6, D), ``head_<stream>`` (S, 2, D) as (1 + scale, shift),
    ``rope_a`` / ``rope_b`` (L, N, 2, 1, K) for q and k, all float32; ``gate_<stream>`` (S, L, 2, D),
    the two gates again in the compute dtype (they scale a residual branch of that dtype); and
    ``w13_<layer>_<stream>`` (2 hidden, D), SwiGLU's joined input weights, in the compute dtype."""

    def __init__(self, planner):
        super().__init__()
        model, cfg = planner.model, planner.model_cfg
        self.streams = tuple(cfg.streams)
        sigmas = planner.grid[:-1]
        frozen = planner.mode == "frozen"
        with torch.no_grad():
            for s in self.streams:
                embed = model.t_embed_video if s == "video" else model.t_embed_action
                head = model.video_out if s == "video" else model.action_out
                mods, heads = [], []
                for sig in sigmas:
                    t = 1.0 if (s == "video" and frozen) else sig
                    c = embed(torch.full((1,), t, dtype=torch.float32, device=self._device(model)))
                    per_layer = []
                    for i in range(cfg.n_layers):
                        sh1, sc1, g1, sh2, sc2, g2 = (m[0].float() for m in model.blocks[str(i)][s].adaln(c))
                        per_layer.append(torch.stack([1 + sc1, sh1, g1, 1 + sc2, sh2, g2]))
                    mods.append(torch.stack(per_layer))
                    shift, scale = (m[0].float() for m in head.adaln(c))
                    heads.append(torch.stack([1 + scale, shift]))
                self.register_buffer(f"mod_{s}", torch.stack(mods), persistent=False)
                dt = model.action_in.weight.dtype
                self.register_buffer(f"gate_{s}", torch.stack(mods)[:, :, [2, 5]].to(dt), persistent=False)
                self.register_buffer(f"head_{s}", torch.stack(heads), persistent=False)
            self.w13 = {}  # (layer, stream) -> buffer name; GELU MLPs have one input matmul already
            for i in range(cfg.n_layers):
                for s in self.streams:
                    mlp = model.blocks[str(i)][s].mlp
                    if mlp.kind == "swiglu":
                        self.w13[i, s] = f"w13_{i}_{s}"
                        w13 = torch.cat([mlp.w1.weight, mlp.w3.weight]).detach().clone()
                        self.register_buffer(self.w13[i, s], w13, persistent=False)
            rope_a, rope_b = self._rope_tables(model, cfg)
            self.register_buffer("rope_a", rope_a, persistent=False)
            self.register_buffer("rope_b", rope_b, persistent=False)
        self.token = _weights_token(planner)

    @staticmethod
    def _device(model):
        return next(model.parameters()).device

    @staticmethod
    def _rope_tables(model, cfg):
        """(rope_a, rope_b), each (L, N, 2, 1, K): the rotation with each stream's qk-norm gains in it."""
        K = cfg.head_dim
        cos = model.rope_cos.float().repeat_interleave(2, -1)  # (N, K): each pair's angle twice
        sign = torch.tensor([-1.0, 1.0] * (K // 2), device=cos.device)  # out[2i] = a cos - b sin
        sin = model.rope_sin.float().repeat_interleave(2, -1) * sign
        one = torch.ones(K, device=cos.device)
        a, b = [], []
        for i in range(cfg.n_layers):
            wq, wk = [], []
            for s, n in cfg.stream_sizes().items():
                attn = model.blocks[str(i)][s].attn
                q = attn.q_norm.weight.float() if cfg.qk_norm else one
                k = attn.k_norm.weight.float() if cfg.qk_norm else one
                wq.append(q.expand(n, K)), wk.append(k.expand(n, K))
            w = torch.stack([torch.cat(wq), torch.cat(wk)], 1)  # (N, 2, K)
            a.append((w * cos[:, None]).unsqueeze(2))
            b.append((_swap_pairs(w) * sin[:, None]).unsqueeze(2))
        return torch.stack(a), torch.stack(b)

    def check(self, planner) -> None:
        if _weights_token(planner) != self.token:
            raise RuntimeError(
                "Planner: the weights changed since the sampler was folded; call planner.fold() after "
                "changing them (export.torch.build folds once, after loading and the dtype cast)"
            )


def _attention(q, k, v, half_export: bool):
    """Joint attention over (B, N, H, K) -> (B, N, H * K)."""
    B, N, H, K = q.shape
    if half_export:  # the explicit float32 softmax of the half-precision graph (export.onnx)
        o = tl.attend(q, k, v)
    else:
        o = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2))
        o = o.transpose(1, 2)
    return o.reshape(B, N, H * K)


def _modulated_norm(x, weight, bias):
    """LayerNorm without affine, then x * (1 + scale) + shift, as one affine LayerNorm in float32,
    cast back to x's type. Half-precision input is cast up too: CUDA's LayerNorm refuses a half input
    with a float32 affine (the CPU's accepts it), and ONNX's LayerNormalization wants one type."""
    return F.layer_norm(x.float(), (x.shape[-1],), weight.float(), bias.float(), ms.NORM_EPS).to(x.dtype)


def _mlp(folded: FoldedSampler, mlp: tl.MLP, i: int, s: str, x):
    """The block's MLP, SwiGLU through the joined w13."""
    if (i, s) not in folded.w13:
        return mlp(x)
    a, b = F.linear(x, getattr(folded, folded.w13[i, s])).split(mlp.w2.in_features, -1)  # static sizes
    return mlp.w2(F.silu(a) * b)


def _layer(planner, folded: FoldedSampler, i: int, step: int, xs: dict, half_export: bool) -> dict:
    model, cfg = planner.model, planner.model_cfg
    B, H, K = next(iter(xs.values())).shape[0], cfg.n_heads, cfg.head_dim
    mods = {s: getattr(folded, f"mod_{s}")[step, i] for s in folded.streams}
    gates = {s: getattr(folded, f"gate_{s}")[step, i] for s in folded.streams}
    qkv = torch.cat(
        [
            model.blocks[str(i)][s]
            .attn.qkv(_modulated_norm(xs[s], mods[s][0], mods[s][1]))
            .reshape(B, xs[s].shape[1], 3, H, K)
            for s in folded.streams
        ],
        1,
    )  # (B, N, 3, H, K)
    qk = qkv[:, :, :2].float()
    if cfg.qk_norm:
        qk = qk * torch.rsqrt(torch.mean(qk * qk, -1, keepdim=True) + ms.NORM_EPS)
    qk = torch.addcmul(qk * folded.rope_a[i], _swap_pairs(qk), folded.rope_b[i]).to(qkv.dtype)
    o = _attention(qk[:, :, 0], qk[:, :, 1], qkv[:, :, 2], half_export)
    out, start = {}, 0
    for s, n in cfg.stream_sizes().items():
        blk, m, g = model.blocks[str(i)][s], mods[s], gates[s]
        x = torch.addcmul(xs[s], g[0], blk.attn.proj(o[:, start : start + n]))
        out[s] = torch.addcmul(x, g[1], _mlp(folded, blk.mlp, i, s, _modulated_norm(x, m[3], m[4])))
        start += n
    return out


def denoise(
    planner, folded: FoldedSampler, cond_latent, conditioning, prev_valid, noise_action, noise_video=None
):
    """`Planner.denoise` on the folded constants -> (normalized free points (B, 5, 3), z_v or None);
    ``conditioning``: torch_model.normalize_conditioning's (state, speed, prev). z_v is the future
    latent only where the planner returns it (``return_future``); the video head is skipped otherwise."""
    folded.check(planner)
    model, cfg = planner.model, planner.model_cfg
    video, frozen = cfg.video, planner.mode == "frozen"
    if video and noise_video is None:
        raise ValueError("the video model needs noise_video (B, F, h, w, C)")
    dt = model.action_in.weight.dtype
    half_export = dt != torch.float32 and torch.onnx.is_in_onnx_export()
    state, speed, prev = conditioning
    B = state.shape[0]
    # Once per plan: the tokens that do not depend on the step.
    prev = model.prev_in(prev.to(dt))
    prev = torch.where(prev_valid[:, None], prev, model.prev_null.to(prev.dtype))
    prefix = [model.state_in(state.to(dt))[:, None], model.speed_in(speed.to(dt))[:, None], prev[:, None]]
    registers = model.registers.expand(B, -1, -1)
    cond_tokens = model.patchify(cond_latent[:, None].to(dt))
    if video:
        v_c = model.video_in(cond_tokens) + model.video_type[0]
    else:
        prefix = [model.cond_in(cond_tokens), *prefix]
    prefix = torch.cat(prefix, 1)
    a0 = prefix.shape[1]  # A follows the prefix in the action stream
    z_a = noise_action.float()
    z_v = noise_video.float() if video else None
    v_v = None
    for step in range(planner.steps):
        dsig = planner.grid[step + 1] - planner.grid[step]
        a_tokens = model.action_in(z_a.to(dt)) + model.action_pos
        xs = {"action": torch.cat([prefix, a_tokens, registers], 1)}
        if video:
            v = model.video_in(model.patchify(z_v.to(dt))) + model.video_type[1]
            xs["video"] = torch.cat([v_c, v], 1)
        for i in range(cfg.n_layers):
            xs = _layer(planner, folded, i, step, xs, half_export)
        h = folded.head_action[step]
        v_a = model.action_out.linear(_modulated_norm(xs["action"][:, a0 : a0 + ms.N_FREE], h[0], h[1]))
        z_a = torch.add(z_a, v_a.float(), alpha=dsig)
        # The video head where its output is read: every step but the last of the full sampler, and
        # the last (frozen: the only one) where the planner returns the future latent.
        last = step == planner.steps - 1
        if video and (planner.return_future if last else not frozen):
            h = folded.head_video[step]
            tokens = model.video_out.linear(_modulated_norm(xs["video"][:, cfg.n_cond :], h[0], h[1]))
            v_v = model.unpatchify(tokens, cfg.future_frames).float()
            if not frozen:
                z_v = torch.add(z_v, v_v, alpha=dsig)
    if video and frozen and v_v is not None:
        z_v = z_v - v_v  # z_v is still the noise: the one-step clean estimate at sigma_V = 1
    return z_a, z_v
