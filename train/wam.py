"""Training of the world-action model, shared by Phase 1 and Phase 2 (paper Sec. III-F).

Phase 1 (world-modelling pretraining): video loss only, the Phase-1 attention mask, pyramid data.
Phase 2 (world-action alignment): initialised from a Phase-1 run, both losses, full joint attention,
expert labels. Both encode the 9-frame depth clip with the frozen VAE inside the jitted step
(train.common.encode_clip), so data augmentation or new data need no latent cache.

After training, `plan_error` measures the run's sampler (`sample_steps`, `sample_shift`: saved in
config.json, so evaluation and export plan the same way) against the expert labels on validation
batches (worlds training never drew, train.data): mean distance in metres between the sampled and
the expert trajectory over the horizon, and again with each row's depth taken from another row
(``plan_error_other_depth_m``: how much the plan rests on the camera); `val_loss` gives the training
losses on the same batches.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np

from fpjax import bernstein, flow, optim
from fpjax import model as M
from fpjax import statevec as sv
from fpjax.mesh import maybe_initialize_distributed
from train import common, latent_cache, loop


@dataclasses.dataclass(frozen=True)
class WAMTrainConfig:
    run_dir: str = "runs/phase2"  # where checkpoints, metrics.jsonl and summary.json go
    phase: int = 2  # 1: video loss, Phase-1 mask; 2: both losses, full attention
    data: common.DataConfig = common.DataConfig()
    vae_run: str = ""  # a train.vae run directory (required)
    init_from: str = ""  # Phase 2: a train.phase1 run directory (empty: from scratch)
    model: M.ModelConfig = M.PRESETS["small"]
    loop: loop.LoopConfig = loop.LoopConfig(steps=2000, batch_size=32, ckpt_every=500)
    optim: optim.OptimConfig = optim.OptimConfig(lr=3e-4, warmup_steps=100, ema_decay=0.995)
    lam: float = 1.0  # weight of the video loss
    p_drop_prev: float = flow.P_DROP_PREV  # P(previous-trajectory token -> null embedding), CFG-style
    # Each sample's action error weighed by (speed / flow.V_REF)^p (flow.loss); 2: errors in metres.
    action_speed_power: float = 0.0
    eval_batches: int = 2  # validation batches for the end-of-run plan error and losses
    sample_steps: int = flow.SAMPLE_STEPS  # Euler steps of the sampler (paper: 3); eval and export use it
    sample_shift: float = flow.SAMPLE_SHIFT  # the sampler grid's shift (1: uniform)
    cache_latents: bool = True  # encode every sample once (train.latent_cache) instead of every step

    def __post_init__(self):
        if self.phase not in (1, 2):
            raise ValueError(f"WAMTrainConfig.phase={self.phase!r} must be 1 or 2")
        if self.phase == 1 and not self.model.video:
            raise ValueError(
                "Phase 1 trains the video stream: the action-only model (model.video=False) has none"
            )
        if self.lam < 0:
            raise ValueError(f"WAMTrainConfig.lam={self.lam!r} must be >= 0")
        if self.sample_steps < 1 or self.sample_shift <= 0:
            raise ValueError(
                f"WAMTrainConfig needs sample_steps >= 1 and sample_shift > 0, got {self.sample_steps}, "
                f"{self.sample_shift}"
            )


def model_batch(frozen: common.FrozenVAE | None, vae_params, batch):
    """Training sample (DESIGN.md) -> flow.loss inputs, latents from the frozen VAE (or, where the batch
    carries them, from train.latent_cache: the same numbers, encoded once)."""
    if latent_cache.LATENT_KEY in batch:
        lat = batch[latent_cache.LATENT_KEY]
    else:
        lat = common.encode_clip(vae_params, frozen.cfg, frozen.stats, batch["depth"])
    out = {k: batch[k] for k in ("state_goal", "speed_cmd", "prev_ctrl", "prev_valid", "label_free")}
    out.update(cond_latent=lat[:, 0], future_latent=lat[:, 1:])
    return out


def make_loss(cfg: WAMTrainConfig, frozen: common.FrozenVAE, vae_params=None):
    """loss_fn(params, batch, key) of the phase. vae_params (default frozen.params) encode batches
    without cached latents; pass them traced where the loss is jitted on such batches, else jit bakes
    the VAE's weights into the program as constants."""
    phase1 = cfg.phase == 1
    vae_params = frozen.params if vae_params is None else vae_params

    def loss_fn(params, batch, key):
        fb = model_batch(frozen, vae_params, batch)
        return flow.loss(
            params,
            cfg.model,
            key,
            fb,
            lam=cfg.lam,
            mask_mode="phase1" if phase1 else "full",
            action_loss=not phase1,
            video_loss=True,
            p_drop_prev=cfg.p_drop_prev,
            action_speed_power=cfg.action_speed_power,
        )

    return loss_fn


def check_latents(cfg: WAMTrainConfig, frozen: common.FrozenVAE) -> None:
    z = jax.eval_shape(lambda: common.encode_clip(frozen.params, frozen.cfg, frozen.stats,
                                                  jnp.zeros((1, 9, 96, 160))))  # fmt: skip
    want = (1, 1 + cfg.model.future_frames, *cfg.model.latent_hw, cfg.model.latent_channels)
    if tuple(z.shape) != want:
        raise ValueError(
            f"the VAE in {cfg.vae_run} gives latents {tuple(z.shape)} but the model expects {want}: "
            "set --model.latent_channels / latent_hw / future_frames to match"
        )


