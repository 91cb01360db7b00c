"""A trained FlowPilot run as a planner: depth + state-goal + speed + previous plan -> 8 control points.

`Policy(run_dir)` loads the newest checkpoint of a train.phase2 run (EMA weights), its config, and
the frozen VAE it was trained with. The conditioning latent V_c is the VAE's posterior mean of the
current frame (`vae.encode_frame`, exactly latent frame 0 of the training clip) standardised like in
training, or the distilled encoder's regression of it when a train.distill run is given (the
onboard path). `mode="frozen"` is the paper's depth-frozen inference; an action-only run (model
.video=False) plans the same way without a video stream.

Shapes: B batch, H x W depth, h x w x C latent grid.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fpjax import checkpoint, distill, flow, vae
from fpjax import model as M
from train import cli, common
from train.wam import WAMTrainConfig


class Policy:
    def __init__(self, run_dir: str, mode: str = "full", steps: int = 3, distill_run: str = ""):
        step = checkpoint.latest_step(run_dir)
        if step is None:
            raise FileNotFoundError(f"{run_dir} holds no checkpoint of a train.phase2 run")
        saved = checkpoint.load_meta(checkpoint.step_dir(run_dir, step)).config
        self.train_cfg = cli.from_dict(WAMTrainConfig, saved)
        self.cfg: M.ModelConfig = self.train_cfg.model
        if mode == "frozen" and not self.cfg.video:
            raise ValueError(f"{run_dir} is an action-only model: it has no depth stream to freeze")
        template = M.init(jax.random.key(0), self.cfg)  # shapes only; overwritten by the load
        self.params, _ = common.latest_params(run_dir, template)
        self.vae = common.FrozenVAE(self.train_cfg.vae_run)
        self.mode, self.steps = mode, steps
        self.distill = None
        if distill_run:
            from train.distill import load_encoder

            self.distill = load_encoder(distill_run)

    def cond_latent(self, depth_BxHxW):
        """Standardised V_c latent (B, h, w, C) of the current depth frame."""
        if self.distill is not None:
            dparams, dcfg = self.distill
            z = distill.apply(dparams, dcfg, depth_BxHxW)
        else:
            z = vae.encode_frame(self.vae.params, self.vae.cfg, depth_BxHxW)
        return vae.standardize(z, self.vae.stats)

    def plan(self, key, depth_BxHxW, state_goal, speed_cmd, prev_ctrl, prev_valid) -> dict:
        """flow.sample's outputs: 'ctrl' (B, 8, 3) in the ego frame, 'free', 'future_latent'."""
        return flow.sample(
            self.params,
            self.cfg,
            key,
            cond_latent=self.cond_latent(depth_BxHxW),
            state_goal=state_goal,
            speed_cmd=speed_cmd,
            prev_ctrl=prev_ctrl,
            prev_valid=prev_valid,
            steps=self.steps,
            mode=self.mode,
        )

    def planner(self):
        """An envs.closed_loop.Planner reading only the observation."""
        from envs.closed_loop import stateless

        def plan_fn(state, key):
            o = state.obs
            return self.plan(key, o.depth_HxW, o.state_goal_25, o.speed_cmd, o.prev_ctrl_8x3, o.prev_valid)[
                "ctrl"
            ]

        return stateless(plan_fn)

    def decode_future(self, cond_latent, future_latent):
        """Standardised V_c and future latents -> the 9 depth frames the VAE decodes (diagnostics)."""
        z = vae.unstandardize(jnp.concatenate([cond_latent[:, None], future_latent], axis=1), self.vae.stats)
        return vae.decode(self.vae.params, self.vae.cfg, z)
