"""`python -m train.evaluate`: the paper's closed-loop grid (Sec. IV-B) in our simulator.

Every planner flies the same scenes and start-goal pairs: for forest f, trial i and speed v the world
key is fold_in(fold_in(root, f), i) and the speed v, identical across planners, where root is the
`scene_set`'s root key (envs.scenes: "test" by default, "val" for choosing checkpoints and recipes;
training never flies either). The grid's forests are the paper's sparsities; the generalisation
forests (`GENERALISATION`) differ from every training world in density or trunk radius. With
``--scene=rich`` every forest is an envs.scenery rich forest (leaning and forked trunks, branches,
bushes, rocks, mounds), on trials of its own: that scene kind's test grid. A planner replans every
0.1 s; the controller tracks the latest plan at 100 Hz (envs.env). Planners:

  flowpilot       a train.phase2 run with `sample_mode`'s sampler (default: joint denoising, the run's
                  sample_steps Euler steps; train.pipeline flies the sampler its choice picked)
  flowpilot_joint the same run with the joint sampler whatever `sample_mode` says (the pipeline adds it
                  when its choice picked another, so the full-vs-frozen ablation stays in the grid)
  flowpilot_bc    a second FlowPilot run (`bc_run`), flown the same way: behaviour cloning alone at the
                  GPU minutes the first spent on aggregation rounds (train.pipeline's ablation)
  depth_frozen    the same run, video latents held at noise, t_v = 1 (paper Table I ablation)
  flowpilot_ranked  the same run drawing `rank_samples` plans per replan and flying the one with the
                  lowest YOPO-style cost on the current depth image (train.rank)
  action_only     a train.phase2 run of ModelConfig(video=False)
  expert          the privileged planner (upper bound; it sees every obstacle)
  yopo            reactive motion primitives on the current depth image, in the style of YOPO
  ego             local map fused from depth + odometry, gradient optimization, in the style of EGO-Planner
  blind           the yopo lattice scored on an empty image: ignores the camera, the floor a depth-based
                  planner must clear (envs.baselines.blind)

Metrics (per cell and pooled; README defines them): success rate, collision rate, timeout rate, task
time (successful episodes), mean speed (path length / flight time), peak speed, v_cmd ratio (mean speed
over commanded speed), normalized jerk (integral |j_ref|^2 dt * T^5 / L^2, dimensionless, T flight time,
L path length), planning latency (median jitted plan at batch 1 on this device).

Outputs in out_dir: results.json, table.md (like the paper's Table I), and figures: success_vs_speed.png
(Fig. 4), flight.png (Fig. 5), future_depth.png (Fig. 6), plus the zero-shot indoor run. With
``flights_mcap=N``, flights/<planner>_<cell>_<trial>.mcap: N grid flights per planner (trial 0 of every
cell first) and N indoor ones, in standard ROS 2 types for Foxglove (train.flight_mcap).

Progress goes to stderr while the closed loops compile and fly (a live status line on a terminal, plain
lines otherwise); the result table, success rates with 95 % Wilson intervals, goes to stdout at the end,
with FlowPilot's paired comparison against every other planner on the same episodes (train.stats:
difference in success with Newcombe's paired interval, McNemar's exact p). results.json keeps every
planner's per-episode success ("episodes") for such comparisons.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import importlib.util
import os
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs import closed_loop, forest, scenery, scenes
from envs import env as envlib
from envs import expert as expertlib
from fpjax import flow
from train import common, flight_mcap, rank, stats
from train.bench import call_seconds

DEFAULT_PLANNERS = (
    "flowpilot", "flowpilot_bc", "depth_frozen", "action_only", "expert", "yopo", "ego", "blind",
)  # fmt: skip
# expert_fov: the expert planning on the obstacles its camera could see (envs.visibility), the
# teacher of `envs.generate --expert.sensing_limited=true`.
ALL_PLANNERS = DEFAULT_PLANNERS + ("expert_fov", "flowpilot_ranked", "flowpilot_joint")
SENSING = ("ideal", "realistic")
PRIVILEGED = ("expert", "expert_fov")  # read the world itself: flown on ideal sensing only
# Forests unlike any training world (envs.generate flies sparsity 10, trunk radius 0.15-0.30 m): denser
# than the grid's densest cell, trunks thinner than the thinnest, trunks thicker than the thickest.
GENERALISATION = {
    "dense": {"sparsity": 7.0},
    "thin": {"sparsity": 10.0, "radius_min": 0.05, "radius_max": 0.10},
    "thick": {"sparsity": 12.0, "radius_min": 0.40, "radius_max": 0.60},
}
# Key streams of the scene set beside the forests' (which fold in sparsity * 100 or 10_000 + index).
_REPLAN_STREAM, _INDOOR_STREAM = 1 << 20, 2 << 20
_SCENE_STREAM = 1 << 16  # added per envs.scenery scene kind to its forests' streams


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    flowpilot_run: str = "runs/quick/phase2"
    action_only_run: str = ""  # empty: the action_only planner is skipped
    bc_run: str = ""  # the flowpilot_bc planner's train.phase2 run; empty: skipped
    distill_run: str = ""  # empty: V_c from the VAE encoder
    rank_samples: int = rank.RANK_SAMPLES  # flowpilot_ranked: plans drawn per replan
    # The learned planners' sampler: Euler steps and grid shift (fpjax.flow); 0: each run's own
    # (its config's sample_steps, sample_shift), as the policy and the export fly it.
    sample_steps: int = 0
    sample_shift: float = 0.0
    # The flowpilot planner's fpjax.flow sampler mode: "full" (joint, the paper's), "frozen" (the video
    # held at noise: what train.pipeline's choice picks where it flies better on validation scenes),
    # "video_first" (the imagined future first, then the action on it); depth_frozen is always "frozen".
    sample_mode: str = "full"
    prev_plan: bool = True  # False: the learned planners fly without their previous plan (null token)
    planners: tuple[str, ...] = DEFAULT_PLANNERS
    speeds: tuple[float, ...] = (3.0, 4.0, 5.0, 6.0, 7.0, 8.0)
    sparsities: tuple[float, ...] = (10.0, 15.0)
    generalisation: tuple[str, ...] = tuple(GENERALISATION)  # forests unlike training's; empty: none
    # envs.scenery.SCENES: "rich" flies every forest (grid and generalisation) as a rich forest of
    # leaning, forked and branched trunks, bushes, rocks and mounds: that scene kind's own test grid.
    scene: str = "plain"
    trials: int = 50  # per cell: 50 give a 95 % interval of about +-8 points at 90 %
    scene_set: str = "test"  # envs.scenes: "test" for the headline, "val" to choose checkpoints
    seed: int = 0
    max_time_s: float = 30.0
    indoor: bool = True
    indoor_speed: float = 3.0
    # Doors off the straight line make indoor routes ~1.7x longer: 30 s at 3 m/s timed them out.
    indoor_max_time_s: float = 60.0
    indoor_guided_expert: bool = True  # the indoor expert row plans along envs.guide's field
    figures: bool = True  # needs matplotlib (the plots extra); turned off with a note without it
    flights_mcap: int = 0  # flights per planner written as ROS 2 MCAP under out_dir/flights; 0: none
    latency_runs: int = 50
    # "ideal": perfect depth and odometry, no latency; "realistic" also flies every onboard planner on
    # envs.sensing's D455-like depth and drifting odometry, its plan applied after its onboard latency.
    sensing: tuple[str, ...] = ("ideal",)
    onboard_ms: float = 16.3  # FlowPilot's onboard plan latency (the paper's Orin NX figure); see below
    latency_scale: float = 0.0  # onboard over measured latency; 0: onboard_ms over FlowPilot's measured
    out_dir: str = "runs/eval"

    def __post_init__(self):
        bad = [p for p in self.planners if p not in ALL_PLANNERS]
        if bad:
            raise ValueError(f"EvalConfig.planners: unknown {bad}; choose from {ALL_PLANNERS}")
        if self.trials < 1 or not self.speeds or not self.sparsities:
            raise ValueError("EvalConfig needs trials >= 1 and at least one speed and sparsity")
        if self.sample_steps < 0 or self.sample_shift < 0:
            raise ValueError(
                f"EvalConfig.sample_steps={self.sample_steps!r}, sample_shift={self.sample_shift!r}: "
                "0 (the run's own) or positive"
            )
        if self.sample_mode not in flow.SAMPLE_MODES:
            raise ValueError(f"EvalConfig.sample_mode={self.sample_mode!r}: one of {flow.SAMPLE_MODES}")
        if self.rank_samples < 2:
            raise ValueError(f"EvalConfig.rank_samples={self.rank_samples}: ranking needs at least 2 plans")
        if self.flights_mcap < 0:
            raise ValueError(f"EvalConfig.flights_mcap={self.flights_mcap} must be >= 0")
        scenes.check(self.scene_set, "EvalConfig.scene_set")
        scenery.scene(self.scene, "EvalConfig.scene")
        if not self.sensing or set(self.sensing) - set(SENSING):
            raise ValueError(f"EvalConfig.sensing={self.sensing!r}: one or more of {SENSING}")
        if not self.onboard_ms > 0:
            raise ValueError(f"EvalConfig.onboard_ms={self.onboard_ms!r} must be > 0")
        unknown = [g for g in self.generalisation if g not in GENERALISATION]
        if unknown:
            known = tuple(GENERALISATION)
            raise ValueError(f"EvalConfig.generalisation: unknown {unknown}; choose from {known}")


PRESETS = {
    "default": EvalConfig(),
    "quick": EvalConfig(
        speeds=(5.0, 8.0),
        sparsities=(15.0,),
        generalisation=("dense",),
        trials=2,
        max_time_s=12.0,
        indoor_max_time_s=12.0,
        latency_runs=5,
    ),
}


def sampler_of(cfg: EvalConfig) -> dict:
    """The learned planners' Policy overrides: Euler steps and shift (None: the run's own), prev plan."""
    return dict(steps=cfg.sample_steps or None, shift=cfg.sample_shift or None, prev_plan=cfg.prev_plan)


def _run_mode(cfg: EvalConfig, name: str) -> str:
    """The sampler mode a planner of the flowpilot run flies."""
    return {"flowpilot": cfg.sample_mode, "depth_frozen": "frozen", "flowpilot_joint": "full"}[name]


def aliases_of(cfg: EvalConfig) -> dict:
    """{planner: the earlier planner it equals}: the flowpilot run's planners that fly the same sampler
    (with `sample_mode` frozen, depth_frozen is flowpilot) are flown once and reported under each name."""
    first, out = {}, {}
    for name in cfg.planners:
        if name in ("flowpilot", "depth_frozen", "flowpilot_joint") and cfg.flowpilot_run:
            mode = _run_mode(cfg, name)
            if mode in first:
                out[name] = first[mode]
            else:
                first[mode] = name
    return out


def copy_aliases(results: dict, aliases: dict) -> dict:
    """Every planner-keyed entry of `results` (but its config) copied from each alias's source."""

    def walk(d):
        for alias, src in aliases.items():
            if src in d and alias not in d:
                d[alias] = copy.deepcopy(d[src])
        for k, v in d.items():
            if isinstance(v, dict) and k != "config":
                walk(v)

    if aliases:
        walk(results)
        results["aliases"] = dict(aliases)
    return results


