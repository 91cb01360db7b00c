"""Pieces the training entry points share: the data section of their configs, the frozen VAE, and
the latent preparation for the world-action model.

Latent convention: the frozen VAE's posterior mean of the 9-frame clip (1 + 8 frames -> 3 latent
frames), standardised per channel with statistics measured once after VAE training and stored
beside its checkpoint (`latent_stats.json`). Latent frame 0 is V_c (it depends on the conditioning
frame alone), frames 1..2 are V.

Shapes: B batch, T depth frames, H x W pixels, Tz latent frames, h x w latent grid, C channels.
"""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from fpjax import checkpoint, optim, vae
from fpjax.base import cli
from fpjax.base.results_io import write_json_atomic  # noqa: F401  (train.common.write_json_atomic: its callers')
from train import data, loop

STATS_FILE = "latent_stats.json"


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Where the depth pyramid comes from. Each entry is a directory, file or glob of MCAP."""

    sim: tuple[str, ...] = ()  # level 0: our simulation shards (envs.generate)
    photoreal: tuple[str, ...] = ()  # level 1: photorealistic renders, same shard format
    real: tuple[str, ...] = ()  # level 2: real ROS 2 bags (depth + odometry topics)
    depth_topic: str = data.BagConfig.depth_topic  # bags' topics; defaults defined once, in train.rosbag
    odom_topic: str = data.BagConfig.odom_topic
    depth_scale: float | None = None  # bags' metres per depth unit; none: 0.001 for 16UC1 (mm), 1 for 32FC1
    image_hw: tuple[int, ...] = (480, 848)  # bags' depth image HxW (D455: 480,848); empty: any size
    min_valid_frac: float = 0.1  # a bag with fewer valid depth pixels (after preprocessing) is refused
    depth_median_m: tuple[float, ...] = (0.1, 20.0)  # and one whose median valid depth is outside this
    level_weights: tuple[float, ...] = (16 / 26, 8 / 26, 2 / 26)
    cache_dir: str = "data/cache"
    skip_bad: bool = False  # skip unreadable or implausible files; summary.json lists them (skipped_files)
    val_frac: float = 0.1  # worlds held out for validation (whole worlds: none of their rows train)

    @property
    def empty(self) -> bool:
        return not (self.sim or self.photoreal or self.real)


def build_dataset(cfg: DataConfig, batch_size: int, seed: int) -> data.PyramidDataset:
    pcfg = pyramid_config(cfg, seed)
    return data.PyramidDataset(pcfg, batch_size, jax.process_index(), jax.process_count())


def pyramid_config(cfg: DataConfig, seed: int = 0) -> data.PyramidConfig:
    """The train.data config of a DataConfig (its files, levels and cache), checked."""
    if cfg.empty:
        raise ValueError("DataConfig has no sources: pass --data.sim=DIR (and/or photoreal, real)")
    if len(cfg.image_hw) not in (0, 2):
        raise ValueError(f"--data.image_hw={cfg.image_hw} must be H,W (or empty for any size)")
    if len(cfg.depth_median_m) != 2:
        raise ValueError(f"--data.depth_median_m={cfg.depth_median_m} must be LO,HI metres")
    bag = data.BagConfig(
        depth_topic=cfg.depth_topic,
        odom_topic=cfg.odom_topic,
        depth_scale_m=cfg.depth_scale,
        expected_hw=tuple(cfg.image_hw) or None,
        min_valid_frac=cfg.min_valid_frac,
        median_range_m=tuple(cfg.depth_median_m),
    )
    sources = []
    if cfg.sim:
        sources.append(data.Source(cfg.sim, 0))
    if cfg.photoreal:
        sources.append(data.Source(cfg.photoreal, 1))
    if cfg.real:
        sources.append(data.Source(cfg.real, 2, kind="bag", bag=bag))
    return data.PyramidConfig(
        sources=tuple(sources),
        level_weights=tuple(cfg.level_weights),
        cache_dir=cfg.cache_dir,
        seed=seed,
        skip_bad=cfg.skip_bad,
        val_frac=cfg.val_frac,
    )


def latest_params(run_dir: str, template_params, use_ema: bool = True):
    """Parameters (EMA by default) of the newest checkpoint of a train.loop run, plus its config.
    A damaged checkpoint raises checkpoint.CheckpointCorruptError naming the file."""
    from train.loop import TrainState

    step = checkpoint.latest_step(run_dir)
    if step is None:
        raise FileNotFoundError(f"no checkpoint in {run_dir}")
    path = checkpoint.step_dir(run_dir, step)

    def state_of(p):
        z = jnp.zeros((), jnp.int32)
        key = jax.random.key_data(jax.random.key(0))
        return TrainState(step=z, params=p, opt=optim.init(p, optim.OptimConfig()), key=key,
                          nonfinite_streak=z, skipped=z)  # fmt: skip

    # Shapes only: a full-size optimizer state built just to be overwritten would cost 3x the model.
    state = checkpoint.load(path, jax.eval_shape(state_of, template_params))
    params = optim.ema_params(state.opt) if use_ema else state.params
    return params, checkpoint.load_meta(path).config


class FrozenVAE:
    """The trained VAE of a `train.vae` run: EMA weights, config and latent statistics."""

    def __init__(self, run_dir: str):
        step = checkpoint.latest_step(run_dir)
        if step is None:
            raise FileNotFoundError(f"{run_dir} holds no train.vae checkpoint")
        self.run_dir, self.step = run_dir, step
        saved = checkpoint.load_meta(checkpoint.step_dir(run_dir, step)).config
        # Only the run's VAE section (train.vae.VAETrainConfig.vae), read as fpjax.vae's config: train.vae
        # sits above this module, so importing its config class here would close an import cycle.
        self.cfg: vae.VAEConfig = cli.from_dict(vae.VAEConfig, saved["vae"])
        template = vae.init(jax.random.key(0), self.cfg)  # shapes only; overwritten by the load
        self.params, _ = latest_params(run_dir, template)
        stats_path = os.path.join(run_dir, STATS_FILE)
        if not os.path.isfile(stats_path):
            raise FileNotFoundError(f"{stats_path} missing: the VAE run did not finish")
        with open(stats_path) as f:
            stats = json.load(f)
        # fpjax.vae.standardize's form of the statistics.
        self.stats = {
            "shift": jnp.asarray(stats["mean"], jnp.float32),
            "scale": jnp.asarray(stats["std"], jnp.float32),
        }


def encode_clip(params, cfg: vae.VAEConfig, stats, depth_BxTxHxW):
    """Standardised posterior-mean latents of the clip -> (B, Tz, h, w, C), no gradient."""
    mean, _ = vae.encode(params, cfg, depth_BxTxHxW)
    return jax.lax.stop_gradient(vae.standardize(mean, stats))


def latent_stats(params, cfg: vae.VAEConfig, batches) -> dict:
    """Per-channel mean and std (fpjax.vae.latent_stats) of the posterior means over `batches` of clips,
    in the JSON form of STATS_FILE."""
    enc = jax.jit(lambda p, d: vae.encode(p, cfg, d)[0])  # weights as an argument, not HLO constants
    z = jnp.concatenate([enc(params, depth) for depth in batches], axis=0)
    stats = vae.latent_stats(z)
    count = int(np.prod(z.shape[:-1]))
    return {
        "mean": np.asarray(stats["shift"]).tolist(),
        "std": np.asarray(stats["scale"]).tolist(),
        "count": count,
    }


def loss_tail(run_dir: str, key: str = "loss", frac: float = 0.2) -> dict:
    """Whether a run's training loss had flattened: over the last `frac` of its logged steps
    (metrics.jsonl, finite rows), the least-squares line's change across that window relative to the
    window's mean loss (negative: still falling). {} with fewer than 4 rows in the window."""
    rows = [r for r in loop.metrics_rows(run_dir) if r.get("finite", True) and key in r]
    if not rows:
        return {}
    last = rows[-1]["step"]
    tail = [r for r in rows if r["step"] >= last * (1 - frac)]
    if len(tail) < 4:
        return {}
    steps = np.array([r["step"] for r in tail], float)
    loss = np.array([r[key] for r in tail], float)
    slope = np.polyfit(steps, loss, 1)[0]
    return {
        f"{key}_tail_change": float(slope * (steps[-1] - steps[0]) / max(abs(loss.mean()), 1e-12)),
        f"{key}_tail_from_step": int(steps[0]),
    }
