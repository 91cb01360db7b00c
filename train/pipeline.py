"""`python -m train.pipeline`: the whole paper pipeline, time-boxed and resumable.

Expert data -> its decoded depth frames (the data cache) -> VAE -> distilled V_c encoder -> Phase 1
-> Phase 2 (behaviour cloning) -> on-policy aggregation rounds (train.dagger: fly the latest run
mixed with the expert, label what it visits, train on everything so far) -> behaviour cloning alone
for the same GPU minutes, the ablation (-> the action-only variant) -> the closed-loop grid (-> the
benchmarks), each stage's `main(cfg)` in this process. The `gpu_small` preset (the default) fits
22 minutes of one GPU, `gpu` (also `base`) is the base model's longer recipe, `cpu` runs on a CPU
workstation in 88 minutes and `quick` smoke-tests it on a CPU in minutes. Training stages resume (a
rerun continues or skips what is done) and stop at their step count or their `*.minutes` cap
(loop.max_minutes), whichever comes first; every stage also has a hard `*.timeout_s` wall limit.
Every stage's config is checked before the first one starts.

train.phase2's quick end-to-end job builds its missing upstream runs here too (`upstream_stages`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import Any, NamedTuple

from fpjax import model as M
from fpjax import optim
from fpjax.base import cli, results_io
from fpjax.mesh import maybe_initialize_distributed
from train import budget, common, loop
from train.budget import TrainBox
from train.wam import WAMTrainConfig


class Stage(NamedTuple):
    name: str
    message: str  # printed when it starts
    run: Callable  # the entry point's main
    cfg: Any  # its config (argv for a stage run as its own command)
    timeout_s: float = 0.0  # hard wall limit; 0: none
    required: bool = True  # False: a failure is reported and the pipeline goes on without it


class StageTimeout(RuntimeError):
    pass


# ---------------------------------------------------------------------------------------------
# train.phase2's upstream: whatever the Phase-2 config leaves empty, built on the quick presets


def distill_dir(root: str, distill_run: str = "") -> str:
    """The distilled-encoder run evaluation and export use: the given one, or the one built under root."""
    if distill_run or not root:
        return distill_run
    return os.path.join(root, "distill")


def upstream_stages(wam: WAMTrainConfig, root: str, distill_run: str = "") -> tuple[list, WAMTrainConfig]:
    """The stages that build what `wam` leaves empty under `root` (data, VAE, the distilled encoder
    unless `distill_run` is given, Phase 1), on the stages' quick presets, and the Phase-2 config
    they lead to."""
    from envs import generate
    from train import distill, phase1, vae

    stages = []

    def stage(name, what, path, run, stage_cfg):
        found = " (exists: resuming it, or done already)" if os.path.exists(path) else ""
        stages.append(Stage(name, f"phase2: {what} in {path}{found}", run, stage_cfg))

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
    if not distill_run:
        enc = distill_dir(root)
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


def validate(given: WAMTrainConfig | None, stages: list, wam: WAMTrainConfig | None = None) -> None:
    """Every stage's config against the devices, and the runs given, before the first stage starts:
    a bad value fails in a second rather than after data generation, the VAE and Phase 1."""
    import jax

    if wam is not None and wam.phase != 2:
        raise cli.ConfigError(f"train.phase2 needs --wam.phase=2, got {wam.phase}")
    if given is not None:
        for flag, path in (("--wam.vae_run", given.vae_run), ("--wam.init_from", given.init_from)):
            if path and not os.path.isdir(path):
                raise cli.ConfigError(f"{flag}={path}: no such run directory")
    try:
        for st in stages:
            if st.name == "generate":
                if st.cfg.worlds % jax.local_device_count():
                    raise ValueError(
                        f"generate: worlds={st.cfg.worlds} is not divisible by the "
                        f"{jax.local_device_count()} local devices"
                    )
            elif hasattr(st.cfg, "loop"):
                loop.validate(st.cfg.loop, st.name, st.cfg.optim)
        if wam is not None:
            loop.validate(wam.loop, "phase2", wam.optim)
    except ValueError as err:
        raise cli.ConfigError(str(err)) from None


def build_upstream(wam: WAMTrainConfig, root: str, distill_run: str = "") -> WAMTrainConfig:
    """Fill in the data, VAE, encoder and Phase-1 runs that `wam` leaves empty, building them if needed."""
    stages, full = upstream_stages(wam, root, distill_run)
    validate(wam, stages, full)
    for st in stages:
        print(st.message, file=sys.stderr)
        st.run(st.cfg)
    return full


def say_resuming(wam: WAMTrainConfig, prog: str = "phase2") -> None:
    if wam.loop.resume and not wam.loop.overwrite and os.path.isdir(wam.run_dir):
        print(
            f"{prog}: {wam.run_dir} exists; resuming (the quick preset resumes; other presets refuse an "
            "existing run directory unless --wam.loop.resume=true or --wam.loop.overwrite=true)",
            file=sys.stderr,
        )


def next_steps(wam: WAMTrainConfig, quick: bool, distill_run: str = "", mode: str = "full") -> list[str]:
    """The commands that take the run just written further: closed-loop evaluation and export, both
    with the distilled encoder when there is one and with sampler `mode` (so the evaluated planner is
    the exported one)."""
    root = os.path.dirname(os.path.normpath(wam.run_dir)) or "."
    eval_dir, model_file = os.path.join(root, "eval"), os.path.join(root, "flowpilot.pt")
    preset = " --preset=quick" if quick else ""
    enc_eval = f" --distill_run={distill_run}" if distill_run else ""
    enc_export = f" --distill={distill_run}" if distill_run else " --distill=DISTILL_RUN"
    onnx_file = os.path.splitext(model_file)[0] + ".onnx"
    ev_mode, ex_mode = ("", "") if mode == "full" else (f" --sample_mode={mode}", f" --mode={mode}")
    return [
        f"python -m train.evaluate --flowpilot_run={wam.run_dir}{enc_eval}{ev_mode} "
        f"--out_dir={eval_dir}{preset}",
        f"python -m export.torch --ckpt={wam.run_dir}{enc_export}{ex_mode} --out={model_file}",
        f"python -m export.onnx --model={model_file} --out={onnx_file}",
    ]


def report(prog: str, summary: dict, path: str) -> None:
    """Print a run's summary, one key a line, and write it as JSON."""
    print(f"{prog} summary:")
    for k, v in summary.items():
        print(f"  {k}: {v:.4g}" if isinstance(v, float) else f"  {k}: {v}")
    common.write_json_atomic(path, summary)


