"""`python -m train.phase2`: world-action alignment (paper Sec. III-F, Phase 2), the README's main job.

Both losses, full joint attention, expert labels, initialised from a Phase-1 run and the frozen VAE.
With no arguments it runs the `quick` preset end to end on a CPU: whatever upstream piece is not
given (data, VAE, the distilled V_c encoder, Phase 1) is built under `upstream_root` first
(envs.generate, train.vae, train.distill, train.phase1 on their quick presets), each resumable, then
Phase 2 trains, saves its checkpoint
and prints a summary and the commands that evaluate and export it. Every stage's config is checked
before the first one starts. A second run finds everything done and only prints the summary again
(the quick presets resume; the others refuse an existing run directory unless told to resume).
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time

from fpjax import model as M
from fpjax import optim
from train import cli, common, loop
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


def plan_upstream(cfg: Phase2Config) -> tuple[list, WAMTrainConfig]:
    """The upstream stages to run, as (name, message, main, config), and the Phase-2 config they lead
    to: data, VAE, distilled-encoder and Phase-1 runs that the config leaves empty are built under
    `upstream_root` (the encoder's run is `distill_dir(cfg)`)."""
    from envs import generate
    from train import distill, phase1, vae

    wam, root, stages = cfg.wam, cfg.upstream_root, []

    def stage(name, what, path, run, stage_cfg):
        found = " (exists: resuming it, or done already)" if os.path.exists(path) else ""
        stages.append((name, f"phase2: {what} in {path}{found}", run, stage_cfg))

    data_cfg = wam.data
    if data_cfg.empty:
        out = os.path.join(root, "data")
        stage("generate", "no data given; a small expert dataset", out, generate.main,
              dataclasses.replace(generate.PRESETS["quick"], out_dir=out))  # fmt: skip
        data_cfg = common.DataConfig(sim=(out,), cache_dir=os.path.join(root, "cache"))
    vae_run = wam.vae_run
    if not vae_run:
        vae_run = os.path.join(root, "vae")
        stage("vae", "no --wam.vae_run given; a quick VAE", vae_run, vae.main,
              dataclasses.replace(vae.PRESETS["quick"], run_dir=vae_run, data=data_cfg))  # fmt: skip
    if not cfg.distill_run:
        enc = distill_dir(cfg)
        enc_cfg = dataclasses.replace(distill.PRESETS["quick"], run_dir=enc, data=data_cfg, vae_run=vae_run)
        stage("distill", "no --distill_run given; a distilled V_c encoder (for export)", enc, distill.main,
              enc_cfg)  # fmt: skip
    init_from = wam.init_from
    if not init_from and wam.model.video:
        init_from = os.path.join(root, "phase1")
        p1 = dataclasses.replace(
            phase1.PRESETS["quick"], run_dir=init_from, data=data_cfg, vae_run=vae_run, model=wam.model
        )
        stage("phase1", "no --wam.init_from given; Phase 1", init_from, phase1.main, p1)
    return stages, dataclasses.replace(wam, data=data_cfg, vae_run=vae_run, init_from=init_from)


def distill_dir(cfg: Phase2Config) -> str:
    """The distilled-encoder run evaluation and export use: the given one, or the one built upstream."""
    if cfg.distill_run or not cfg.upstream_root:
        return cfg.distill_run
    return os.path.join(cfg.upstream_root, "distill")


def validate(given: WAMTrainConfig, stages: list, wam: WAMTrainConfig) -> None:
    """Every stage's config against the devices, and the runs given, before the first stage starts:
    a bad value fails in a second rather than after data generation, the VAE and Phase 1."""
    import jax

    if wam.phase != 2:
        raise cli.ConfigError(f"train.phase2 needs --wam.phase=2, got {wam.phase}")
    for flag, path in (("--wam.vae_run", given.vae_run), ("--wam.init_from", given.init_from)):
        if path and not os.path.isdir(path):
            raise cli.ConfigError(f"{flag}={path}: no such run directory")
    try:
        for name, _, _, stage_cfg in stages:
            if name != "generate":
                loop.validate(stage_cfg.loop, name)
            elif stage_cfg.worlds % jax.local_device_count():
                raise ValueError(
                    f"generate: worlds={stage_cfg.worlds} is not divisible by the "
                    f"{jax.local_device_count()} local devices"
                )
        loop.validate(wam.loop, "phase2")
    except ValueError as err:
        raise cli.ConfigError(str(err)) from None


def build_upstream(cfg: Phase2Config) -> WAMTrainConfig:
    """Fill in data, VAE and Phase-1 runs that the config leaves empty, building them if needed."""
    stages, wam = plan_upstream(cfg)
    validate(cfg.wam, stages, wam)
    for _, message, run, stage_cfg in stages:
        print(message, file=sys.stderr)
        run(stage_cfg)
    return wam


def _say_resuming(wam: WAMTrainConfig) -> None:
    if wam.loop.resume and not wam.loop.overwrite and os.path.isdir(wam.run_dir):
        print(
            f"phase2: {wam.run_dir} exists; resuming (the quick preset resumes; other presets refuse an "
            "existing run directory unless --wam.loop.resume=true or --wam.loop.overwrite=true)",
            file=sys.stderr,
        )


def next_steps(wam: WAMTrainConfig, quick: bool, distill_run: str = "") -> list[str]:
    """The commands that take the run just written further: closed-loop evaluation and export, both
    with the distilled encoder when there is one (so the evaluated planner is the exported one)."""
    root = os.path.dirname(os.path.normpath(wam.run_dir)) or "."
    eval_dir, model_file = os.path.join(root, "eval"), os.path.join(root, "flowpilot.pt")
    preset = " --preset=quick" if quick else ""
    enc_eval = f" --distill_run={distill_run}" if distill_run else ""
    enc_export = f" --distill={distill_run}" if distill_run else " --distill=DISTILL_RUN"
    onnx_file = os.path.splitext(model_file)[0] + ".onnx"
    return [
        f"python -m train.evaluate --flowpilot_run={wam.run_dir}{enc_eval} --out_dir={eval_dir}{preset}",
        f"python -m export.torch --ckpt={wam.run_dir}{enc_export} --out={model_file}",
        f"python -m export.onnx --model={model_file} --out={onnx_file}",
    ]


def main(cfg: Phase2Config) -> dict:
    t0 = time.perf_counter()
    loop.maybe_initialize_distributed()  # before the device checks below touch the backend
    if cfg.upstream_root:
        wam = build_upstream(cfg)
    else:
        wam = cfg.wam
        validate(wam, [], wam)
    _say_resuming(wam)
    summary = train(wam, "phase2")
    summary["wall_s"] = time.perf_counter() - t0
    summary["checkpoint"] = wam.run_dir
    print("phase2 summary:")
    for k, v in summary.items():
        print(f"  {k}: {v:.4g}" if isinstance(v, float) else f"  {k}: {v}")
    common.write_json_atomic(os.path.join(wam.run_dir, "summary.json"), summary)
    print("next:")
    for line in next_steps(wam, quick=bool(cfg.upstream_root), distill_run=distill_dir(cfg)):
        print(f"  {line}")
    return summary


if __name__ == "__main__":
    cli.run_main(main, Phase2Config, PRESETS, prog="train.phase2")
