"""PyTorch mirror of FlowPilot's deployment path: distilled encoder -> dual-stream MoT -> 3-step Euler.

``MoT`` is fpjax.model.apply as an nn.Module: the same token layout (video stream V_c, V; action
stream P, S, T_p, A, R), per-stream AdaLN-Zero, projections and FFNs around one joint attention with
3-D RoPE and qk-norm, the Phase-1 mask as a finite-valued boolean mask, and the action-only variant.
``Planner`` is the onboard graph exported to ONNX / TensorRT:

    depth (B, 96, 160) m -> DistilledEncoder -> standardise ((z - mean) / std, train/common.py) -> V_c
    V_c, state_goal, speed, prev_ctrl, prev_valid, noise -> Euler on the fixed sigma grid, unrolled
    -> five free control points b3..b7 in metres (denormalized), optionally the future latent.

The sampler is fpjax.flow.sample with its noise passed in (so runs are reproducible and the graph has
no RNG): ``mode="full"`` denoises action and video jointly, ``"frozen"`` holds the video at its noise
with t_v = 1 and returns the one-step estimate eps - v_V. The Euler state and the conditioning
arithmetic stay float32 when the network runs in half precision (``set_compute_dtype``); the host
completes the 8 control points (export/runtime.py).

Shape legend: B batch, F future latent frames, h x w latent grid, C latent channels, N tokens, D width.
"""

from __future__ import annotations

import torch
from torch import nn

from export import torch_sampler
from export.torch_layers import (
    MLP,
    AdaLN,
    Attention,
    DistilledEncoder,
    TimeEmbed,
    apply_rope,
    attend,
    layernorm,
    modulate,
    rope_tables,
)
from fpjax.base import model_spec as ms


def reference_points(p0, v0, a0, T: float):
    """fpjax.bernstein.reference_points: the constrained start, then v0 held -> (B, 8, 3)."""
    k = torch.arange(ms.N_POINTS, dtype=p0.dtype, device=p0.device)[:, None]
    m = torch.clamp(k, max=2.0)
    return p0[:, None] + (k / 7.0) * T * v0[:, None] + (m * (m - 1.0) / 84.0) * T * T * a0[:, None]


def length_scale(speed_B, T: float, scale):
    """s L as fpjax.bernstein.length_scale; ``scale`` a number or the (5, 3) action_scales buffer."""
    return scale * (torch.clamp(speed_B, min=ms.MIN_SPEED_SCALE) * T)[:, None, None]


def denormalize(z_Bx5x3, state_goal, speed_B, T: float, scale):
    """Normalized action latent -> free points b3..b7 in metres (fpjax.bernstein.denormalize)."""
    p0, v0, a0 = state_goal[:, 0:3], state_goal[:, 3:6], state_goal[:, 6:9]
    return reference_points(p0, v0, a0, T)[:, 3:] + length_scale(speed_B, T, scale) * z_Bx5x3


def normalize_conditioning(state_goal, speed_B, prev_ctrl, T: float):
    """SI conditioning -> the model's scaled inputs (fpjax.model.normalize_conditioning)."""
    s = state_goal.float()
    goal = s[:, 16:19] / ms.STATE_SCALE
    norm = torch.sqrt(torch.sum(goal * goal, -1, keepdim=True))
    goal = goal / torch.clamp(norm / ms.GOAL_CLIP, min=1.0)
    state = torch.cat([s[:, 0:12] / ms.STATE_SCALE, s[:, 12:16], goal, s[:, 19:25] / ms.STATE_SCALE], -1)
    base = reference_points(s[:, 0:3], s[:, 3:6], s[:, 6:9], T)
    prev = (prev_ctrl.float() - base) / length_scale(speed_B.float(), T, 1.0)  # no action_scale
    return state, (speed_B.float() / ms.SPEED_SCALE)[:, None], prev.reshape(-1, 3 * ms.N_PREV)