# ---------------------------------------------------------------------------------------------
# The whole pipeline


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    root: str = "runs/gpu"  # every run, the data and the evaluation go under here
    minutes: float = 0.0  # the recipe's wall budget, split among the training stages (train.budget); 0: boxes
    # With --minutes: one aggregation round's expected collection and latent-encoding walls (on an
    # H200 with 1024 dagger worlds: 227 s and 147 s, compilation included; results/recipe_stages.json).
    collect_minutes: float = 3.8
    encode_minutes: float = 2.5
    eval_minutes: float = 5.0  # with --minutes: the checkpoint choice's and the test grid's expected wall
    # With --minutes: each training stage's expected wall past its time cap (data loading, the
    # checkpoint, the post-training summary's cold compiles), reserved so the recipe ends at --minutes.
    train_overhead_s: float = 0.0
    presets: str = "base"  # which preset of each stage module the hyperparameters start from
    model: str = "base"  # fpjax.model preset
    vae_model: str = "base"  # fpjax.vae preset
    encoder: str = "base"  # fpjax.distill preset of the onboard V_c encoder
    worlds: int = 1024  # envs.generate: parallel worlds
    segments: int = 2  # shards per process: 2 x 1024 worlds x 300 replans = 17 flight-hours
    segment_steps: int = 300  # replans per world per shard (0.1 s each)
    sample_every: int = 3  # keep every n-th replan as a training sample
    # The teacher of the data and of the aggregation rounds' labels plans against only what the depth
    # camera could see (envs.visibility; the evaluation then also flies it, as expert_fov).
    expert_sensing_limited: bool = False
    # Recovery data (envs.perturb): this share of the generator's world slots fly bursts that push the
    # expert's executed plan off course (its labels stay the expert's), so the base data show the
    # expert returning to its altitude and line; 0: plain expert flights.
    recovery_fraction: float = 0.0
    write_procs: int = 4  # envs.generate's and train.dagger's shard writers (one cannot keep up with the GPU)
    generate_timeout_s: float = 420.0
    # Level-1 data: envs.generate --level=1 --stereo=true (D455 stereo depth, matched on the host's
    # cores), mixed in by the pyramid's weights. The paper's 8 flight-hours: 1024 worlds x 3 segments.
    level1_segments: int = 0  # shards of level-1 stereo data (level1_worlds x segment_steps); 0: none
    level1_worlds: int = 1024  # envs.generate --level=1: parallel worlds
    # The paper's middle level is also the geometrically complex one: level-1 flights fly this
    # envs.scenery scene kind ("rich": leaning, forked, branched trunks, bushes, rocks, mounds).
    level1_scene: str = "rich"
    # Level-0 (ideal depth) flights in rich forests, joined to the base data: rich_worlds x
    # segment_steps replans per shard; 0: none.
    rich_segments: int = 0
    rich_worlds: int = 256
    vae: TrainBox = TrainBox(steps=3000, batch_size=64, minutes=3.5, timeout_s=600)
    latents_timeout_s: float = 600.0  # the latent caches of the base data and of each round's shards
    # The decoded depth-frame cache of the base data (train.data), built before the VAE so that its
    # decoding (minutes for 17 flight-hours) is not taken from the VAE's time box.
    frames_timeout_s: float = 600.0
    frames_workers: int = 0  # processes decoding shards into the cache at once; 0: half the cores, <= 8
    distill: TrainBox = TrainBox(steps=2000, batch_size=128, minutes=1.5, timeout_s=300)
    phase1: TrainBox = TrainBox(steps=8000, batch_size=128, minutes=2.5, timeout_s=900)
    phase2: TrainBox = TrainBox(steps=16000, batch_size=128, minutes=5.0, timeout_s=900)
    dagger_rounds: int = 2  # on-policy aggregation rounds after Phase 2; 0: behaviour cloning only
    dagger_beta: float = 0.5  # round r executes the expert's plan with probability beta * decay^(r-1)
    dagger_beta_decay: float = 0.5
    dagger_worlds: int = 1024  # train.dagger: parallel worlds
    dagger_samples: int = 40  # labelled states per world per round (sample_every replans apart)
    # Rounds from `dagger_speed_from` on fly these commanded speeds, m/s, uniform per episode; earlier
    # rounds fly the base data's (3-8). Biased high, where the policy's errors are once it flies slowly
    # well: a third round at 5-9 m/s gained 13 points over one at 3-8, a second 7 (equal samples and steps),
    # while a first round at 5-9 cost the 4 m/s cells (results/dagger_ab_cpu.json, "speed_bias").
    dagger_speed_range: tuple[float, float] = (5.0, 9.0)
    dagger_speed_from: int = 2
    dagger_timeout_s: float = 300.0
    dagger_sample_mode: str = "full"  # the sampler the rounds' policy flies (fpjax.flow.SAMPLE_MODES)
    dagger_train: TrainBox = TrainBox(steps=4000, batch_size=128, minutes=1.5, timeout_s=600)  # per round
    bc_ablation: bool = True  # also continue Phase 2 on the base data alone for the rounds' GPU minutes
    choose_trials: int = 10  # trials per cell on val scenes to pick among Phase 2 and the rounds; 0: last
    # The choice also flies every candidate depth-frozen (fpjax.flow mode "frozen": video held at noise)
    # and keeps the better sampler for the grid and the export: at CPU scale frozen flew 3 to 21 points
    # better than joint on every checkpoint tried (results/sampler_cpu.json, "sampler_mode").
    choose_sampler: bool = True
    with_action_only: bool = False  # also train the action-only variant (no video stream, no Phase 1)
    warmup_steps: int | None = 300  # every training stage's LR warmup; None: each stage preset's own
    compute_dtype: str = "bfloat16"
    log_every: int = 50
    ckpt_every: int = 1000
    trials: int = 50  # train.evaluate: trials per grid cell (and per generalisation forest and speed)
    eval_indoor: bool = True  # train.evaluate: also the zero-shot indoor layouts
    eval_generalisation: bool = True  # train.evaluate: also the forests unlike training's
    sensing: tuple[str, ...] = ("ideal",)  # train.evaluate: add "realistic" for onboard-realistic sensing
    eval_ranked: bool = False  # train.evaluate: also fly flowpilot_ranked (train.rank), the same run
    # train.evaluate --scene=rich: the rich forests' own test grid (the same planners, trials and
    # speeds; no generalisation forests, no indoor) in root/eval_rich, after the headline grid and
    # outside the recipe's minutes.
    eval_rich: bool = False
    speeds: tuple[float, ...] = (3.0, 4.0, 5.0, 6.0, 7.0, 8.0)
    evaluate_timeout_s: float = 600.0
    # JAX's persistent compilation cache in root/jax_cache (unless JAX_COMPILATION_CACHE_DIR names one):
    # a resumed recipe, and a stage that compiles a program an earlier one did, load it instead of
    # running XLA again.
    compile_cache: bool = True
    bench: bool = False  # also run envs.bench, envs.bench_writer, train.bench and export.bench (root/bench)
    bench_timeout_s: float = 300.0