def make_planners(cfg: EvalConfig) -> dict:
    """name -> (closed_loop.Planner, policy or None); planners whose inputs are missing are skipped, and
    so are `aliases_of`'s (flown once, under the name they equal)."""
    from envs.baselines import blind, ego, yopo
    from train.policy import Policy

    sampler = sampler_of(cfg)
    aliases = aliases_of(cfg)
    out = {}
    for name in cfg.planners:
        if name in aliases:
            continue
        if name in ("flowpilot", "depth_frozen", "flowpilot_joint"):
            if not cfg.flowpilot_run:
                continue
            mode = _run_mode(cfg, name)
            pol = Policy(cfg.flowpilot_run, mode=mode, distill_run=cfg.distill_run, **sampler)
            if name == "depth_frozen" and not pol.cfg.video:
                continue
            out[name] = (pol.planner(), pol)
        elif name == "flowpilot_ranked":
            if cfg.flowpilot_run:
                pol = Policy(
                    cfg.flowpilot_run, distill_run=cfg.distill_run, samples=cfg.rank_samples, **sampler
                )
                out[name] = (pol.planner(), pol)
        elif name == "flowpilot_bc":
            if cfg.bc_run:
                pol = Policy(cfg.bc_run, distill_run=cfg.distill_run, **sampler)
                out[name] = (pol.planner(), pol)
        elif name == "action_only":
            if cfg.action_only_run:
                pol = Policy(cfg.action_only_run, distill_run=cfg.distill_run, **sampler)
                out[name] = (pol.planner(), pol)
        elif name == "expert":
            out[name] = (closed_loop.expert_planner(expertlib.ExpertConfig()), None)
        elif name == "expert_fov":
            out[name] = (closed_loop.expert_planner(expertlib.ExpertConfig(sensing_limited=True)), None)
        elif name == "yopo":
            out[name] = (yopo.planner(), None)
        elif name == "ego":
            out[name] = (ego.planner(), None)
        elif name == "blind":
            out[name] = (blind.planner(), None)
    return out


