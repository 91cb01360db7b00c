"""A trained FlowPilot run as a planner: depth + state-goal + speed + previous plan -> 8 control points.

`Policy(run_dir)` loads the newest checkpoint of a train.phase2 run (EMA weights), its config, and
the frozen VAE it was trained with. It samples with the run's own sampler settings (`sample_steps`,
`sample_shift` of its config.json, as export.torch does) unless `steps` / `shift` override them.
The conditioning latent V_c is the VAE's posterior mean of the current frame (`vae.encode_frame`,
exactly latent frame 0 of the training clip) standardised like in training, or the distilled
encoder's regression of it when a train.distill run is given (the onboard path). `mode="frozen"` is
the paper's depth-frozen inference; an action-only run (model.video=False) plans the same way
without a video stream. With `samples=K > 1` the planner draws K plans per replan (V_c encoded once)
and flies the one the current depth image clears best (train.rank).

Shapes: B batch, K samples per world, H x W depth, h x w x C latent grid.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fpjax import checkpoint, distill, flow, vae
from fpjax import model as M
from fpjax.base import cli
from train import common, rank
from train.wam import WAMTrainConfig


class Policy:
    def __init__(
        self, run_dir: str, mode: str = "full", steps: int | None = None, distill_run: str = "",
        shift: float | None = None, samples: int = 1, prev_plan: bool = True,
    ):  # fmt: skip
        if samples < 1:
            raise ValueError(f"Policy(samples={samples!r}): at least one plan per replan")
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
        self.mode = mode
        self.samples = samples
        # False: every replan takes the previous-plan token's null embedding (the condition Phase 2's
        # dropout trains with probability p_drop_prev), whatever the observation holds.
        self.prev_plan = prev_plan
        self.steps = self.train_cfg.sample_steps if steps is None else steps
        self.shift = self.train_cfg.sample_shift if shift is None else shift
        self._folded = self._weights = None
        self.distill = None
        if distill_run:
            from train.distill import load_encoder

            self.distill = load_encoder(distill_run)

    def consts(self) -> dict:
        """Every array the policy reads: the model's and the encoder's weights, latent statistics."""
        if self._folded is None:  # once per load: the AdaLN modulations of the sampler's fixed grid
            self._folded = flow.fold_schedule(self.params, self.cfg, self.steps, self.mode, self.shift)
            self._weights = flow.sampling_weights(self.params)  # w1/w3 joined, a few stacked arrays
        return {
            "model": self._weights,
            "folded": self._folded,
            "vae": self.vae.params,
            "stats": self.vae.stats,
            "distill": None if self.distill is None else self.distill[0],
        }

    def cond_latent(self, depth_BxHxW, consts=None):
        """Standardised V_c latent (B, h, w, C) of the current depth frame."""
        c = self.consts() if consts is None else consts
        if self.distill is not None:
            z = distill.apply(c["distill"], self.distill[1], depth_BxHxW)
        else:
            z = vae.encode_frame(c["vae"], self.vae.cfg, depth_BxHxW)
        return vae.standardize(z, c["stats"])

    def plan(self, key, depth_BxHxW, state_goal, speed_cmd, prev_ctrl, prev_valid, consts=None,
             cond_latent=None) -> dict:  # fmt: skip
        """flow.sample's outputs: 'ctrl' (B, 8, 3) in the ego frame, 'free', 'future_latent'.
        ``consts`` (default: this policy's own, see `consts`) lets jit take the weights as arguments;
        ``cond_latent`` (default: encoded from the depth) skips the encoder."""
        c = self.consts() if consts is None else consts
        if cond_latent is None:
            cond_latent = self.cond_latent(depth_BxHxW, c)
        if not self.prev_plan:
            prev_valid = jnp.zeros_like(prev_valid)
        return flow.sample(
            c["model"],
            self.cfg,
            key,
            cond_latent=cond_latent,
            state_goal=state_goal,
            speed_cmd=speed_cmd,
            prev_ctrl=prev_ctrl,
            prev_valid=prev_valid,
            steps=self.steps,
            mode=self.mode,
            shift=self.shift,
            folded=c["folded"],
        )

    def planner(self, consts=None):
        """An envs.closed_loop.Planner reading only the observation; its weights are its `consts`
        (closed_loop.jit_run passes them as arguments)."""
        from envs.closed_loop import stateless

        c = self.consts() if consts is None else consts

        def plan_fn(state, key):
            o = state.obs
            if self.samples == 1:
                return self.plan(key, o.depth_HxW, o.state_goal_25, o.speed_cmd, o.prev_ctrl_8x3,
                                 o.prev_valid, c)["ctrl"]  # fmt: skip
            return self.plan_ranked(key, o, state.cfg.camera, c)[0]

        return stateless(plan_fn)._replace(consts=c, rebind=self.planner)

    def plan_ranked(self, key, obs, cam, consts=None):
        """`samples` plans per world in one sampler call, ranked on the depth image (train.rank)
        -> (ctrl_Bx8x3, best_B, cost_BxK, ctrl_BxKx8x3)."""
        c = self.consts() if consts is None else consts
        B, K = obs.depth_HxW.shape[0], self.samples

        def rep(x):  # world b's rows at b*K .. b*K + K - 1
            return jnp.repeat(x, K, axis=0)

        z = rep(self.cond_latent(obs.depth_HxW, c))
        out = self.plan(key, None, rep(obs.state_goal_25), rep(obs.speed_cmd), rep(obs.prev_ctrl_8x3),
                        rep(obs.prev_valid), c, cond_latent=z)  # fmt: skip
        ctrl_BxKx8x3 = out["ctrl"].reshape(B, K, *out["ctrl"].shape[1:])
        ctrl, best, cost = rank.rank(ctrl_BxKx8x3, obs, cam)
        return ctrl, best, cost, ctrl_BxKx8x3

    def decode_future(self, cond_latent, future_latent):
        """Standardised V_c and future latents -> the 9 depth frames the VAE decodes (diagnostics)."""
        z = vae.unstandardize(jnp.concatenate([cond_latent[:, None], future_latent], axis=1), self.vae.stats)
        return vae.decode(self.vae.params, self.vae.cfg, z)
