"""`python -m train.vae`: train the depth-video VAE (L1 in metres on valid pixels + KL), then freeze it.

At the end it measures, on validation batches (worlds training never drew, train.data), the
reconstruction error in metres of the future frames, over all valid pixels and at object boundaries
(fpjax.vae.edge_l1), against the copy-the-last-frame baseline (predict every future frame as the
conditioning frame), and whether the training loss had flattened (`loss_tail_change`: the trend over
the last 20 % of steps relative to the loss there). It stores the per-channel latent statistics that
standardise the model's latents (train.common.STATS_FILE). Metrics: run_dir/metrics.jsonl, summary:
run_dir/summary.json.
"""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from fpjax import optim, vae
from fpjax.mesh import maybe_initialize_distributed
from train import common, data, loop


@dataclasses.dataclass(frozen=True)
class VAETrainConfig:
    run_dir: str = "runs/vae"  # checkpoints, metrics.jsonl, summary.json, latent_stats.json
    data: common.DataConfig = common.DataConfig()
    vae: vae.VAEConfig = vae.PRESETS["small"]
    loop: loop.LoopConfig = loop.LoopConfig(steps=2000, batch_size=16, ckpt_every=500)
    optim: optim.OptimConfig = optim.OptimConfig(lr=1e-3, warmup_steps=100, ema_decay=0.99)
    eval_batches: int = 4  # validation batches for the final reconstruction error


PRESETS = {
    "small": VAETrainConfig(),
    "tiny": VAETrainConfig(
        vae=vae.PRESETS["tiny"],
        loop=loop.LoopConfig(steps=20, batch_size=4, log_every=5, ckpt_every=10),
        optim=optim.OptimConfig(lr=2e-3, warmup_steps=5, ema_decay=0.9),
        eval_batches=1,
    ),
    "quick": VAETrainConfig(
        run_dir="runs/quick/vae",
        data=common.DataConfig(sim=("runs/quick/data",), cache_dir="runs/quick/cache"),
        vae=vae.PRESETS["tiny"],
        loop=loop.LoopConfig(steps=60, batch_size=4, log_every=10, ckpt_every=60, resume=True),
        optim=optim.OptimConfig(lr=3e-3, warmup_steps=10, ema_decay=0.9),
        eval_batches=2,
    ),
    "base": VAETrainConfig(
        vae=vae.PRESETS["base"],
        loop=loop.LoopConfig(steps=20000, batch_size=64, compute_dtype="bfloat16", ckpt_every=2000),
        optim=optim.OptimConfig(lr=5e-4, warmup_steps=500),
    ),
}


def evaluate(params, cfg: vae.VAEConfig, batches) -> dict:
    """Future-frame L1 (m, valid pixels) of the VAE reconstruction and of copying the last frame."""

    @jax.jit
    def errors(depth):
        mean, _ = vae.encode(params, cfg, depth)
        recon = vae.decode(params, cfg, mean)
        fut, fut_hat = depth[:, 1:], recon[:, 1:]
        copy = jnp.broadcast_to(depth[:, :1], fut.shape)
        return (vae.l1_valid(fut_hat, fut), vae.l1_valid(copy, fut), vae.l1_valid(recon, depth),
                vae.edge_l1(fut_hat, fut), vae.edge_l1(copy, fut))  # fmt: skip

    out = np.array([[float(x) for x in errors(d)] for d in batches])
    return {
        "vae_future_l1_m": float(out[:, 0].mean()),
        "copy_last_frame_l1_m": float(out[:, 1].mean()),
        "vae_all_frames_l1_m": float(out[:, 2].mean()),
        "vae_future_edge_l1_m": float(out[:, 3].mean()),
        "copy_last_frame_edge_l1_m": float(out[:, 4].mean()),
    }


def main(cfg: VAETrainConfig) -> dict:
    maybe_initialize_distributed()
    ds = common.build_dataset(cfg.data, cfg.loop.batch_size, cfg.loop.seed)
    vcfg = cfg.vae

    def loss_fn(params, batch, key):  # clips arrive as the cache stores them; the cast is the device's
        return vae.loss(params, vcfg, key, batch["depth"].astype(jnp.float32))

    loader = ds.loader(lambda step: {"depth": ds.batch_at(step, depth_dtype=data.FRAME_DTYPE)["depth"]})
    try:
        state = loop.run(
            cfg.run_dir,
            cfg.loop,
            cfg.optim,
            loss_fn,
            lambda: vae.init(jax.random.key(cfg.loop.seed), vcfg),
            loader,
            dataclasses.asdict(cfg),
            desc="vae",
        )
    finally:
        loader.close()
    params = jax.device_get(optim.ema_params(state.opt))
    # The latent statistics standardise what the model trains on: measured on training draws.
    train_draws = [ds.batch_at(10**9 + i)["depth"] for i in range(cfg.eval_batches)]
    stats = common.latent_stats(params, vcfg, train_draws)
    common.write_json_atomic(os.path.join(cfg.run_dir, common.STATS_FILE), stats)
    val = [b["depth"] for b in ds.val_batches(cfg.eval_batches)]
    summary = {"steps": int(state.step), **ds.split_summary(), **(evaluate(params, vcfg, val) if val else {})}
    summary.update(common.loss_tail(cfg.run_dir))  # flat over the last 20 % of steps: converged
    summary["skipped_steps"] = int(state.skipped)  # non-finite steps the loop skipped
    summary["skipped_files"] = ds.skipped_files  # what --data.skip_bad left out, with why
    common.write_json_atomic(os.path.join(cfg.run_dir, "summary.json"), summary)
    print("vae: " + json.dumps(summary))
    return summary


if __name__ == "__main__":
    from fpjax.base import cli

    cli.run_main(main, VAETrainConfig, PRESETS, prog="train.vae")