class Forest(NamedTuple):
    group: str  # "grid" or "generalisation": the results section it reports in
    label: str  # its key there: the sparsity ("10") or the generalisation forest's name
    world: forest.WorldConfig
    stream: int  # the scene set's key stream of its trials


def forests(cfg: EvalConfig) -> list[Forest]:
    """Every forest the evaluation flies, grid first, trees padded to the largest count among them:
    the same array shapes everywhere, so one compiled closed loop per planner serves them all."""
    specs = [("grid", f"{s:g}", {"sparsity": s}, int(round(s * 100))) for s in cfg.sparsities]
    specs += [("generalisation", g, GENERALISATION[g], 10_000 + list(GENERALISATION).index(g))
              for g in cfg.generalisation]  # fmt: skip
    extra = scenery.scene(cfg.scene)
    offset = _SCENE_STREAM * list(scenery.SCENES).index(cfg.scene)  # each scene kind its own trials
    n_max = max(forest.WorldConfig(**kw).n_target for _, _, kw, _ in specs)
    return [Forest(g, label, forest.WorldConfig(**kw, **extra, max_trees=n_max), stream + offset)
            for g, label, kw, stream in specs]  # fmt: skip


def scenes_of(cfg: EvalConfig, f: Forest):
    """Keys and speeds of every (trial, speed) episode of one forest: the same for every planner."""
    base = scenes.stream_key(cfg.seed, cfg.scene_set, f.stream)
    trial_keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(cfg.trials))
    keys = jnp.repeat(trial_keys, len(cfg.speeds), axis=0)
    speeds = jnp.tile(jnp.asarray(cfg.speeds, jnp.float32), cfg.trials)
    return keys, speeds


