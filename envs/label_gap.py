"""`python -m envs.label_gap`: how often the privileged expert's labels depend on what the camera
cannot see.

The privileged expert flies the grid's forests (val scene set); at every replan the same expert also
plans on the obstacles its camera could see (envs.visibility, `ExpertConfig.sensing_limited`) with
the same random key, so where both see the same obstacles the two plans are identical. Where they
differ, the privileged label dodges something absent from the frame it is paired with. Per speed:
the fraction of replans whose plans differ by more than `threshold_m` anywhere over the horizon,
and the mean of that largest difference over the differing replans.

Shapes: B worlds (trials x speeds), S replans.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs import closed_loop, forest, scenery, scenes
from envs import env as envlib
from envs import expert as expertlib
from fpjax import bernstein as bz
from fpjax.base import results_io


@dataclasses.dataclass(frozen=True)
class LabelGapConfig:
    speeds: tuple[float, ...] = (3.0, 4.0, 5.0, 6.0, 7.0, 8.0)
    sparsities: tuple[float, ...] = (10.0, 15.0)
    scene: str = "plain"  # envs.scenery.SCENES
    trials: int = 16
    seed: int = 0
    max_steps: int = 150  # replans flown per world (15 s: most flights end before)
    threshold_m: float = 0.3  # plans farther apart than this anywhere over the horizon differ
    json: str = ""  # also write the result here
    expert: expertlib.ExpertConfig = expertlib.ExpertConfig()


def gaps(state_B: envlib.State, key, ecfg: expertlib.ExpertConfig, max_steps: int):
    """Fly the privileged expert -> (gap_SxB largest plan difference in m, live_SxB replans flown)."""
    full = dataclasses.replace(ecfg, sensing_limited=False)
    limited = dataclasses.replace(ecfg, sensing_limited=True)
    t = jnp.linspace(0.0, bz.HORIZON_S, 33)

    def step(state, k):
        a, _ = closed_loop.expert_plan_batch(state, k, full)
        b, _ = closed_loop.expert_plan_batch(state, k, limited)
        gap = jnp.max(jnp.linalg.norm(bz.position(a, t) - bz.position(b, t), axis=-1), axis=-1)
        return envlib.step_batch(state, a), (gap, ~state.status.done)

    _, (gap, live) = jax.lax.scan(step, state_B, jax.random.split(key, max_steps))
    return gap, live


def summary(gap_SxB, live_SxB, speeds_B, speeds, threshold_m: float) -> dict:
    out = {}
    for v in speeds:
        cols = np.asarray(speeds_B) == v
        g, live = np.asarray(gap_SxB)[:, cols], np.asarray(live_SxB)[:, cols]
        differ = live & (g > threshold_m)
        out[f"{v:g}"] = {
            "replans": int(live.sum()),
            "differ_fraction": float(differ.sum() / max(live.sum(), 1)),
            "mean_gap_m_where_differ": float(g[differ].mean()) if differ.any() else 0.0,
        }
    return out


def main(cfg: LabelGapConfig) -> dict:
    result = {
        "benchmark": "envs.label_gap: privileged vs sensing-limited expert labels, same states and keys",
        "command": "python -m envs.label_gap " + " ".join(sys.argv[1:]),
        "commit": results_io.git_commit(),
        "device": jax.devices()[0].device_kind,
        "date": time.strftime("%Y-%m-%d"),
        "config": dataclasses.asdict(cfg),
        "by_sparsity": {},
    }
    fn = jax.jit(lambda s, k: gaps(s, k, cfg.expert, cfg.max_steps))
    for s in cfg.sparsities:
        env = envlib.EnvConfig(world=forest.WorldConfig(sparsity=s, **scenery.scene(cfg.scene)))
        trial_keys = jax.random.split(scenes.stream_key(cfg.seed, "val", int(s * 100)), cfg.trials)
        keys = jnp.repeat(trial_keys, len(cfg.speeds), axis=0)
        speeds_B = jnp.tile(jnp.asarray(cfg.speeds, jnp.float32), cfg.trials)
        t0 = time.perf_counter()
        gap, live = fn(closed_loop.reset_episodes(keys, speeds_B, env), jax.random.key(cfg.seed + 1))
        rows = summary(gap, live, speeds_B, cfg.speeds, cfg.threshold_m)
        result["by_sparsity"][f"{s:g}"] = rows
        wall = time.perf_counter() - t0
        for v, r in rows.items():
            print(f"sparsity {s:g} speed {v}: {json.dumps(r)}", file=sys.stderr, flush=True)
        print(
            f"sparsity {s:g}: {keys.shape[0]} worlds x {cfg.max_steps} replans in {wall:.1f} s",
            file=sys.stderr,
        )
    if cfg.json:
        results_io.write_json_atomic(cfg.json, result)
    return result


if __name__ == "__main__":
    from fpjax.base import cli

    cli.run_main(main, LabelGapConfig, {"default": LabelGapConfig()}, prog="envs.label_gap")
