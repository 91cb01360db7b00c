"""`python -m train.evaluate`: the paper's closed-loop grid (Sec. IV-B) in our simulator.

Every planner flies the same scenes and start-goal pairs: for sparsity s, trial i and speed v the
world key is fold_in(fold_in(seed, s), i) and the speed v, identical across planners. A planner
replans every 0.1 s; the controller tracks the latest plan at 100 Hz (envs.env). Planners:

  flowpilot       a train.phase2 run, full joint denoising (3 Euler steps)
  depth_frozen    the same run, video latents held at noise, t_v = 1 (paper Table I ablation)
  action_only     a train.phase2 run of ModelConfig(video=False)
  expert          the privileged planner (upper bound; it sees every obstacle)
  yopo            reactive motion primitives on the current depth image, in the style of YOPO
  ego             local map fused from depth + odometry, gradient optimization, in the style of EGO-Planner

Metrics (per cell and pooled; README defines them): success rate, collision rate, timeout rate, task
time (successful episodes), mean speed (path length / flight time), peak speed, v_cmd ratio (mean speed
over commanded speed), normalized jerk (integral |j_ref|^2 dt * T^5 / L^2, dimensionless, T flight time,
L path length), planning latency (median jitted plan at batch 1 on this device).

Outputs in out_dir: results.json, table.md (like the paper's Table I), and figures: success_vs_speed.png
(Fig. 4), flight.png (Fig. 5), future_depth.png (Fig. 6), plus the zero-shot indoor run.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np

from envs import closed_loop, forest
from envs import env as envlib
from envs import expert as expertlib
from train import common
from train.bench import call_seconds

ALL_PLANNERS = ("flowpilot", "depth_frozen", "action_only", "expert", "yopo", "ego")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    flowpilot_run: str = "runs/quick/phase2"
    action_only_run: str = ""  # empty: the action_only planner is skipped
    distill_run: str = ""  # empty: V_c from the VAE encoder
    planners: tuple[str, ...] = ALL_PLANNERS
    speeds: tuple[float, ...] = (3.0, 4.0, 5.0, 6.0, 7.0, 8.0)
    sparsities: tuple[float, ...] = (10.0, 15.0)
    trials: int = 20
    seed: int = 0
    max_time_s: float = 30.0
    indoor: bool = True
    indoor_speed: float = 3.0
    # Doors off the straight line make indoor routes ~1.7x longer: 30 s at 3 m/s timed them out.
    indoor_max_time_s: float = 60.0
    indoor_guided_expert: bool = True  # the indoor expert row plans along envs.guide's field
    figures: bool = True
    latency_runs: int = 50
    out_dir: str = "runs/eval"

    def __post_init__(self):
        bad = [p for p in self.planners if p not in ALL_PLANNERS]
        if bad:
            raise ValueError(f"EvalConfig.planners: unknown {bad}; choose from {ALL_PLANNERS}")
        if self.trials < 1 or not self.speeds or not self.sparsities:
            raise ValueError("EvalConfig needs trials >= 1 and at least one speed and sparsity")


PRESETS = {
    "default": EvalConfig(),
    "quick": EvalConfig(
        speeds=(5.0, 8.0),
        sparsities=(15.0,),
        trials=2,
        max_time_s=12.0,
        indoor_max_time_s=12.0,
        latency_runs=5,
    ),
}


def make_planners(cfg: EvalConfig) -> dict:
    """name -> (closed_loop.Planner, policy or None); planners whose inputs are missing are skipped."""
    from envs.baselines import ego, yopo
    from train.policy import Policy

    out = {}
    for name in cfg.planners:
        if name in ("flowpilot", "depth_frozen"):
            if not cfg.flowpilot_run:
                continue
            pol = Policy(cfg.flowpilot_run, mode="full" if name == "flowpilot" else "frozen",
                         distill_run=cfg.distill_run)  # fmt: skip
            if name == "depth_frozen" and not pol.cfg.video:
                continue
            out[name] = (pol.planner(), pol)
        elif name == "action_only":
            if cfg.action_only_run:
                pol = Policy(cfg.action_only_run, distill_run=cfg.distill_run)
                out[name] = (pol.planner(), pol)
        elif name == "expert":
            out[name] = (closed_loop.expert_planner(expertlib.ExpertConfig()), None)
        elif name == "yopo":
            out[name] = (yopo.planner(), None)
        elif name == "ego":
            out[name] = (ego.planner(), None)
    return out


def scenes(cfg: EvalConfig, sparsity: float):
    """Keys and speeds of every (trial, speed) episode of one sparsity: the same for every planner."""
    base = jax.random.fold_in(jax.random.key(cfg.seed), int(round(sparsity * 100)))
    trial_keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(cfg.trials))
    keys = jnp.repeat(trial_keys, len(cfg.speeds), axis=0)
    speeds = jnp.tile(jnp.asarray(cfg.speeds, jnp.float32), cfg.trials)
    return keys, speeds


def grid_env(cfg: EvalConfig, sparsity: float) -> envlib.EnvConfig:
    """The scene config of one sparsity, trees padded to the densest grid cell's count: every sparsity
    then has the same array shapes, and one compiled closed loop per planner serves the whole grid."""
    n_max = max(forest.WorldConfig(sparsity=s).n_target for s in cfg.sparsities)
    world = forest.WorldConfig(sparsity=sparsity, max_trees=n_max)
    return envlib.EnvConfig(world=world, max_time=cfg.max_time_s)


def _stepping_env(cfg: EvalConfig) -> envlib.EnvConfig:
    # Stepping reads only the world's extents from the config (bounds), never its sparsity, so the
    # reset states of every sparsity carry this one config, and the jitted loop is not retraced.
    return grid_env(cfg, cfg.sparsities[0])


class Flyer:
    """Closed loops compiled ahead of time once per (planner, record, steps, input shapes) and reused.

    `compile_all` lowers every job (tracing holds the GIL) and then compiles them on a thread pool:
    XLA's compiler runs outside the GIL, so on a many-core host the planners compile side by side.
    ``compile_s[name]`` is each planner's compile time (summed over its jobs); ``compile_wall_s`` the
    pool's wall time."""

    def __init__(self, cfg: EvalConfig):
        self.cfg, self._fns, self.compile_s, self.compile_wall_s = cfg, {}, {}, 0.0
        self.key = jax.random.key(cfg.seed + 7)  # the closed loops' replan keys: the same for every planner

    def _sig(self, name, state, record):
        steps = int(round(state.cfg.max_time / state.cfg.replan_dt))  # the episodes' own time limit
        leaves, tree = jax.tree.flatten(state)
        return (name, record, steps, tree, tuple((a.shape, a.dtype) for a in leaves)), steps

    def compile_all(self, jobs) -> None:
        """jobs: (name, planner, state, record) tuples; those already compiled are skipped."""
        lowered = {}
        for name, planner, state, record in jobs:
            sig, steps = self._sig(name, state, record)
            if sig not in self._fns and sig not in lowered:
                fn = closed_loop.jit_run(planner, steps, record)
                lowered[sig] = fn.lower(planner.consts, state, self.key)

        def compile_one(item):
            sig, low = item
            t0 = time.perf_counter()
            return sig, low.compile(), time.perf_counter() - t0

        t0 = time.perf_counter()
        with ThreadPoolExecutor(max(1, min(len(lowered), os.cpu_count() or 1))) as pool:
            for sig, exe, secs in pool.map(compile_one, lowered.items()):
                self._fns[sig] = exe
                self.compile_s[sig[0]] = self.compile_s.get(sig[0], 0.0) + secs
        self.compile_wall_s += time.perf_counter() - t0

    def __call__(self, name, planner, state: envlib.State, record: bool):
        sig, _ = self._sig(name, state, record)
        if sig not in self._fns:
            self.compile_all([(name, planner, state, record)])
        return self._fns[sig](planner.consts, state, self.key)