def forest_env(cfg: EvalConfig, f: Forest) -> envlib.EnvConfig:
    return envlib.EnvConfig(world=f.world, max_time=cfg.max_time_s)


def _stepping_env(cfg: EvalConfig) -> envlib.EnvConfig:
    # Stepping reads only the world's extents from the config (bounds), never its sparsity or radii,
    # so the reset states of every forest carry this one config, and the jitted loop is not retraced.
    return forest_env(cfg, forests(cfg)[0])


class Progress:
    """Progress on stderr, prefixed "evaluate: ". `line` writes a whole line. `status` keeps one live
    line rewritten in place with a carriage return, on a terminal only: logs and CI get plain lines."""

    def __init__(self, stream=None):
        self.stream = sys.stderr if stream is None else stream
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._live = False
        self._lock = threading.Lock()  # the ticker thread writes too

    def line(self, msg: str) -> None:
        with self._lock:
            self._erase()
            print(f"evaluate: {msg}", file=self.stream, flush=True)

    def status(self, msg: str) -> None:
        if self.tty:
            with self._lock:
                self.stream.write(f"\r\x1b[Kevaluate: {msg}")
                self.stream.flush()
                self._live = True

    def _erase(self) -> None:
        if self._live:
            self.stream.write("\r\x1b[K")
            self._live = False

    @contextlib.contextmanager
    def ticker(self, text, every_s: float | None = None):
        """While the block runs, show text() every second on a terminal, as a line every minute elsewhere
        (a long compile then still shows signs of life in a log)."""
        every = every_s if every_s is not None else (1.0 if self.tty else 60.0)
        stop = threading.Event()

        def beat():
            while not stop.wait(every):
                (self.status if self.tty else self.line)(text())

        thread = threading.Thread(target=beat, daemon=True)
        thread.start()
        try:
            yield
        finally:
            stop.set()
            thread.join()
            with self._lock:
                self._erase()


def _job_label(name: str, state: envlib.State, steps: int, record: bool) -> str:
    where = "indoor" if state.cfg.world.layout == "indoor" else "grid"
    return f"{name} {where} ({steps} steps{', recorded' if record else ''})"


class Flyer:
    """Closed loops compiled ahead of time once per (planner, record, steps, input shapes) and reused.

    `compile_all` lowers every job (tracing holds the GIL) and then compiles them on a thread pool:
    XLA's compiler runs outside the GIL, so on a many-core host the planners compile side by side.
    With ``wait=False`` the compiles go on in the background and a call waits for its own loop only,
    so the host compiles some loops while the device flies others. ``compile_s[name]`` is each
    planner's compile time (summed over its jobs); ``compile_wall_s`` the pools' wall time (each
    batch's submission to its last compile). Each compile's start and end go to `progress`."""

    def __init__(self, cfg: EvalConfig, progress: Progress | None = None):
        self.cfg, self._fns, self.compile_s, self._walls = cfg, {}, {}, []
        self._pending = {}  # sig -> (label, future, batch index)
        self.progress = Progress() if progress is None else progress
        # The closed loops' replan keys: the same for every planner.
        self.key = scenes.stream_key(cfg.seed, cfg.scene_set, _REPLAN_STREAM)

    @property
    def compile_wall_s(self) -> float:
        return float(sum(end - start for start, end in self._walls))

    def _sig(self, name, state, record):
        steps = int(round(state.cfg.max_time / state.cfg.replan_dt))  # the episodes' own time limit
        leaves, tree = jax.tree.flatten(state)
        return (name, record, steps, tree, tuple((a.shape, a.dtype) for a in leaves)), steps

    def _lower(self, jobs) -> dict:
        """sig -> (label, lowered) of the jobs not compiled or compiling yet."""
        lowered = {}
        for name, planner, state, record in jobs:
            sig, steps = self._sig(name, state, record)
            if sig not in self._fns and sig not in self._pending and sig not in lowered:
                label = _job_label(name, state, steps, record)
                self.progress.status(f"tracing {label}")
                t0 = time.perf_counter()
                fn = closed_loop.jit_run(planner, steps, record)
                lowered[sig] = label, fn.lower(planner.consts, state, self.key)
                self.progress.line(f"compiling {label} (traced in {time.perf_counter() - t0:.1f} s)")
        return lowered

    def compile_all(self, jobs, wait: bool = True) -> None:
        """jobs: (name, planner, state, record) tuples; those already compiled (or compiling) are
        skipped. wait=False returns once they are submitted."""
        lowered = self._lower(jobs)
        if not lowered:
            return

        def compile_one(low):
            t0 = time.perf_counter()
            exe = low.compile()
            t1 = time.perf_counter()
            return exe, t1 - t0, t1

        batch = len(self._walls)
        t0 = time.perf_counter()
        self._walls.append((t0, t0))
        pool = ThreadPoolExecutor(max(1, min(len(lowered), os.cpu_count() or 1)))
        for sig, (label, low) in lowered.items():
            self._pending[sig] = label, pool.submit(compile_one, low), batch
        pool.shutdown(wait=False)  # its threads end with their compiles
        if wait:
            self.wait(list(lowered))

    def wait(self, sigs=None) -> None:
        """Waits for the compiles of `sigs` (None: every one pending), each reported as it ends."""
        sigs = [s for s in (list(self._pending) if sigs is None else sigs) if s in self._pending]
        if not sigs:
            return
        t0 = time.perf_counter()

        def waiting() -> str:
            names = ", ".join(self._pending[s][0] for s in list(sigs) if s in self._pending)
            return f"compiling, {len(sigs)} waited for ({time.perf_counter() - t0:.0f} s): {names}"

        futures = {self._pending[s][1]: s for s in sigs}
        with self.progress.ticker(waiting):
            for fut in as_completed(futures):
                sig = futures[fut]
                label, _, batch = self._pending.pop(sig)
                self._fns[sig], secs, ended = fut.result()
                self.compile_s[sig[0]] = self.compile_s.get(sig[0], 0.0) + secs
                start, end = self._walls[batch]
                self._walls[batch] = start, max(end, ended)
                left = sum(1 for s in self._pending.values() if s[2] == batch)
                self.progress.line(f"compiled {label} in {secs:.1f} s ({left} of its batch left)")

    def __call__(self, name, planner, state: envlib.State, record: bool):
        sig, _ = self._sig(name, state, record)
        if sig not in self._fns:
            self.compile_all([(name, planner, state, record)])
            self.wait([sig])
        return self._fns[sig](planner.consts, state, self.key)


