"""`python -m train.distill`: the distilled conditioning-frame encoder (paper: 21 ms -> 1.5 ms).

A small 2-D CNN (fpjax.distill) regresses the frozen VAE's posterior mean of the conditioning frame
(`vae.encode_frame`), MSE in the standardised latent space the model sees. At the end it reports the
regression error on validation worlds (train.data) and both encoders' latency at batch 1 on this
device (median of 100 jitted calls), and writes run_dir/summary.json.
"""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from fpjax import checkpoint, distill, optim, vae
from fpjax.base import cli
from fpjax.mesh import maybe_initialize_distributed
from train import common, data, loop
from train.bench import call_seconds


@dataclasses.dataclass(frozen=True)
class DistillTrainConfig:
    run_dir: str = "runs/distill"  # checkpoints, metrics.jsonl, summary.json
    data: common.DataConfig = common.DataConfig()
    vae_run: str = ""  # the train.vae run whose latents are distilled (required)
    encoder: distill.DistillConfig = distill.PRESETS["small"]
    loop: loop.LoopConfig = loop.LoopConfig(steps=2000, batch_size=32, ckpt_every=500)
    optim: optim.OptimConfig = optim.OptimConfig(lr=1e-3, warmup_steps=100, ema_decay=0.99)
    eval_batches: int = 4  # validation batches for the final regression error


PRESETS = {
    "small": DistillTrainConfig(),
    "quick": DistillTrainConfig(
        run_dir="runs/quick/distill",
        data=common.DataConfig(sim=("runs/quick/data",), cache_dir="runs/quick/cache"),
        vae_run="runs/quick/vae",
        encoder=distill.PRESETS["tiny"],
        loop=loop.LoopConfig(steps=60, batch_size=8, log_every=10, ckpt_every=60, resume=True),
        optim=optim.OptimConfig(lr=3e-3, warmup_steps=10, ema_decay=0.9),
        eval_batches=2,
    ),
    "base": DistillTrainConfig(
        encoder=distill.PRESETS["base"],
        loop=loop.LoopConfig(steps=20000, batch_size=128, ckpt_every=2000),
        optim=optim.OptimConfig(lr=1e-3, warmup_steps=500),
    ),
}


def _median_ms(fn, *args, runs=100) -> float:
    return float(np.median(call_seconds(lambda: fn(*args), runs, warmup=1)) * 1e3)


def load_encoder(run_dir: str):
    """(EMA params, DistillConfig) of the newest checkpoint of a train.distill run."""
    step = checkpoint.latest_step(run_dir)
    if step is None:
        raise FileNotFoundError(f"{run_dir} holds no train.distill checkpoint")
    saved = checkpoint.load_meta(checkpoint.step_dir(run_dir, step)).config
    dcfg = cli.from_dict(DistillTrainConfig, saved).encoder
    template = distill.init(jax.random.key(0), dcfg)  # shapes only; overwritten by the load
    return common.latest_params(run_dir, template)[0], dcfg


def main(cfg: DistillTrainConfig) -> dict:
    maybe_initialize_distributed()
    if not cfg.vae_run:
        raise ValueError("--vae_run=DIR is required: the frozen VAE whose latents are distilled")
    frozen = common.FrozenVAE(cfg.vae_run)
    if cfg.encoder.latent_channels != frozen.cfg.latent_channels:
        raise ValueError(
            f"encoder.latent_channels={cfg.encoder.latent_channels} but the VAE in {cfg.vae_run} has "
            f"{frozen.cfg.latent_channels}"
        )
    ds = common.build_dataset(cfg.data, cfg.loop.batch_size, cfg.loop.seed)

    def target(depth_BxHxW):
        z = vae.encode_frame(frozen.params, frozen.cfg, depth_BxHxW)
        return jax.lax.stop_gradient(vae.standardize(z, frozen.stats))

    def loss_fn(params, batch, key):
        frame = batch["frame"].astype(jnp.float32)  # training frames arrive as the cache stores them
        z = vae.standardize(distill.apply(params, cfg.encoder, frame), frozen.stats)
        mse = jnp.mean(jnp.square(z - target(frame)))
        return mse, {"mse": mse}

    # Distil on every frame of the clip: all of them are conditioning frames of some sample.
    def frames_of(d, step=0):
        rng = np.random.default_rng([cfg.loop.seed, step])
        return d[np.arange(len(d)), rng.integers(0, d.shape[1], len(d))]

    def batch_at(step):
        return {"frame": frames_of(ds.batch_at(step, depth_dtype=data.FRAME_DTYPE)["depth"], step)}

    state = loop.run(
        cfg.run_dir, cfg.loop, cfg.optim, loss_fn,
        lambda: distill.init(jax.random.key(cfg.loop.seed), cfg.encoder),
        batch_at, dataclasses.asdict(cfg), desc="distill",
    )  # fmt: skip
    params = jax.device_get(optim.ema_params(state.opt))
    held = [frames_of(b["depth"]) for b in ds.val_batches(cfg.eval_batches)]
    nan = float("nan")
    mse = float(np.mean([float(loss_fn(params, {"frame": f}, None)[0]) for f in held])) if held else nan
    var = float(np.mean([float(jnp.var(target(f))) for f in held])) if held else nan
    one = ds.batch_at(0)["depth"][:1, 0]
    summary = {
        "steps": int(state.step),
        "val_mse_standardised": mse,
        "target_variance": var,
        # Weights as arguments, as onboard: closed over, jit would bake them in as constants.
        "vae_encoder_ms": _median_ms(
            jax.jit(lambda p, x: vae.encode_frame(p, frozen.cfg, x)), frozen.params, one
        ),
        "distilled_encoder_ms": _median_ms(
            jax.jit(lambda p, x: distill.apply(p, cfg.encoder, x)), jax.device_put(params), one
        ),
        "device": jax.devices()[0].device_kind,
        "skipped_files": ds.skipped_files,
    }
    common.write_json_atomic(os.path.join(cfg.run_dir, "summary.json"), summary)
    print("distill: " + json.dumps(summary))
    return summary


if __name__ == "__main__":
    cli.run_main(main, DistillTrainConfig, PRESETS, prog="train.distill")