def indoor_states(cfg: EvalConfig) -> tuple[envlib.State, np.ndarray]:
    """The zero-shot man-made layouts: ``trials`` episodes at ``indoor_speed``."""
    icfg = envlib.EnvConfig(world=forest.WorldConfig(layout="indoor"), max_time=cfg.indoor_max_time_s)
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(cfg.seed + 99), i))(jnp.arange(cfg.trials))
    speeds = np.full((cfg.trials,), cfg.indoor_speed, np.float32)
    return closed_loop.reset_episodes(keys, speeds, icfg), speeds


def grid_states(cfg: EvalConfig) -> tuple[envlib.State, np.ndarray]:
    """The episodes of every sparsity in one batch (sparsity-major) and each episode's speed: one
    flight per planner covers the whole grid."""
    step_cfg = _stepping_env(cfg)
    states, speeds = [], []
    for s in cfg.sparsities:
        keys, v = scenes(cfg, s)
        st = closed_loop.reset_episodes(keys, v, grid_env(cfg, s))
        states.append(dataclasses.replace(st, cfg=step_cfg))
        speeds.append(np.asarray(v))
    return jax.tree.map(lambda *a: jnp.concatenate(a), *states), np.concatenate(speeds)


def _rows(tree, sl: slice):
    return jax.tree.map(lambda a: a[sl], tree)