def indoor_states(cfg: EvalConfig) -> tuple[envlib.State, np.ndarray]:
    """The zero-shot man-made layouts: ``trials`` episodes at ``indoor_speed``."""
    icfg = envlib.EnvConfig(world=forest.WorldConfig(layout="indoor"), max_time=cfg.indoor_max_time_s)
    base = scenes.stream_key(cfg.seed, cfg.scene_set, _INDOOR_STREAM)
    keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(cfg.trials))
    speeds = np.full((cfg.trials,), cfg.indoor_speed, np.float32)
    return closed_loop.reset_episodes(keys, speeds, icfg), speeds


def grid_states(cfg: EvalConfig) -> tuple[envlib.State, np.ndarray]:
    """The episodes of every forest in one batch (forest-major, `forests` order) and each episode's
    speed: one flight per planner covers the grid and the generalisation forests."""
    step_cfg = _stepping_env(cfg)
    states, speeds = [], []
    for f in forests(cfg):
        keys, v = scenes_of(cfg, f)
        st = closed_loop.reset_episodes(keys, v, forest_env(cfg, f))
        states.append(dataclasses.replace(st, cfg=step_cfg))
        speeds.append(np.asarray(v))
    return jax.tree.map(lambda *a: jnp.concatenate(a), *states), np.concatenate(speeds)


def _rows(tree, sl: slice):
    return jax.tree.map(lambda a: a[sl], tree)


def plan_latencies_ms(planners: dict, ecfg: envlib.EnvConfig, runs: int, progress=None, quiet=None) -> dict:
    """name -> median wall time (ms) of one jitted replan at batch 1, observation already on the device.
    The replans compile side by side in threads (each takes seconds to tens of seconds, mostly XLA's
    single-threaded passes); then `quiet()` (where given: whatever else is compiling must end first)
    and the timing, one planner at a time on a quiet host and device."""
    state = closed_loop.reset_episodes(jax.random.key(0)[None], jnp.array([5.0]), ecfg)

    def compile_one(planner):
        memory = planner.init(state)
        fn = jax.jit(lambda c, m, s, k: closed_loop.bind(planner, c).plan(m, s, k))
        return fn.lower(planner.consts, memory, state, jax.random.key(1)).compile(), memory

    workers = max(1, min(len(planners), os.cpu_count() or 1))
    with ThreadPoolExecutor(workers) as pool:
        compiled = dict(zip(planners, pool.map(compile_one, planners.values()), strict=True))
    if quiet is not None:
        quiet()
    out = {}
    for name, planner in planners.items():
        fn, memory = compiled[name]
        c = planner.consts  # weights as arguments, on the device, as onboard
        jax.block_until_ready(fn(c, memory, state, jax.random.key(1)))
        keys = iter(range(runs))  # a fresh key per timed call, as a replan gets
        t = call_seconds(lambda f=fn, c=c, m=memory, ks=keys: f(c, m, state, jax.random.key(next(ks))), runs)
        out[name] = float(np.median(t) * 1e3)
        if progress is not None:
            progress.line(f"{name}: planning latency {out[name]:.2f} ms")
    return out


def grid_labels(cfg: EvalConfig) -> list[tuple[str, int, dict]]:
    """(cell, trial, metadata) of every episode of `grid_states`, in batch order."""
    out = []
    for f in forests(cfg):
        grid = f.group == "grid"
        cell, meta = (f"s{f.label}", {"sparsity": f.label}) if grid else (f.label, {"forest": f.label})
        out += [(f"{cell}_v{v:g}", trial, {**meta, "speed_cmd": f"{v:g}"})
                for trial in range(cfg.trials) for v in cfg.speeds]  # fmt: skip
    return out


