"""`python -m train.phase2`: world-action alignment (paper Sec. III-F, Phase 2), the README's main job.

Both losses, full joint attention, expert labels, initialised from a Phase-1 run and the frozen VAE.
With no arguments it runs the `quick` preset end to end on a CPU: whatever upstream piece is not
given (data, VAE, Phase 1) is built under `upstream_root` first (envs.generate, train.vae,
train.phase1 on their quick presets), each resumable, then Phase 2 trains, saves its checkpoint
and prints a summary. A second run finds everything done and only prints the summary again.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time

from fpjax import model as M
from fpjax import optim
from train import common, loop
from train.wam import WAMTrainConfig, train


@dataclasses.dataclass(frozen=True)
class Phase2Config:
    wam: WAMTrainConfig = WAMTrainConfig()
    upstream_root: str = ""  # non-empty: build missing data / VAE / Phase 1 here (quick presets)


_QUICK_WAM = WAMTrainConfig(
    run_dir="runs/quick/phase2",
    phase=2,
    model=M.PRESETS["tiny"],
    loop=loop.LoopConfig(steps=150, batch_size=8, log_every=10, ckpt_every=50, resume=True),
    optim=optim.OptimConfig(lr=2e-3, warmup_steps=15, total_steps=150, ema_decay=0.95),
)

PRESETS = {
    "quick": Phase2Config(wam=_QUICK_WAM, upstream_root="runs/quick"),
    "small": Phase2Config(wam=WAMTrainConfig(run_dir="runs/phase2")),
    "base": Phase2Config(
        wam=WAMTrainConfig(
            run_dir="runs/phase2",
            model=M.PRESETS["base"],
            loop=loop.LoopConfig(steps=20000, batch_size=128, compute_dtype="bfloat16", ckpt_every=1000),
            optim=optim.OptimConfig(lr=2e-4, warmup_steps=1000, total_steps=20000),
        )
    ),
}


def build_upstream(cfg: Phase2Config) -> WAMTrainConfig:
    """Fill in data, VAE and Phase-1 runs that the config leaves empty, building them if needed."""
    from envs import generate
    from train import phase1, vae

    wam, root = cfg.wam, cfg.upstream_root
    data_cfg = wam.data
    if data_cfg.empty:
        out = os.path.join(root, "data")
        print(f"phase2: no data given; generating a small expert dataset in {out}", file=sys.stderr)
        generate.main(dataclasses.replace(generate.PRESETS["quick"], out_dir=out))
        data_cfg = common.DataConfig(sim=(out,), cache_dir=os.path.join(root, "cache"))
    vae_run = wam.vae_run
    if not vae_run:
        vae_run = os.path.join(root, "vae")
        print(f"phase2: no --wam.vae_run given; fitting a quick VAE in {vae_run}", file=sys.stderr)
        vae.main(dataclasses.replace(vae.PRESETS["quick"], run_dir=vae_run, data=data_cfg))
    init_from = wam.init_from
    if not init_from and wam.model.video:
        init_from = os.path.join(root, "phase1")
        print(f"phase2: no --wam.init_from given; Phase 1 in {init_from}", file=sys.stderr)
        p1 = dataclasses.replace(
            phase1.PRESETS["quick"], run_dir=init_from, data=data_cfg, vae_run=vae_run, model=wam.model
        )
        phase1.main(p1)
    return dataclasses.replace(wam, data=data_cfg, vae_run=vae_run, init_from=init_from)


def main(cfg: Phase2Config) -> dict:
    t0 = time.perf_counter()
    wam = build_upstream(cfg) if cfg.upstream_root else cfg.wam
    if wam.phase != 2:
        raise ValueError(f"train.phase2 needs wam.phase=2, got {wam.phase}")
    summary = train(wam, "phase2")
    summary["wall_s"] = time.perf_counter() - t0
    summary["checkpoint"] = wam.run_dir
    print("phase2 summary:")
    for k, v in summary.items():
        print(f"  {k}: {v:.4g}" if isinstance(v, float) else f"  {k}: {v}")
    common.write_json_atomic(os.path.join(wam.run_dir, "summary.json"), summary)
    return summary


if __name__ == "__main__":
    from train.cli import parse

    main(parse(Phase2Config, PRESETS, prog="train.phase2"))
