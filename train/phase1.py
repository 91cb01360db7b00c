"""`python -m train.phase1`: world-modelling pretraining (paper Sec. III-F, Phase 1).

The video stream alone learns to predict the future-depth latents from the conditioning frame and
the state-goal token, under the Phase-1 mask (S, T_p and A invisible to V_c, V, P), on the pyramid.
"""

from __future__ import annotations

import json

from fpjax import model as M
from fpjax import optim
from train import common, loop
from train.wam import WAMTrainConfig, train

PRESETS = {
    "small": WAMTrainConfig(run_dir="runs/phase1", phase=1),
    "tiny": WAMTrainConfig(
        run_dir="runs/phase1",
        phase=1,
        model=M.PRESETS["tiny"],
        loop=loop.LoopConfig(steps=20, batch_size=4, log_every=5, ckpt_every=10),
        optim=optim.OptimConfig(lr=1e-3, warmup_steps=5, ema_decay=0.9),
    ),
    "quick": WAMTrainConfig(
        run_dir="runs/quick/phase1",
        phase=1,
        data=common.DataConfig(sim=("runs/quick/data",), cache_dir="runs/quick/cache"),
        vae_run="runs/quick/vae",
        model=M.PRESETS["tiny"],
        loop=loop.LoopConfig(steps=60, batch_size=8, log_every=10, ckpt_every=60, resume=True),
        optim=optim.OptimConfig(lr=2e-3, warmup_steps=10, ema_decay=0.9),
    ),
    "base": WAMTrainConfig(
        run_dir="runs/phase1",
        phase=1,
        model=M.PRESETS["base"],
        loop=loop.LoopConfig(steps=20000, batch_size=128, compute_dtype="bfloat16", ckpt_every=1000),
        optim=optim.OptimConfig(lr=3e-4, warmup_steps=1000),
    ),
}


def main(cfg: WAMTrainConfig) -> dict:
    if cfg.phase != 1:
        raise ValueError(f"train.phase1 needs phase=1, got {cfg.phase}")
    summary = train(cfg, "phase1")
    print("phase1: " + json.dumps(summary))
    return summary


if __name__ == "__main__":
    from fpjax.base import cli

    cli.run_main(main, WAMTrainConfig, PRESETS, prog="train.phase1")