def indoor_labels(cfg: EvalConfig) -> list[tuple[str, int, dict]]:
    """(cell, trial, metadata) of every episode of `indoor_states`."""
    v, meta = cfg.indoor_speed, {"layout": "indoor", "speed_cmd": f"{cfg.indoor_speed:g}"}
    return [(f"indoor_v{v:g}", trial, meta) for trial in range(cfg.trials)]


def flight_episodes(cfg: EvalConfig, name: str, labels) -> list[tuple[int, str, dict]]:
    """(batch index, file stem <planner>_<cell>_<trial>, metadata) of the flights to write."""
    out = []
    for b in flight_mcap.pick(cfg.flights_mcap, [trial for _, trial, _ in labels]):
        cell, trial, meta = labels[b]
        meta = {"planner": name, "cell": cell, "trial": trial, "seed": cfg.seed, **meta}
        out.append((b, f"{name}_{cell}_{trial:02d}", meta))
    return out


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("" if n == 1 else "s")


def write_flights(cfg: EvalConfig, progress: Progress, name: str, state, trace, final, speeds, labels):
    """Replay and write one batch's chosen flights -> their paths relative to out_dir."""
    t0 = time.perf_counter()
    episodes = flight_episodes(cfg, name, labels)
    out_dir = os.path.join(cfg.out_dir, "flights")
    progress.status(f"{name}: replaying {len(episodes)} flights for attitude and depth")
    paths, dev = flight_mcap.write_batch(out_dir, state, trace, final, speeds, episodes)
    # The replay re-flies the recorded plans; off the CPU its float rounding may drift a little.
    drift = f", replay {dev:.2g} m off the flown path" if dev > 1e-3 else ""
    secs = time.perf_counter() - t0
    progress.line(f"{name}: wrote {_count(len(paths), 'flight')} to {out_dir} in {secs:.1f} s{drift}")
    return [os.path.relpath(p, cfg.out_dir) for p in paths]


def figures_available(cfg: EvalConfig, progress: Progress) -> EvalConfig:
    """`cfg` with figures off, and a note, when matplotlib is missing: known before any flight."""
    if cfg.figures and importlib.util.find_spec("matplotlib") is None:
        progress.line("figures skipped: matplotlib is not installed (pip install -e '.[plots]')")
        return dataclasses.replace(cfg, figures=False)
    return cfg


def success_of_runs(runs: list[str], cfg: EvalConfig, mode: str = "full") -> dict[str, float]:
    """Pooled success of each train.phase2 run, flown with sampler `mode` on cfg's grid (choose
    ``scene_set="val"`` for choosing among them): `success_by_mode` for one mode."""
    return success_by_mode(runs, cfg, (mode,))[mode]


def success_by_mode(runs: list[str], cfg: EvalConfig, modes=("full",)) -> dict[str, dict[str, float]]:
    """{mode: {run: pooled success}} of each train.phase2 run under each sampler mode on cfg's grid:
    one compiled closed loop per mode serves every run of the same model (the weights are its
    arguments), and the modes' loops compile side by side."""
    from train.policy import Policy

    if not runs:
        return {m: {} for m in modes}
    progress = Progress()
    fly = Flyer(cfg, progress)
    state, speeds = grid_states(cfg)
    planners = {(m, run): Policy(run, mode=m, distill_run=cfg.distill_run, **sampler_of(cfg)).planner()
                for m in modes for run in runs}  # fmt: skip
    fly.compile_all([(f"flowpilot@{m}", planners[m, runs[0]], state, False) for m in modes])
    out = {}
    for m in modes:
        for run in runs:
            final, _ = fly(f"flowpilot@{m}", planners[m, run], state, False)
            rate = float(np.mean(closed_loop.episode_metrics(final, speeds)["success"]))
            out.setdefault(m, {})[run] = rate
            progress.line(f"{run} ({m}): success {rate:.3f} over {len(speeds)} {cfg.scene_set} episodes")
    return out


def by_forest(cfg: EvalConfig, final, speeds):
    """One flight of `grid_states`'s batch cut into its forests -> [(forest, rows, episode metrics,
    its results entry {"pooled", "by_speed"})] in `forests` order."""
    n, out = cfg.trials * len(cfg.speeds), []
    for j, f in enumerate(forests(cfg)):
        sl = slice(j * n, (j + 1) * n)
        ep = closed_loop.episode_metrics(_rows(final, sl), speeds[sl])
        cells = {f"{v:g}": r for v, r in closed_loop.pool_by_speed(ep, cfg.speeds).items()}
        out.append((f, sl, ep, {"pooled": closed_loop.pool(ep), "by_speed": cells}))
    return out


def record_outcomes(episodes: dict, f: Forest, name: str, ep: dict) -> None:
    """Keeps `name`'s per-episode success on forest `f` in a results "episodes" section, beside the
    episodes' commanded speeds: {group: {label: {"speed_cmd": "3,4,...", "success": {name: "0110..."}}}}
    (train.stats: every planner flies the same episodes, so two planners' strings pair up)."""
    speeds = ",".join(f"{v:g}" for v in ep["speed_cmd"])
    entry = episodes.setdefault(f.group, {}).setdefault(f.label, {"speed_cmd": speeds, "success": {}})
    if entry["speed_cmd"] != speeds:
        raise ValueError(f"{name} flew other episodes than the planners before it on the {f.label} forest")
    entry["success"][name] = stats.encode(ep["success"])