_QUICK_BOXES = dict(
    vae=TrainBox(steps=60, batch_size=4),
    distill=TrainBox(steps=60, batch_size=8),
    phase1=TrainBox(steps=60, batch_size=8),
    phase2=TrainBox(steps=150, batch_size=8),
    dagger_train=TrainBox(steps=40, batch_size=8),
)

PRESETS = {
    # The default. 22 minutes of one GPU, sized to fit a 30-minute GPU lease from an empty machine:
    # the cpu recipe's small WAM at GPU data scale (1024 worlds: 8.5 flight-hours, half the slots
    # flying recovery bursts), the small VAE and encoder, two aggregation rounds of 1024 worlds x 40
    # labelled states (the second at 5-9 m/s), and the headline grid (50 trials x 3-8 m/s x sparsity
    # 10, 15) under both sensing profiles; no behaviour-cloning ablation (measured at CPU scale:
    # results/dagger_ab_cpu.json), no indoor or generalisation forests.
    "gpu_small": PipelineConfig(
        root="runs/gpu_small",
        # 24 leaves the training stages about 7 minutes inside the 25-minute target; success rises with
        # them (results/flight.json, success_vs_training_minutes).
        minutes=24.0,
        recovery_fraction=0.5,
        # The walls of these stages as measured on an H100 (results/flight.json, stages_wall_s),
        # compilation included: the training stages get what the budget leaves after them. A round's
        # collection: 138 s for the first (its chunk program compiles, 51 s), 92 s for the second
        # (the same program, from JAX's persistent cache).
        collect_minutes=1.9,
        encode_minutes=0.8,
        # The choice and the grid (whose frozen choice also flies the joint sampler): 101 s and 244 s.
        eval_minutes=6.0,
        train_overhead_s=30.0,  # measured past the cap: 28, 27, 28 and 67 s (VAE, distill, Phase 1, 2)
        model="small",
        vae_model="small",
        encoder="small",
        segments=1,
        vae=TrainBox(steps=6000, batch_size=32, minutes=2.0, timeout_s=600),
        distill=TrainBox(steps=4000, batch_size=64, minutes=1.0, timeout_s=300),
        phase1=TrainBox(steps=8000, batch_size=64, minutes=1.5, timeout_s=600),
        # The rounds, not Phase 2, make this planner (results/flight.json, validation: each round's
        # checkpoint flies far better than Phase 2's), so they weigh more than it.
        phase2=TrainBox(steps=16000, batch_size=64, minutes=2.0, timeout_s=900),
        # Steps only bound a round (the budget's time cap ends it): at 4000 (x4 headroom) both rounds
        # stopped at 16,000 steps in 48 s of their 0.94- and 2.09-minute caps (330 steps/s).
        dagger_train=TrainBox(steps=16000, batch_size=64, minutes=2.5, timeout_s=600),
        bc_ablation=False,
        # 300 validation episodes per run and sampler: 120 were too few to separate samplers that the
        # test grid separated; flying more costs seconds.
        choose_trials=25,
        compute_dtype="float32",
        eval_indoor=False,
        eval_generalisation=False,
        sensing=("ideal", "realistic"),
    ),
    # The base model (62.3 M parameters), 17 flight-hours, rich forests and both ablations: on an H200
    # its fixed stages and compiles alone take 15-23 minutes (results/recipe_stages.json), so it needs
    # --minutes=40 or more to train.
    "gpu": PipelineConfig(minutes=24.0, rich_segments=1, eval_rich=True),
    "base": PipelineConfig(minutes=24.0, rich_segments=1, eval_rich=True),
    # 88 minutes of a CPU workstation (sized on 2 cores): the base hyperparameters on the small WAM and
    # the tiny VAE and encoder, 1.07 flight-hours of expert flights, half the world slots flying
    # recovery bursts, three aggregation rounds (the second and third at 5-9 m/s), and a test grid of
    # 25 trials x 2 speeds x 2 sparsities under both sensing profiles. Phase 2 is shorter than the
    # rounds' training together: on this preset's data behaviour cloning stops gaining after about
    # 7,000 steps, while each round of 3,000 steps gains, a third at 5-9 m/s by 13 points
    # (results/dagger_ab_cpu.json).
    "cpu": PipelineConfig(
        root="runs/cpu",
        minutes=88.0,
        recovery_fraction=0.5,
        collect_minutes=3.7,  # measured: 219 s to collect and 155 s to encode 64 worlds x 40 states
        encode_minutes=2.6,
        eval_minutes=17.0,  # measured: the choice 5 and the grid 16 minutes (2.7 of them compiling)
        model="small",
        vae_model="tiny",
        encoder="tiny",
        worlds=64,
        write_procs=1,
        generate_timeout_s=0.0,
        vae=TrainBox(steps=3000, batch_size=4, minutes=8.0),
        distill=TrainBox(steps=2000, batch_size=16, minutes=3.0),
        phase1=TrainBox(steps=8000, batch_size=16, minutes=8.0),
        phase2=TrainBox(steps=16000, batch_size=16, minutes=11.0),
        dagger_rounds=3,
        dagger_worlds=64,
        dagger_timeout_s=0.0,
        dagger_train=TrainBox(steps=4000, batch_size=16, minutes=5.0),
        bc_ablation=False,
        choose_trials=12,  # 48 validation episodes per run and sampler: 16 could not rank the samplers
        compute_dtype="float32",
        log_every=25,
        ckpt_every=500,
        trials=25,
        eval_indoor=False,
        eval_generalisation=False,
        sensing=("ideal", "realistic"),
        speeds=(4.0, 8.0),
        latents_timeout_s=0.0,
        frames_timeout_s=0.0,
        evaluate_timeout_s=0.0,
    ),
    "quick": PipelineConfig(
        root="runs/quick",
        presets="quick",
        model="tiny",
        vae_model="tiny",
        encoder="tiny",
        worlds=8,
        segments=1,
        segment_steps=150,
        sample_every=1,
        write_procs=1,
        compile_cache=False,  # the CPU smoke run and the tests: nothing is resumed, the cache stays out
        dagger_rounds=1,
        dagger_worlds=4,
        dagger_samples=8,
        dagger_timeout_s=0.0,
        choose_trials=1,
        warmup_steps=None,  # the quick presets' own, so train.phase2's quick runs resume as these
        compute_dtype="float32",
        log_every=10,
        ckpt_every=60,
        trials=2,
        speeds=(5.0, 8.0),
        generate_timeout_s=0.0,  # a CPU's speed varies too much for a wall limit to mean anything
        latents_timeout_s=0.0,
        frames_timeout_s=0.0,
        evaluate_timeout_s=0.0,
        bench_timeout_s=0.0,
        **_QUICK_BOXES,
    ),
}