def initial_params(cfg: WAMTrainConfig):
    fresh = M.init(jax.random.key(cfg.loop.seed), cfg.model)
    if not cfg.init_from:
        return fresh
    params, _ = common.latest_params(cfg.init_from, fresh)
    return params


def plan_error(params, cfg: WAMTrainConfig, frozen: common.FrozenVAE, batches, key) -> dict:
    """Mean |p_sampled(t) - p_expert(t)| over the horizon (m), full and depth-frozen sampling, and
    full sampling from another row's depth image (``other_depth``, same states and noise): how much
    the plan rests on what the camera sees. Near ``full``, the model plans from the state alone."""
    t = np.linspace(0.0, cfg.model.horizon_s, 17)
    # (name, sampler mode, depth from another row): action-only has no depth to freeze; other_depth
    # plans each row from the previous row's depth image (another world's view).
    variants = [("full", "full", False), ("frozen", "frozen", False), ("other_depth", "full", True)]
    variants = [v for v in variants if cfg.model.video or v[1] != "frozen"]

    # Weights are arguments, not closed over: closed over, they are baked into the program as constants.
    @jax.jit
    def err(params, vae_params, batch, k):
        fb = model_batch(frozen, vae_params, batch)
        sg = fb["state_goal"]
        p0, v0, a0 = sg[:, sv.P0], sg[:, sv.V0], sg[:, sv.A0]
        ref = bernstein.position(bernstein.full_points(p0, v0, a0, fb["label_free"]), t)
        out = {}
        for name, mode, other in variants:
            cond = jnp.roll(fb["cond_latent"], 1, axis=0) if other else fb["cond_latent"]
            s = flow.sample(
                params, cfg.model, k, cond_latent=cond, state_goal=sg,
                speed_cmd=fb["speed_cmd"], prev_ctrl=fb["prev_ctrl"], prev_valid=fb["prev_valid"],
                steps=cfg.sample_steps, shift=cfg.sample_shift, mode=mode,
            )  # fmt: skip
            out[name] = jnp.mean(jnp.linalg.norm(bernstein.position(s["ctrl"], t) - ref, axis=-1))
        return out

    errs = []
    for i, b in enumerate(batches):
        errs.append(jax.device_get(err(params, frozen.params, b, jax.random.fold_in(key, i))))
    return {f"plan_error_{n}_m": float(np.mean([e[n] for e in errs])) for n, _, _ in variants}


def val_loss(params, cfg: WAMTrainConfig, frozen: common.FrozenVAE, batches, key) -> dict:
    """The training objective's terms on validation batches (the flow-matching noise drawn per batch)."""
    # Validation batches carry depth, not cached latents: the VAE's weights go in as an argument.
    loss_fn = jax.jit(lambda p, vp, b, k: make_loss(cfg, frozen, vp)(p, b, k))
    rows = [jax.device_get(loss_fn(params, frozen.params, b, jax.random.fold_in(key, i)))
            for i, b in enumerate(batches)]  # fmt: skip
    out = {"val_loss": float(np.mean([float(r[0]) for r in rows]))}
    for k in ("loss_action", "loss_video"):
        if k in rows[0][1]:
            out[f"val_{k}"] = float(np.mean([float(r[1][k]) for r in rows]))
    return out


def train(cfg: WAMTrainConfig, desc: str) -> dict:
    maybe_initialize_distributed()
    if not cfg.vae_run:
        raise ValueError("--vae_run=DIR is required: a train.vae run directory (the frozen VAE)")
    frozen = common.FrozenVAE(cfg.vae_run)
    check_latents(cfg, frozen)
    ds = common.build_dataset(cfg.data, cfg.loop.batch_size, cfg.loop.seed)
    source = ds.batch_at
    if cfg.cache_latents:
        lat = latent_cache.build(ds, frozen, cfg.data.cache_dir)
        source = latent_cache.LatentBatches(ds, lat).batch_at
    loader = ds.loader(source)  # batches gathered ahead while the device trains
    try:
        state = loop.run(
            cfg.run_dir,
            cfg.loop,
            cfg.optim,
            make_loss(cfg, frozen),
            lambda: initial_params(cfg),
            loader,
            dataclasses.asdict(cfg),
            desc=desc,
            flag_prefix="wam.loop." if desc == "phase2" else "loop.",  # the flag the user types
        )
    finally:
        loader.close()
    params = jax.device_get(optim.ema_params(state.opt))
    summary = {"steps": int(state.step), "params": M.count_params(params), **ds.split_summary(),
               "skipped_steps": int(state.skipped), "skipped_files": ds.skipped_files}  # fmt: skip
    rows = loop.metrics_rows(cfg.run_dir)  # process 0's log: another host may see none
    last = rows[-1] if rows else {}
    summary.update({k: last[k] for k in ("loss", "loss_action", "loss_video") if k in last})
    summary.update(common.loss_tail(cfg.run_dir))
    val = ds.val_batches(cfg.eval_batches)
    if val:
        summary.update(val_loss(params, cfg, frozen, val, jax.random.key(cfg.loop.seed + 2)))
    if val and cfg.phase == 2:
        summary.update(plan_error(params, cfg, frozen, val, jax.random.key(cfg.loop.seed + 1)))
    common.write_json_atomic(os.path.join(cfg.run_dir, "summary.json"), summary)
    return summary