def onboard_latency_ms(cfg: EvalConfig, measured_ms: dict) -> tuple[dict, float]:
    """Each planner's onboard latency: its plan latency measured here, scaled by FlowPilot's onboard
    figure over FlowPilot's measured one (one factor for every planner, so their ratios are kept), or
    `latency_scale` where given -> ({name: ms}, the factor; 1 without either)."""
    ref = measured_ms.get("flowpilot")
    scale = cfg.latency_scale or (cfg.onboard_ms / ref if ref else 1.0)
    return {n: ms * scale for n, ms in measured_ms.items() if n not in PRIVILEGED}, scale


def realistic_jobs(cfg: EvalConfig, planners: dict, state, measured_ms: dict) -> tuple[list, dict]:
    """Flyer jobs of every onboard planner under envs.sensing.realistic, its state late by its onboard
    latency -> (jobs, the latencies' record)."""
    from envs import sensing

    latency, scale = onboard_latency_ms(cfg, measured_ms)
    info = {"sensing": dataclasses.asdict(sensing.SensingConfig()), "latency_scale": scale,
            "latency_ms": latency, "applied_latency_s": {}}  # fmt: skip
    jobs = []
    for name, (planner, _) in planners.items():
        if name in PRIVILEGED:
            continue
        late_s = min(latency[name] / 1e3, state.cfg.replan_dt - 1e-3)  # within one replan interval
        lag_cfg = dataclasses.replace(state.cfg, latency_s=late_s)
        info["applied_latency_s"][name] = lag_cfg.latency_ticks * lag_cfg.control.ctrl_dt
        lagged = dataclasses.replace(state, cfg=lag_cfg)
        jobs.append((f"{name}@realistic", sensing.realistic(planner), lagged, False))
    return jobs, info


def fly_realistic(cfg: EvalConfig, fly: Flyer, jobs: list, info: dict, speeds, progress) -> dict:
    """The grid again on realistic sensing (`realistic_jobs`) -> results' "realistic" section."""
    out = {**info, "grid": {}}
    for job, planner, lagged, _ in jobs:
        name = job.split("@")[0]
        progress.status(f"{name}: flying {len(speeds)} episodes on realistic sensing")
        final, _ = fly(job, planner, lagged, False)
        sections = by_forest(cfg, final, speeds)
        for f, _, ep, entry in sections:
            out.setdefault(f.group, {}).setdefault(name, {})[f.label] = entry
            record_outcomes(out.setdefault("episodes", {}), f, name, ep)
        pooled = np.mean(np.concatenate([ep["success"] for _, _, ep, _ in sections]))
        late_ms = info["applied_latency_s"][name] * 1e3
        progress.line(f"{name} realistic ({late_ms:.0f} ms late): success {pooled:.2f}")
    return out