class StreamBlock(nn.Module):
    """One stream's half of an MoT layer: AdaLN-Zero (6 chunks), attention projections, FFN."""

    def __init__(self, cfg: ms.ModelConfig, d: int):
        super().__init__()
        self.adaln = AdaLN(d, 6)
        self.attn = Attention(d, cfg.n_heads, cfg.head_dim, cfg.qk_norm)
        self.mlp = MLP(d, cfg.hidden(d), cfg.ffn)


class Head(nn.Module):
    """DiT's final layer: LayerNorm without affine, AdaLN (shift, scale), linear."""

    def __init__(self, d: int, d_out: int):
        super().__init__()
        self.adaln = AdaLN(d, 2)
        self.linear = nn.Linear(d, d_out)

    def forward(self, x, c):
        shift, scale = self.adaln(c)
        return self.linear(modulate(layernorm(x), shift, scale))


class MoT(nn.Module):
    """fpjax.model.apply: velocity predictions (v_video (B, F, h, w, C) or None, v_action (B, 5, 3))."""

    def __init__(self, cfg: ms.ModelConfig):
        super().__init__()
        self.cfg = cfg
        da = cfg.d_action
        self.t_embed_action = TimeEmbed(da, cfg.time_freq_dim)
        self.state_in = nn.Linear(ms.STATE_DIM, da)
        self.speed_in = nn.Linear(1, da)
        self.prev_in = nn.Linear(3 * ms.N_PREV, da)
        self.prev_null = nn.Parameter(0.02 * torch.randn(da))
        self.action_in = nn.Linear(3, da)
        self.action_pos = nn.Parameter(0.02 * torch.randn(ms.N_FREE, da))
        self.registers = nn.Parameter(0.02 * torch.randn(cfg.n_registers, da))
        self.action_out = Head(da, 3)
        if cfg.video:
            dv = cfg.d_video
            self.video_in = nn.Linear(cfg.patch_dim, dv)
            self.video_type = nn.Parameter(0.02 * torch.randn(2, dv))  # 0: clean V_c, 1: noisy V
            self.t_embed_video = TimeEmbed(dv, cfg.time_freq_dim)
            self.video_out = Head(dv, cfg.patch_dim)
            mask = torch.from_numpy(ms.attention_mask(cfg, "phase1"))
            self.register_buffer("phase1_mask", mask, persistent=False)
        else:
            self.cond_in = nn.Linear(cfg.patch_dim, da)
        dims = {"video": cfg.d_video, "action": da}
        self.blocks = nn.ModuleDict(
            {
                str(i): nn.ModuleDict({s: StreamBlock(cfg, dims[s]) for s in cfg.streams})
                for i in range(cfg.n_layers)
            }
        )
        cos, sin = rope_tables(cfg)
        self.register_buffer("rope_cos", cos, persistent=False)
        self.register_buffer("rope_sin", sin, persistent=False)

    def patchify(self, z_BxTxhxwxC):
        B, T, _, _, C = z_BxTxhxwxC.shape
        (ph, pw), (gh, gw) = self.cfg.patch, self.cfg.grid
        z = z_BxTxhxwxC.reshape(B, T, gh, ph, gw, pw, C).permute(0, 1, 2, 4, 3, 5, 6)
        return z.reshape(B, T * gh * gw, ph * pw * C)

    def unpatchify(self, x_BxNxP, n_frames: int):
        (ph, pw), (gh, gw) = self.cfg.patch, self.cfg.grid
        z = x_BxNxP.reshape(-1, n_frames, gh, gw, ph, pw, self.cfg.latent_channels)
        return z.permute(0, 1, 2, 4, 3, 5, 6).reshape(
            -1, n_frames, gh * ph, gw * pw, self.cfg.latent_channels
        )

    def _layer(self, blocks, xs, cs, mask):
        mods, qs, ks, vs = {}, [], [], []
        for s in self.cfg.streams:
            mods[s] = blocks[s].adaln(cs[s])
            q, k, v = blocks[s].attn.project_qkv(modulate(layernorm(xs[s]), mods[s][0], mods[s][1]))
            qs.append(q), ks.append(k), vs.append(v)
        q, k, v = (torch.cat(t, 1) for t in (qs, ks, vs))
        q, k = (apply_rope(t, self.rope_cos, self.rope_sin) for t in (q, k))
        o = attend(q, k, v, mask)
        out, start = {}, 0
        for s, n in self.cfg.stream_sizes().items():
            _, _, gate1, shift2, scale2, gate2 = mods[s]
            x = xs[s] + gate1[:, None] * blocks[s].attn.project_out(o[:, start : start + n])
            out[s] = x + gate2[:, None] * blocks[s].mlp(modulate(layernorm(x), shift2, scale2))
            start += n
        return out

    def forward(
        self,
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
    ):
        cfg, dt = self.cfg, self.action_in.weight.dtype
        B = state_goal.shape[0]
        state, speed, prev = normalize_conditioning(state_goal, speed_cmd, prev_ctrl, cfg.horizon_s)
        prev = self.prev_in(prev.to(dt))
        prev = torch.where(prev_use[:, None], prev, self.prev_null.to(prev.dtype))
        x_a = torch.cat(
            [
                self.state_in(state.to(dt))[:, None],
                self.speed_in(speed.to(dt))[:, None],
                prev[:, None],
                self.action_in(noisy_action.to(dt)) + self.action_pos,
                self.registers.expand(B, -1, -1),
            ],
            1,
        )
        cond_tokens = self.patchify(cond_latent[:, None].to(dt))
        xs, cs = {"action": x_a}, {"action": self.t_embed_action(t_action)}
        if cfg.video:
            v_c = self.video_in(cond_tokens) + self.video_type[0]
            v = self.video_in(self.patchify(noisy_video.to(dt))) + self.video_type[1]
            xs["video"], cs["video"] = torch.cat([v_c, v], 1), self.t_embed_video(t_video)
        else:
            xs["action"] = torch.cat([self.cond_in(cond_tokens), x_a], 1)
        if mask_mode not in ("full", "phase1"):
            raise ValueError(f"unknown mask mode {mask_mode!r}")
        mask = self.phase1_mask if mask_mode == "phase1" else None
        for i in range(cfg.n_layers):
            xs = self._layer(self.blocks[str(i)], xs, cs, mask)
        a0 = 3 + (0 if cfg.video else cfg.n_cond)  # A follows P, S, T_p in the action stream
        v_action = self.action_out(xs["action"][:, a0 : a0 + ms.N_FREE], cs["action"])
        if not cfg.video:
            return None, v_action
        v_tokens = self.video_out(xs["video"][:, cfg.n_cond :], cs["video"])
        return self.unpatchify(v_tokens, cfg.future_frames), v_action