# The Phase-2 hyperparameters of train.phase2's presets of the same name (tests/test_pipeline.py
# checks they agree; this module cannot import train.phase2, which imports it).
PHASE2_OPTIM = {
    "quick": optim.OptimConfig(lr=2e-3, warmup_steps=15, ema_decay=0.95),
    "base": optim.OptimConfig(lr=2e-4, warmup_steps=1000),
}


WARMUP_FRAC = 0.1  # under --minutes, a training stage's warmup is at most this fraction of its schedule


def _train_cfg(base, cfg: PipelineConfig, run_dir: str, box: TrainBox, data: common.DataConfig, **kw):
    lp = dataclasses.replace(
        base.loop,
        steps=box.steps,
        batch_size=box.batch_size,
        max_minutes=box.minutes,
        resume=True,
        overwrite=False,
        log_every=cfg.log_every,
        ckpt_every=cfg.ckpt_every,
        compute_dtype=cfg.compute_dtype,
    )
    # The schedule's length is loop.steps; a warmup longer than the run would never end. Under
    # --minutes a stage's cap refits the schedule to the steps it will reach (the base VAE makes a few
    # hundred), and the warmup follows at WARMUP_FRAC of them rather than eat the run.
    warmup = base.optim.warmup_steps if cfg.warmup_steps is None else cfg.warmup_steps
    frac = WARMUP_FRAC if cfg.minutes > 0 else base.optim.warmup_frac
    opt = dataclasses.replace(base.optim, warmup_steps=min(warmup, box.steps), warmup_frac=frac)
    return dataclasses.replace(base, run_dir=run_dir, data=data, loop=lp, optim=opt, **kw)