def main(cfg: EvalConfig) -> dict:
    from train import eval_report

    progress = Progress()
    cfg = figures_available(cfg, progress)
    os.makedirs(cfg.out_dir, exist_ok=True)
    progress.status("loading planners")
    t_load = time.perf_counter()
    planners = make_planners(cfg)
    load_s = time.perf_counter() - t_load
    aliases = aliases_of(cfg)
    same = "".join(f"; {a} is {src} (flown once)" for a, src in aliases.items())
    progress.line(f"planners: {', '.join(planners)}{same}")
    shown = {g: GENERALISATION[g] for g in cfg.generalisation}
    config = {**dataclasses.asdict(cfg), "generalisation_forests": shown}
    results = {"config": config, "device": jax.devices()[0].device_kind, "grid": {}, "load_s": load_s}
    traces = {}
    fly = Flyer(cfg)
    fly.progress = progress  # one live line shared with main's (Flyer(cfg) keeps subclasses working)
    results_path = os.path.join(cfg.out_dir, "results.json")
    t_all = time.perf_counter()
    progress.status("resetting the episodes (first render compiles)")
    state, speeds = grid_states(cfg)
    indoor, indoor_speeds = indoor_states(cfg) if cfg.indoor else (None, None)
    progress.line(f"{len(speeds)} grid" + (f" and {cfg.trials} indoor" if cfg.indoor else "")
                  + f" episodes reset in {time.perf_counter() - t_all:.1f} s")  # fmt: skip
    # One flight is recorded for the Fig. 5 figure: FlowPilot's, or the expert's without it. Written
    # flights need every planner's record.
    fig_planner = "flowpilot" if "flowpilot" in planners else "expert"
    flights = cfg.flights_mcap > 0
    indoor_planners = {name: planner for name, (planner, _) in planners.items()}
    if "expert" in planners and cfg.indoor_guided_expert:
        indoor_planners["expert"] = closed_loop.expert_planner(expertlib.ExpertConfig(guide=True))
    jobs = []
    for name, (planner, _) in planners.items():
        jobs.append((name, planner, state, flights or name == fig_planner))
        if indoor is not None:
            jobs.append((name, indoor_planners[name], indoor, flights))
    # The loops on ideal sensing compile while the latencies' replans do; the realistic profile
    # applies each planner's plan as late as its latency, so its loops compile after the timing,
    # in the background of the ideal flights.
    fly.compile_all(jobs, wait=False)
    ecfg = envlib.EnvConfig(max_time=cfg.max_time_s)
    progress.status(f"planning latencies ({cfg.latency_runs} runs each, compiling first)")
    t0 = time.perf_counter()
    by_name = {name: planner for name, (planner, _) in planners.items()}
    results["latency_ms"] = plan_latencies_ms(by_name, ecfg, cfg.latency_runs, progress, quiet=fly.wait)
    results["latency_wall_s"] = time.perf_counter() - t0  # the ideal loops' compiles included
    real_jobs, real_info = [], {}
    if "realistic" in cfg.sensing:
        real_jobs, real_info = realistic_jobs(cfg, planners, state, results["latency_ms"])
        fly.compile_all(real_jobs, wait=False)
    results["compile_wall_s"] = fly.compile_wall_s
    real = f"; {len(real_jobs)} on realistic sensing compiling" if real_jobs else ""
    progress.line(f"{len(jobs)} closed loops compiled beside the latencies' replans in "
                  f"{fly.compile_wall_s:.1f} s{real}")  # fmt: skip
    for name, (planner, _) in planners.items():
        t0 = time.perf_counter()
        progress.status(f"{name}: flying {len(speeds)} episodes")
        final, trace = fly(name, planner, state, flights or name == fig_planner)
        for f, sl, ep, entry in by_forest(cfg, final, speeds):
            results.setdefault(f.group, {}).setdefault(name, {})[f.label] = entry
            record_outcomes(results.setdefault("episodes", {}), f, name, ep)
            if f.group == "grid" and name == fig_planner and trace is not None:
                tr = jax.tree.map(lambda a, sl=sl: a[:, sl], jax.device_get(trace))
                traces[(name, f.world.sparsity)] = (jax.device_get(_rows(final.world, sl)), tr, ep)
            where = f"sparsity {f.label}" if f.group == "grid" else f"{f.label} forest"
            progress.line(f"{name} {where}: success {entry['pooled']['success_rate']:.2f}")
        wall = time.perf_counter() - t0
        results.setdefault("fly_s", {})[name] = wall
        progress.line(f"{name}: {_count(len(speeds), 'episode')} flown in {wall:.1f} s "
                      f"(compiling it took {fly.compile_s[name]:.1f} s)")  # fmt: skip
        if flights:
            written = write_flights(cfg, progress, name, state, trace, final, speeds, grid_labels(cfg))
            results.setdefault("flights", []).extend(written)
        results["wall_s"] = time.perf_counter() - t_all
        common.write_json_atomic(results_path, results)  # partial results survive an interruption
    if "realistic" in cfg.sensing:
        results["realistic"] = fly_realistic(cfg, fly, real_jobs, real_info, speeds, progress)
        results["compile_wall_s"] = fly.compile_wall_s
        results["compile_s"] = dict(fly.compile_s)
        common.write_json_atomic(results_path, results)
    if indoor is not None:
        for name, planner in indoor_planners.items():
            progress.status(f"{name}: flying {cfg.trials} indoor episodes")
            final, trace = fly(name, planner, indoor, flights)
            results.setdefault("indoor", {})[name] = r = closed_loop.summarize(final, indoor_speeds)
            progress.line(f"{name} indoor: success {r['success_rate']:.2f}")
            if flights:
                written = write_flights(cfg, progress, name, indoor, trace, final, indoor_speeds,
                                        indoor_labels(cfg))  # fmt: skip
                results.setdefault("flights", []).extend(written)
    results["wall_s"] = time.perf_counter() - t_all
    copy_aliases(results, aliases)
    common.write_json_atomic(results_path, results)
    if "realistic" in results:
        both = eval_report.sensing_json(results)
        common.write_json_atomic(os.path.join(cfg.out_dir, "sim_to_real.json"), both)
    with open(os.path.join(cfg.out_dir, "table.md"), "w") as f:
        f.write(eval_report.markdown(results))
    if cfg.figures:
        progress.status("drawing figures")
        t0 = time.perf_counter()
        eval_report.figures(results, traces, planners, cfg, state0=state)
        results["figures_s"] = time.perf_counter() - t0
        common.write_json_atomic(results_path, results)
    print(eval_report.console_table(results), flush=True)
    wrote = ["results.json", "table.md"] + (["figures"] if cfg.figures else [])
    wrote += [f"{len(results['flights'])} flights (flights/*.mcap)"] if flights else []
    progress.line(f"wrote {', '.join(wrote)} to {cfg.out_dir} ({results['wall_s']:.0f} s in all)")
    return results


if __name__ == "__main__":
    from fpjax.base import cli

    cli.run_main(main, EvalConfig, PRESETS, prog="train.evaluate")