class Planner(nn.Module):
    """The deployment graph (module docstring). Parameters: ``encoder.*``, ``model.*``; buffers
    ``latent_mean``, ``latent_std`` (float32 always)."""

    def __init__(
        self,
        model_cfg: ms.ModelConfig,
        enc_cfg: ms.DistillConfig,
        *,
        steps: int,  # the sampler's, from the export bundle (the run's sample_steps and sample_shift)
        shift: float,
        mode: str = "full",
        return_future: bool = False,
    ):
        super().__init__()
        if mode not in ("full", "frozen"):
            raise ValueError(f"unknown sampler mode {mode!r}")
        if return_future and not model_cfg.video:
            raise ValueError("the action-only model has no future latent to return")
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        self.model_cfg, self.enc_cfg = model_cfg, enc_cfg
        self.steps, self.shift, self.mode, self.return_future = steps, shift, mode, return_future
        self.grid = [float(s) for s in ms.sigma_grid(steps, shift)]
        self.encoder = DistilledEncoder(enc_cfg)
        self.model = MoT(model_cfg)
        self.register_buffer("latent_mean", torch.zeros(model_cfg.latent_channels))
        self.register_buffer("latent_std", torch.ones(model_cfg.latent_channels))
        # The action latent's scale, from the config (not a weight: no state-dict entry, float32 always).
        scales = torch.from_numpy(model_cfg.action_scales())
        self.register_buffer("action_scales", scales, persistent=False)
        self.folded: torch_sampler.FoldedSampler | None = None  # see fold()

    def set_compute_dtype(self, dtype: torch.dtype) -> Planner:
        """Casts the parameters only: RoPE tables, frequencies and latent statistics stay float32."""
        for p in self.parameters():
            p.data = p.data.to(dtype)
        return self.fold() if self.folded is not None else self

    def fold(self) -> Planner:
        """Computes the sampler's grid-fixed constants from the current weights (export/torch_sampler.py);
        `denoise` then runs on them. Call again after changing the weights (a stale fold is refused)."""
        self.folded = None  # a submodule: its buffers follow .to(device); not in the state dict
        self.folded = torch_sampler.FoldedSampler(self)
        return self

    def _apply(self, fn, recurse=True):  # .to(device), .half(), ...: new tensors, so fold afresh
        out = super()._apply(fn, recurse)
        if getattr(self, "folded", None) is not None:
            self.fold()
        return out

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        out = super().load_state_dict(state_dict, strict=strict, assign=assign)
        if self.folded is not None:
            self.fold()
        return out

    def encode(self, depth_BxHxW):
        """Depth in metres -> standardised V_c latent (B, h, w, C), float32."""
        z = self.encoder(depth_BxHxW).float()
        return (z - self.latent_mean) / self.latent_std

    def denoise(
        self, cond_latent, state_goal, speed_cmd, prev_ctrl, prev_valid, noise_action, noise_video=None
    ):
        """Unrolled Euler from sigma = 1 to 0 -> (normalized free points (B, 5, 3), future latent or None),
        on the folded constants when `fold()` was called (export.torch.build does), else the reference."""
        if self.folded is None:
            return self.denoise_reference(
                cond_latent, state_goal, speed_cmd, prev_ctrl, prev_valid, noise_action, noise_video
            )
        conditioning = normalize_conditioning(state_goal, speed_cmd, prev_ctrl, self.model_cfg.horizon_s)
        return torch_sampler.denoise(self, self.folded, cond_latent, conditioning, prev_valid, noise_action,
                                     noise_video)  # fmt: skip

    def denoise_reference(
        self, cond_latent, state_goal, speed_cmd, prev_ctrl, prev_valid, noise_action, noise_video=None
    ):
        """`denoise` module by module through MoT.forward, every step's AdaLN computed afresh."""
        video, frozen = self.model_cfg.video, self.mode == "frozen"
        if video and noise_video is None:
            raise ValueError("the video model needs noise_video (B, F, h, w, C)")
        B = state_goal.shape[0]
        z_a = noise_action.float()
        z_v = noise_video.float() if video else None
        v_v = None
        for i in range(self.steps):
            sig, dsig = self.grid[i], self.grid[i + 1] - self.grid[i]
            t_v = state_goal.new_full((B,), 1.0 if frozen else sig) if video else None
            v_v, v_a = self.model(
                cond_latent, z_v, t_v, state_goal, speed_cmd,
                prev_ctrl, prev_valid, z_a, state_goal.new_full((B,), sig),
            )  # fmt: skip
            z_a = z_a + dsig * v_a.float()
            if video and not frozen:
                z_v = z_v + dsig * v_v.float()
        if video and frozen:
            z_v = z_v - v_v.float()  # z_v is still the noise: the one-step clean estimate at sigma_V = 1
        return z_a, z_v

    def forward(self, depth, state_goal, speed_cmd, prev_ctrl, prev_valid, noise_action, noise_video=None):
        z_a, z_v = self.denoise(
            self.encode(depth), state_goal, speed_cmd, prev_ctrl, prev_valid, noise_action, noise_video
        )
        free = denormalize(
            z_a, state_goal.float(), speed_cmd.float(), self.model_cfg.horizon_s, self.action_scales
        )
        return (free, z_v) if self.return_future else free