def plan(cfg: PipelineConfig) -> list[Stage]:
    """Every stage of the pipeline with its full config, paths under `cfg.root`."""
    from envs import generate
    from fpjax import distill as fdistill
    from fpjax import vae as fvae
    from train import dagger, distill, evaluate, phase1, vae, wam

    if cfg.presets not in PHASE2_OPTIM:
        raise cli.ConfigError(f"--presets={cfg.presets!r}: one of {', '.join(PHASE2_OPTIM)}")
    for flag, name, table in (("--model", cfg.model, M.PRESETS), ("--vae_model", cfg.vae_model, fvae.PRESETS),
                              ("--encoder", cfg.encoder, fdistill.PRESETS)):  # fmt: skip
        if name not in table:
            raise cli.ConfigError(f"{flag}={name!r}: one of {', '.join(table)}")
    root, p = cfg.root, cfg.presets
    path = lambda *parts: os.path.join(root, *parts)  # noqa: E731
    level1 = (path("data_l1"),) if cfg.level1_segments else ()
    sim = (path("data"),) + ((path("data_rich"),) if cfg.rich_segments else ())
    data = common.DataConfig(sim=sim, photoreal=level1, cache_dir=path("cache"))
    model = M.PRESETS[cfg.model]
    gen_base = generate.PRESETS[p]
    teacher = dataclasses.replace(gen_base.expert, sensing_limited=cfg.expert_sensing_limited)
    recovery = dataclasses.replace(gen_base.perturb, fraction=cfg.recovery_fraction)
    gen = dataclasses.replace(
        gen_base, out_dir=path("data"), worlds=cfg.worlds, segments=cfg.segments, expert=teacher,
        segment_steps=cfg.segment_steps, sample_every=cfg.sample_every, write_procs=cfg.write_procs,
        perturb=recovery,
    )  # fmt: skip
    gen_l1 = None if not cfg.level1_segments else dataclasses.replace(
        gen, out_dir=path("data_l1"), level=1, stereo=True, worlds=cfg.level1_worlds,
        segments=cfg.level1_segments, chunk_steps=10, env=_scene_env(gen.env, cfg.level1_scene),
    )  # fmt: skip
    # Its own seed: the rich worlds' keys (and world ids) are not the base data's.
    gen_rich = None if not cfg.rich_segments else dataclasses.replace(
        gen, out_dir=path("data_rich"), worlds=cfg.rich_worlds, segments=cfg.rich_segments,
        seed=gen.seed + 1, env=_scene_env(gen.env, "rich"),
    )  # fmt: skip
    vae_cfg = _train_cfg(vae.PRESETS[p], cfg, path("vae"), cfg.vae, data, vae=fvae.PRESETS[cfg.vae_model])
    enc_cfg = _train_cfg(distill.PRESETS[p], cfg, path("distill"), cfg.distill, data, vae_run=path("vae"),
                         encoder=fdistill.PRESETS[cfg.encoder])  # fmt: skip
    p1 = _train_cfg(
        phase1.PRESETS[p], cfg, path("phase1"), cfg.phase1, data, vae_run=path("vae"), model=model
    )
    p2_base = wam.WAMTrainConfig(phase=2, model=model, optim=PHASE2_OPTIM[p], loop=p1.loop)
    p2 = _train_cfg(
        p2_base, cfg, path("phase2"), cfg.phase2, data, vae_run=path("vae"), init_from=path("phase1")
    )
    ao_box = action_only_box(cfg)
    rounds, policy_run, agg_data = [], path("phase2"), data
    for r in range(1, cfg.dagger_rounds + 1):
        collect = dataclasses.replace(
            dagger.PRESETS["quick" if p == "quick" else "base"], policy_run=policy_run,
            distill_run=path("distill"), out_dir=path(f"data_agg{r}"), round=r,
            beta=cfg.dagger_beta * cfg.dagger_beta_decay ** (r - 1), worlds=cfg.dagger_worlds, segments=1,
            samples_per_segment=cfg.dagger_samples, expert=teacher, sample_mode=cfg.dagger_sample_mode,
            write_procs=max(1, min(cfg.write_procs, cfg.dagger_worlds)),
        )  # fmt: skip
        if r >= cfg.dagger_speed_from:
            collect = dataclasses.replace(collect, speed_range=tuple(cfg.dagger_speed_range))
        agg_data = dataclasses.replace(agg_data, sim=(*agg_data.sim, collect.out_dir))
        train_r = _train_cfg(p2_base, cfg, path(f"phase2_agg{r}"), cfg.dagger_train, agg_data,
                             vae_run=path("vae"), init_from=policy_run)  # fmt: skip
        rounds += [
            Stage(
                f"dagger{r}",
                f"aggregation round {r}: {policy_run} flies, beta {collect.beta:g}",
                dagger.main,
                collect,
                cfg.dagger_timeout_s,
            ),  # fmt: skip
            Stage(
                f"latents_agg{r}",
                f"the VAE's latents of round {r}'s samples in {agg_data.cache_dir}",
                functools.partial(_latents, workers=frames_workers(cfg.frames_workers)),
                train_r,
                cfg.latents_timeout_s,
            ),  # fmt: skip
            Stage(
                f"phase2_agg{r}",
                f"Phase 2 on the base data and rounds 1..{r} in {train_r.run_dir}",
                _trainer("phase2"),
                train_r,
                cfg.dagger_train.timeout_s,
            ),  # fmt: skip
        ]
        policy_run = train_r.run_dir
    # The ablation: Phase 2 continued on the base data alone; `main` sets its minutes and steps to the
    # rounds' measured wall time once they have run.
    bc = _train_cfg(p2_base, cfg, path("phase2_bc"), cfg.dagger_train, data, vae_run=path("vae"),
                    init_from=path("phase2"))  # fmt: skip
    with_bc = cfg.bc_ablation and cfg.dagger_rounds > 0
    planners = ("flowpilot", "flowpilot_bc") if with_bc else ("flowpilot",)
    planners += ("depth_frozen", "expert") + (("expert_fov",) if cfg.expert_sensing_limited else ())
    planners += ("yopo", "ego", "blind") + (("action_only",) if cfg.with_action_only else ())
    planners += ("flowpilot_ranked",) if cfg.eval_ranked else ()
    ev = dataclasses.replace(
        evaluate.PRESETS["quick" if p == "quick" else "default"], flowpilot_run=policy_run,
        bc_run=bc.run_dir if with_bc else "", distill_run=path("distill"), trials=cfg.trials,
        speeds=cfg.speeds, out_dir=path("eval"), planners=planners, indoor=cfg.eval_indoor,
        generalisation=tuple(evaluate.GENERALISATION) if cfg.eval_generalisation else (),
        action_only_run=path("action_only") if cfg.with_action_only else "", sensing=cfg.sensing,
    )  # fmt: skip
    stages = [
        Stage("generate", f"expert data in {gen.out_dir}", generate.main, gen, cfg.generate_timeout_s),
        Stage(
            "frames",
            f"the decoded depth frames of every shard in {data.cache_dir}",
            functools.partial(_frames, workers=frames_workers(cfg.frames_workers)),
            data,
            cfg.frames_timeout_s,
        ),  # fmt: skip
        Stage("vae", f"the VAE in {vae_cfg.run_dir}", vae.main, vae_cfg, cfg.vae.timeout_s),
        Stage(
            "distill", f"the V_c encoder in {enc_cfg.run_dir}", distill.main, enc_cfg, cfg.distill.timeout_s
        ),
        *(
            [
                Stage(
                    "latents",
                    f"the VAE's latents of every sample in {data.cache_dir}",
                    functools.partial(_latents, workers=frames_workers(cfg.frames_workers)),
                    p1,
                    cfg.latents_timeout_s,
                )
            ]
            if p1.cache_latents
            else []
        ),  # fmt: skip
        Stage("phase1", f"Phase 1 in {p1.run_dir}", phase1.main, p1, cfg.phase1.timeout_s),
        Stage("phase2", f"Phase 2 in {p2.run_dir}", _trainer("phase2"), p2, cfg.phase2.timeout_s),
        *rounds,
    ]
    if gen_rich is not None:
        what = f"expert data in rich forests in {gen_rich.out_dir}"
        stages.insert(1, Stage("generate_rich", what, generate.main, gen_rich, cfg.generate_timeout_s))
    if gen_l1 is not None:
        what = f"level-1 stereo data ({cfg.level1_scene} scenes) in {gen_l1.out_dir}"
        stages.insert(1, Stage("generate_l1", what, generate.main, gen_l1, cfg.generate_timeout_s))
    candidates = [path("phase2")] + [st.cfg.run_dir for st in rounds if st.name.startswith("phase2_agg")]
    if cfg.choose_trials > 0 and len(candidates) > 1:
        val = dataclasses.replace(
            ev, scene_set="val", trials=cfg.choose_trials, generalisation=(), indoor=False, figures=False,
            flights_mcap=0, planners=("flowpilot",) + (("depth_frozen",) if cfg.choose_sampler else ()),
            sensing=("ideal",),
        )  # fmt: skip
        what = f"the checkpoint to evaluate: {len(candidates)} runs on validation scenes"
        stages.append(Stage("choose", what, _chooser(candidates), val, cfg.evaluate_timeout_s))
    if with_bc:
        what = f"the behaviour-cloning ablation in {bc.run_dir}"
        limit = (cfg.dagger_train.timeout_s + cfg.dagger_timeout_s) * cfg.dagger_rounds  # the rounds' own
        stages.append(Stage("phase2_bc", what, _trainer("phase2"), bc, limit))
    # The paper's action-only model (no video stream, so no Phase 1) on the full model's data (base and
    # every round) for the full model's training steps and minutes: Phase 1, Phase 2 and the rounds'.
    ao = _train_cfg(p2_base, cfg, path("action_only"), ao_box, agg_data, vae_run=path("vae"),
                    model=dataclasses.replace(model, video=False))  # fmt: skip
    if cfg.with_action_only:
        what = f"the action-only model in {ao.run_dir}"
        stages.append(Stage("action_only", what, _trainer("action_only"), ao, ao_box.timeout_s, False))
    stages.append(
        Stage("evaluate", f"the closed-loop grid in {ev.out_dir}", evaluate.main, ev, cfg.evaluate_timeout_s)
    )
    if cfg.eval_rich:
        ev_rich = dataclasses.replace(ev, scene="rich", out_dir=path("eval_rich"), generalisation=(),
                                      indoor=False, figures=False, flights_mcap=0)  # fmt: skip
        what = f"the rich forests' closed-loop grid in {ev_rich.out_dir}"
        stages.append(Stage("evaluate_rich", what, evaluate.main, ev_rich, cfg.evaluate_timeout_s, False))
    if cfg.bench:
        stages += _bench_stages(cfg)
    return stages


