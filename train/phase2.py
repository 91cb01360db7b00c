"""`python -m train.phase2`: world-action alignment (paper Sec. III-F, Phase 2), the README's main job.

Both losses, full joint attention, expert labels, initialised from a Phase-1 run and the frozen VAE.
With no arguments it runs the `quick` preset end to end on a CPU: train.pipeline first builds
whatever upstream piece is not given (data, VAE, the distilled V_c encoder, Phase 1) under
`upstream_root`, each resumable, and checks every stage's config before the first one starts; then
Phase 2 trains, saves its checkpoint and prints a summary and the commands that evaluate and export
it. A second run finds everything done and only prints the summary again (the quick presets resume;
the others refuse an existing run directory unless told to resume).
"""

from __future__ import annotations

import dataclasses
import os
import time

from fpjax import model as M
from fpjax import optim
from fpjax.base import cli
from fpjax.mesh import maybe_initialize_distributed
from train import loop, pipeline
from train.wam import WAMTrainConfig, train


@dataclasses.dataclass(frozen=True)
class Phase2Config:
    wam: WAMTrainConfig = WAMTrainConfig()
    upstream_root: str = ""  # non-empty: build missing data / VAE / encoder / Phase 1 here (quick presets)
    # train.distill run whose small encoder evaluation and export use for V_c; empty with
    # upstream_root: one is distilled there (export needs one; without, evaluation uses the VAE's)
    distill_run: str = ""


_QUICK_WAM = WAMTrainConfig(
    run_dir="runs/quick/phase2",
    phase=2,
    model=M.PRESETS["tiny"],
    loop=loop.LoopConfig(steps=150, batch_size=8, log_every=10, ckpt_every=50, resume=True),
    optim=optim.OptimConfig(lr=2e-3, warmup_steps=15, ema_decay=0.95),
)

PRESETS = {
    "quick": Phase2Config(wam=_QUICK_WAM, upstream_root="runs/quick"),
    "small": Phase2Config(wam=WAMTrainConfig(run_dir="runs/phase2")),
    "base": Phase2Config(
        wam=WAMTrainConfig(
            run_dir="runs/phase2",
            model=M.PRESETS["base"],
            loop=loop.LoopConfig(steps=20000, batch_size=128, compute_dtype="bfloat16", ckpt_every=1000),
            optim=optim.OptimConfig(lr=2e-4, warmup_steps=1000),
        )
    ),
}


def plan_upstream(cfg: Phase2Config) -> tuple[list, WAMTrainConfig]:
    """The upstream stages to run (train.pipeline.Stage) and the Phase-2 config they lead to."""
    return pipeline.upstream_stages(cfg.wam, cfg.upstream_root, cfg.distill_run)


def distill_dir(cfg: Phase2Config) -> str:
    """The distilled-encoder run evaluation and export use: the given one, or the one built upstream."""
    return pipeline.distill_dir(cfg.upstream_root, cfg.distill_run)


validate = pipeline.validate
next_steps = pipeline.next_steps
_say_resuming = pipeline.say_resuming


def main(cfg: Phase2Config) -> dict:
    t0 = time.perf_counter()
    maybe_initialize_distributed()  # before the device checks below touch the backend
    if cfg.upstream_root:
        wam = pipeline.build_upstream(cfg.wam, cfg.upstream_root, cfg.distill_run)
    else:
        wam = cfg.wam
        validate(wam, [], wam)
    _say_resuming(wam)
    summary = train(wam, "phase2")
    summary["wall_s"] = time.perf_counter() - t0
    summary["checkpoint"] = wam.run_dir
    pipeline.report("phase2", summary, os.path.join(wam.run_dir, "summary.json"))
    print("next:")
    for line in next_steps(wam, quick=bool(cfg.upstream_root), distill_run=distill_dir(cfg)):
        print(f"  {line}")
    return summary


if __name__ == "__main__":
    cli.run_main(main, Phase2Config, PRESETS, prog="train.phase2")
