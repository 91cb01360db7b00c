"""The privileged expert, plain and guided (envs.guide), on train.evaluate's indoor scenes.

    python scripts/indoor_expert.py [--trials=20] [--inflate=0.35]

Same scenes, time limit and replan keys as `python -m train.evaluate`'s indoor run; one line per
variant with its success, collision, timeout and out-of-bounds rates and the mean flight time.
"""

from __future__ import annotations

import argparse
import time

import jax

from envs import closed_loop
from envs import expert as expertlib
from envs import guide as guidelib
from train import evaluate


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--inflate", type=float, default=guidelib.GuideConfig().inflate)
    args = ap.parse_args()
    cfg = evaluate.EvalConfig(trials=args.trials)
    grid = guidelib.GuideConfig(inflate=args.inflate)
    state, speeds = evaluate.indoor_states(cfg)
    steps = int(round(state.cfg.max_time / state.cfg.replan_dt))  # the episodes' own limit, as train.evaluate
    for guide in (False, True):
        planner = closed_loop.expert_planner(expertlib.ExpertConfig(guide=guide, guide_grid=grid))
        t0 = time.perf_counter()
        final, _ = closed_loop.jit_run(planner, steps)(planner.consts, state, jax.random.key(cfg.seed + 7))
        ep = closed_loop.episode_metrics(final, speeds)
        rates = " ".join(
            f"{k} {ep[k].mean():.3f}" for k in ("success", "collision", "timeout", "out_of_bounds")
        )
        flight = ep["time"][ep["success"]].mean() if ep["success"].any() else float("nan")
        print(f"guide={guide} trials={cfg.trials}: {rates}, mean flight {flight:.1f} s "
              f"({time.perf_counter() - t0:.0f} s incl. compile)", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