def _scene_env(env, name: str):
    """`env` with its world made the envs.scenery scene kind ``name``."""
    from envs import scenery

    try:
        extra = scenery.scene(name, "--level1_scene")
    except ValueError as err:
        raise cli.ConfigError(str(err)) from None
    return dataclasses.replace(env, world=dataclasses.replace(env.world, **extra))


def action_only_box(cfg: PipelineConfig) -> TrainBox:
    """The action-only model's budget: the full model's training (Phase 1, Phase 2, every round's)."""
    boxes = [cfg.phase1, cfg.phase2] + [cfg.dagger_train] * cfg.dagger_rounds
    return TrainBox(
        steps=sum(b.steps for b in boxes),
        batch_size=cfg.phase2.batch_size,
        minutes=sum(b.minutes for b in boxes) if all(b.minutes for b in boxes) else 0.0,
        timeout_s=sum(b.timeout_s for b in boxes) if all(b.timeout_s for b in boxes) else 0.0,
    )


def val_loss_action(run_dir: str) -> float:
    """A training run's validation action loss from its summary.json; inf where it has none."""
    try:
        with open(os.path.join(run_dir, "summary.json")) as f:
            value = json.load(f).get("val_loss_action")
    except (OSError, ValueError):
        return float("inf")
    return float(value) if isinstance(value, (int, float)) else float("inf")


CHOICE_MODES = {"flowpilot": "full", "depth_frozen": "frozen"}  # the choice's planners -> sampler
# A tie on validation goes to the higher: depth-frozen flew at or above joint in every paired comparison
# made at CPU scale (results/sampler_cpu.json), and is not below it on the H100 recipe's test grid
# (results/flight.json).
SAMPLER_TIE_ORDER = {"full": 0, "frozen": 1}


def _chooser(candidates: list[str]) -> Callable:
    """The `choose` stage: validation success of each candidate run under each sampler its config's
    planners name (train.evaluate.success_by_mode; "flowpilot" full, "depth_frozen" frozen); returns
    {"chosen": the best run, "sample_mode": its better sampler, "val_success": {run: rate} (full),
    "val_success_by_mode": {mode: {run: rate}}, "val_loss_action": {run: loss}}. A tie in success goes
    to the lower validation action loss (summary.json), then to the later run (a round trained a few
    steps on mixed data can tie at a few trials while predicting worse), then to the depth-frozen
    sampler (SAMPLER_TIE_ORDER)."""

    def run(val_cfg) -> dict:
        from train import evaluate

        modes = [CHOICE_MODES[p] for p in val_cfg.planners if p in CHOICE_MODES]
        by_mode = evaluate.success_by_mode(candidates, val_cfg, tuple(modes))
        losses = {c: val_loss_action(c) for c in candidates}
        pairs = [(i, j) for j in range(len(modes)) for i in range(len(candidates))]

        def order(pair):
            i, j = pair
            return by_mode[modes[j]][candidates[i]], -losses[candidates[i]], i, SAMPLER_TIE_ORDER[modes[j]]

        best, mode = max(pairs, key=order)
        out = {"chosen": candidates[best], "sample_mode": modes[mode], "val_success": by_mode[modes[0]],
               "val_success_by_mode": by_mode, "val_loss_action": losses}  # fmt: skip
        common.write_json_atomic(os.path.join(os.path.dirname(candidates[0]), "choose.json"), out)
        return out

    return run