def plan_latency_ms(planner, ecfg: envlib.EnvConfig, runs: int) -> float:
    """Median wall time of one jitted replan at batch 1 (observation already on the device)."""
    state = closed_loop.reset_episodes(jax.random.key(0)[None], jnp.array([5.0]), ecfg)
    memory = planner.init(state)
    fn = jax.jit(lambda c, m, s, k: closed_loop.bind(planner, c).plan(m, s, k))
    c = planner.consts  # weights as arguments, on the device, as onboard
    jax.block_until_ready(fn(c, memory, state, jax.random.key(1)))
    keys = iter(range(runs))  # a fresh key per timed call, as a replan gets
    t = call_seconds(lambda: fn(c, memory, state, jax.random.key(next(keys))), runs)
    return float(np.median(t) * 1e3)


def main(cfg: EvalConfig) -> dict:
    from train import eval_report

    os.makedirs(cfg.out_dir, exist_ok=True)
    planners = make_planners(cfg)
    results = {"config": dataclasses.asdict(cfg), "device": jax.devices()[0].device_kind, "grid": {}}
    traces = {}
    fly = Flyer(cfg)
    results_path = os.path.join(cfg.out_dir, "results.json")
    t_all = time.perf_counter()
    state, speeds = grid_states(cfg)
    indoor, indoor_speeds = indoor_states(cfg) if cfg.indoor else (None, None)
    # One flight is recorded for the Fig. 5 figure: FlowPilot's, or the expert's without it.
    recorded = "flowpilot" if "flowpilot" in planners else "expert"
    indoor_planners = {name: planner for name, (planner, _) in planners.items()}
    if "expert" in planners and cfg.indoor_guided_expert:
        indoor_planners["expert"] = closed_loop.expert_planner(expertlib.ExpertConfig(guide=True))
    jobs = []
    for name, (planner, _) in planners.items():
        jobs.append((name, planner, state, name == recorded))
        if indoor is not None:
            jobs.append((name, indoor_planners[name], indoor, False))
    fly.compile_all(jobs)
    results["compile_wall_s"] = fly.compile_wall_s
    print(f"evaluate: {len(jobs)} closed loops compiled in {fly.compile_wall_s:.1f} s "
          f"(summed {sum(fly.compile_s.values()):.1f} s)", file=sys.stderr, flush=True)  # fmt: skip
    n = cfg.trials * len(cfg.speeds)  # episodes per sparsity
    for name, (planner, _) in planners.items():
        t0 = time.perf_counter()
        record = name == recorded
        final, trace = fly(name, planner, state, record)
        for j, s in enumerate(cfg.sparsities):
            sl = slice(j * n, (j + 1) * n)
            ep = closed_loop.episode_metrics(_rows(final, sl), speeds[sl])
            pooled = closed_loop.pool(ep)
            cells = {f"{v:g}": r for v, r in closed_loop.pool_by_speed(ep, cfg.speeds).items()}
            results["grid"].setdefault(name, {})[f"{s:g}"] = {"pooled": pooled, "by_speed": cells}
            if record and trace is not None:
                tr = jax.tree.map(lambda a, sl=sl: a[:, sl], jax.device_get(trace))
                traces[(name, s)] = (jax.device_get(_rows(final.world, sl)), tr, ep)
            print(f"evaluate: {name} sparsity {s:g}: success {pooled['success_rate']:.2f}",
                  file=sys.stderr, flush=True)  # fmt: skip
        wall = time.perf_counter() - t0
        results.setdefault("fly_s", {})[name] = wall
        print(f"evaluate: {name}: {len(speeds)} episodes flown in {wall:.1f} s "
              f"(compiling it took {fly.compile_s[name]:.1f} s)", file=sys.stderr, flush=True)  # fmt: skip
        results["wall_s"] = time.perf_counter() - t_all
        common.write_json_atomic(results_path, results)  # partial results survive an interruption
    ecfg = envlib.EnvConfig(max_time=cfg.max_time_s)
    results["latency_ms"] = {n: plan_latency_ms(p, ecfg, cfg.latency_runs) for n, (p, _) in planners.items()}
    if indoor is not None:
        for name, planner in indoor_planners.items():
            final, _ = fly(name, planner, indoor, False)
            results.setdefault("indoor", {})[name] = closed_loop.summarize(final, indoor_speeds)
    results["wall_s"] = time.perf_counter() - t_all
    common.write_json_atomic(results_path, results)
    with open(os.path.join(cfg.out_dir, "table.md"), "w") as f:
        f.write(eval_report.markdown(results))
    if cfg.figures:
        eval_report.figures(results, traces, planners, cfg)
    print(eval_report.markdown(results))
    return results


if __name__ == "__main__":
    from train.cli import parse

    main(parse(EvalConfig, PRESETS, prog="train.evaluate"))