def frames_workers(n: int) -> int:
    """--frames_workers: n, or for 0 half this host's cores, at most 8 (each holds a shard's frames)."""
    return n if n > 0 else max(1, min(8, (os.cpu_count() or 2) // 2))


def _frames(data_cfg: common.DataConfig, workers: int = 1) -> dict:
    """The `frames` stage: every input file of the training data decoded into the data cache
    (train.data's entries: the files the training stages memory-map), `workers` files at once,
    under its own time box."""
    import jax

    from train import data

    t0 = time.perf_counter()
    built = data.prebuild_entries(common.pyramid_config(data_cfg), workers)
    t_build = time.perf_counter() - t0
    ds = common.build_dataset(data_cfg, jax.process_count(), 0)  # the index only: no batch is drawn
    out = {"files": len(ds.paths), "rows": len(ds), "built": built["built"], "workers": workers,
           "build_s": round(t_build, 1), "wall_s": round(time.perf_counter() - t0, 1)}  # fmt: skip
    print("frames: " + json.dumps(out), file=sys.stderr)
    return out


def _latents(wam_cfg: WAMTrainConfig, workers: int = 1) -> dict:
    """The `latents` stages: the frozen VAE's latents of every sample of a training stage's data
    (train.latent_cache), under their own time box rather than inside the training stage's. Each
    input file is encoded once: Phase 1's stage encodes the base data, a round's only its new shards,
    which are first decoded into the data cache `workers` files at once (a round's samples carry 9
    frames each: one process decodes 41k of them in minutes)."""
    from train import data, latent_cache

    t0 = time.perf_counter()
    built = data.prebuild_entries(common.pyramid_config(wam_cfg.data), workers)
    t_decode = time.perf_counter() - t0
    frozen = common.FrozenVAE(wam_cfg.vae_run)
    ds = common.build_dataset(wam_cfg.data, wam_cfg.loop.batch_size, wam_cfg.loop.seed)
    t1 = time.perf_counter()
    table = latent_cache.build(ds, frozen, wam_cfg.data.cache_dir)
    out = {"samples": len(table), "files": len(ds.paths), "decoded_files": built["built"],
           "decode_s": round(t_decode, 1), "encode_s": round(time.perf_counter() - t1, 1),
           "wall_s": round(time.perf_counter() - t0, 1)}  # fmt: skip
    print("latents: " + json.dumps(out), file=sys.stderr)
    return out


def _trainer(desc: str) -> Callable:
    """train.phase2's training (train.wam.train) as a stage, its summary written beside the run."""

    def run(wam_cfg: WAMTrainConfig) -> dict:
        from train import wam

        summary = wam.train(wam_cfg, desc)
        report(desc, summary, os.path.join(wam_cfg.run_dir, "summary.json"))
        return summary

    return run


def _bench_stages(cfg: PipelineConfig) -> list[Stage]:
    from train import bench

    out = os.path.join(cfg.root, "bench")
    quick = cfg.presets == "quick"
    tb = dataclasses.replace(
        bench.PRESETS["cpu" if quick else "default"], out=os.path.join(out, "train_bench.json")
    )

    from envs import bench as envs_bench

    env_cfg = envs_bench.BenchConfig(quick=quick)
    from envs import bench_writer

    writer_cfg = dataclasses.replace(
        bench_writer.PRESETS["quick" if quick else "default"],
        procs=(1, 2) if quick else (1, 2, 4, 8), json=os.path.join(out, "bench_writer.json"),
    )  # fmt: skip
    # export sits above training (JAX-free, torch): its benchmark runs as its own command.
    exp_argv = [sys.executable, "-m", "export.bench", f"--preset={'tiny' if quick else 'base'}",
                f"--runs={20 if quick else 1000}", f"--device={'cpu' if quick else 'cuda'}",
                f"--json={os.path.join(out, 'export_bench.json')}"]  # fmt: skip

    def command(argv: list[str]) -> None:
        subprocess.run(argv, check=True)

    t = cfg.bench_timeout_s
    return [
        Stage("envs.bench", "envs.bench", envs_bench.main, env_cfg, t, required=False),
        Stage(
            "envs.bench_writer",
            f"envs.bench_writer -> {writer_cfg.json}",
            bench_writer.main,
            writer_cfg,
            t,
            required=False,
        ),  # fmt: skip
        Stage("train.bench", f"train.bench -> {tb.out}", bench.main, tb, t, required=False),
        Stage("export.bench", "export.bench", command, exp_argv, t, required=False),
    ]


@contextlib.contextmanager
def _time_box(name: str, seconds: float):
    """Raise StageTimeout in the stage once it has run `seconds` (main thread, POSIX only)."""
    main_thread = threading.current_thread() is threading.main_thread()
    if seconds <= 0 or not hasattr(signal, "setitimer") or not main_thread:
        yield
        return

    def expire(signum, frame):
        raise StageTimeout(f"{name} ran past its {seconds:g} s time box; a rerun resumes it")

    old = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def recipe_budget(cfg: PipelineConfig, stages: list) -> budget.Budget | None:
    """`--minutes` over the training stages (weights: their boxes' minutes), with the aggregation
    rounds' collections and encodings and the evaluation reserved; None without a budget."""
    if cfg.minutes <= 0:
        return None
    names = [st.name for st in stages]
    boxes = {"vae": cfg.vae, "distill": cfg.distill, "phase1": cfg.phase1, "phase2": cfg.phase2}
    boxes.update({n: cfg.dagger_train for n in names if n.startswith("phase2_agg")})
    reserve = {n: 60 * cfg.collect_minutes for n in names if n.startswith("dagger")}
    # Unreserved, a round's encoding came out of its own training's share (the cpu recipe's round
    # then trained 350 steps, too few to move its plans).
    reserve.update({n: 60 * cfg.encode_minutes for n in names if n.startswith("latents_agg")})
    reserve["evaluate"] = 60 * cfg.eval_minutes  # the choice and the grid, both after the last training
    # Keyed by the training stage: its share leaves room for its own overhead and the later ones'.
    reserve.update(dict.fromkeys(boxes, cfg.train_overhead_s) if cfg.train_overhead_s else {})
    try:
        return budget.Budget(cfg.minutes, boxes, reserve, os.path.join(cfg.root, "budget.json"))
    except ValueError as err:
        raise cli.ConfigError(str(err)) from None


def at_start(st: Stage, stages: list, done: dict, chosen: dict, spend: budget.Budget | None) -> Stage:
    """A stage as it starts, given what ran before it: its share of the budget, the ablations' equal
    time, the chosen checkpoint for the grid, and no action-only planner if that model failed."""
    if spend is not None and st.name in spend.boxes:
        share = spend.allot(st.name, [s.name for s in stages], done)
        st = st._replace(cfg=budget.with_length(st.cfg, share["steps"], share["minutes"]),
                         timeout_s=share["timeout_s"])  # fmt: skip
    if st.name in ("phase2_bc", "action_only"):
        equal = budget.equal_minutes if st.name == "phase2_bc" else budget.equal_training
        cfg = equal(st.cfg, stages, done)
        limit = st.timeout_s and max(st.timeout_s, 60 * cfg.loop.max_minutes + budget.STAGE_MARGIN_S)
        st = st._replace(cfg=cfg, timeout_s=limit)
    if st.name in ("evaluate", "evaluate_rich"):
        ev = st.cfg
        if "action_only" in done and done["action_only"]["status"] != "ok":
            planners = tuple(x for x in ev.planners if x != "action_only")
            ev = dataclasses.replace(ev, planners=planners, action_only_run="")
        if chosen:
            mode = chosen.get("sample_mode", "full")  # an older run's choice: the full sampler
            ev = dataclasses.replace(ev, flowpilot_run=chosen["chosen"], sample_mode=mode)
            if mode != "full" and "flowpilot" in ev.planners and "flowpilot_joint" not in ev.planners:
                at = ev.planners.index("flowpilot") + 1  # the joint sampler's row: the paper's ablation
                planners = ev.planners[:at] + ("flowpilot_joint",) + ev.planners[at:]
                ev = dataclasses.replace(ev, planners=planners)
        st = st._replace(cfg=ev)
    return st


RECORDS_DIR = "stages"  # under the root: <stage>.json for each stage that finished


def _stage_key(st: Stage) -> str:
    """What a stage ran: its name and its config as it started (budget shares included)."""
    return hashlib.sha1(f"{st.name}\n{st.cfg!r}".encode()).hexdigest()


def finished_earlier(root: str, st: Stage) -> dict | None:
    """The record of `st` finishing in an earlier run with the same config, or None (never ran, failed,
    was cut short, or ran with another config: it runs again)."""
    try:
        with open(os.path.join(root, RECORDS_DIR, f"{st.name}.json")) as f:
            rec = json.load(f)
    except (FileNotFoundError, ValueError):
        return None
    return rec if rec.get("key") == _stage_key(st) else None


def _record_finished(root: str, st: Stage, wall_s: float, result) -> None:
    """Written only once the stage has finished: a rerun keeps it rather than training a finished stage
    on (a capped run resumed would train another cap, changing what later stages were built on)."""
    os.makedirs(os.path.join(root, RECORDS_DIR), exist_ok=True)
    rec = {"stage": st.name, "key": _stage_key(st), "wall_s": wall_s, "result": result}
    common.write_json_atomic(os.path.join(root, RECORDS_DIR, f"{st.name}.json"), rec)


def use_compile_cache(cfg: PipelineConfig) -> str | None:
    """Point JAX's persistent compilation cache at root/jax_cache (--compile_cache); -> its directory."""
    import jax

    if not cfg.compile_cache:
        return None
    if not jax.config.jax_compilation_cache_dir:  # a user's own cache directory (and settings) win
        jax.config.update("jax_compilation_cache_dir", os.path.abspath(os.path.join(cfg.root, "jax_cache")))
        if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)  # not the trivial ones
    return jax.config.jax_compilation_cache_dir


def main(cfg: PipelineConfig) -> dict:
    maybe_initialize_distributed()
    use_compile_cache(cfg)
    stages = plan(cfg)
    validate(None, stages)
    spend = recipe_budget(cfg, stages)
    done: dict = {}
    chosen: dict = {}
    for st in stages:
        st = at_start(st, stages, done, chosen, spend)
        earlier = finished_earlier(cfg.root, st)
        if earlier is not None:  # a rerun: what finished stays as it is (its outputs feed later stages)
            done[st.name] = {"status": "ok", "wall_s": earlier["wall_s"], "earlier_run": True}
            chosen = earlier["result"] if st.name == "choose" else chosen
            print(f"=== {st.name}: finished in an earlier run ({earlier['wall_s']} s); kept", file=sys.stderr)
            continue
        print(f"=== {st.name} start {time.strftime('%H:%M:%S')}: {st.message}", file=sys.stderr)
        t0 = time.perf_counter()
        try:
            with _time_box(st.name, st.timeout_s):
                result = st.run(st.cfg)
            if st.name == "choose":
                chosen = result
            status = "ok"
        except Exception as err:
            if st.required:
                raise
            status = f"failed: {type(err).__name__}: {err}"
        done[st.name] = {"status": status, "wall_s": round(time.perf_counter() - t0, 1)}
        if spend is not None:
            spend.save_clock()
        if status == "ok":
            _record_finished(cfg.root, st, done[st.name]["wall_s"], chosen if st.name == "choose" else None)
        print(f"=== {st.name} {status} in {done[st.name]['wall_s']} s", file=sys.stderr)
    summary = {"root": cfg.root, "stages": done}
    common.write_json_atomic(os.path.join(cfg.root, "pipeline.json"), summary)
    ev = next(st.cfg for st in stages if st.name == "evaluate")
    results_path = os.path.join(ev.out_dir, "results.json")
    if done.get("evaluate", {}).get("status") == "ok" and os.path.isfile(results_path):
        from train import eval_report

        with open(results_path) as f:
            flight = eval_report.flight_json(json.load(f), stages, done)
        # Provenance first (results/flight.json's layout): what made these figures, from which code.
        command = "python -m train.pipeline " + " ".join(sys.argv[1:])
        date = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        flight = {"commit": results_io.git_commit(), "command": command, "date": date, **flight}
        rich_path = os.path.join(cfg.root, "eval_rich", "results.json")
        if done.get("evaluate_rich", {}).get("status") == "ok" and os.path.isfile(rich_path):
            with open(rich_path) as f:
                flight["rich_grid"] = eval_report.flight_json(json.load(f))["test_grid"]
        if spend is not None:  # what --minutes gave each training stage
            flight.update(budget_minutes=cfg.minutes, allotted=spend.allotted)
        common.write_json_atomic(os.path.join(cfg.root, "flight.json"), flight)
        from train import targets

        for row in flight["targets"]:
            print("target:", targets.describe(row))
    print("pipeline:", ", ".join(f"{k} {v['status']} ({v['wall_s']} s)" for k, v in done.items()))
    evaluated = chosen["chosen"] if chosen else ev.flowpilot_run
    p2 = next(st.cfg for st in stages if getattr(st.cfg, "run_dir", None) == evaluated)
    print("next (export the planner evaluated above):")
    mode = chosen.get("sample_mode", "full") if chosen else "full"
    quick = cfg.presets == "quick"
    for line in next_steps(p2, quick=quick, distill_run=distill_dir(cfg.root), mode=mode)[1:]:
        print(f"  {line}")
    return summary


if __name__ == "__main__":
    cli.run_main(main, PipelineConfig, PRESETS, prog="train.pipeline")
