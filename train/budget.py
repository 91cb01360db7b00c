"""The pipeline's time: each training stage's box, the `--minutes` budget, and the ablations' equal share.

`TrainBox` is one training stage's length, batch and time caps as a preset writes them.

`Budget` divides a whole-recipe wall budget (`train.pipeline --minutes=M`) among the training stages
as they start. Stage k, when it starts, gets the minutes still left, less the expected wall of the
fixed stages still ahead of it (the aggregation rounds' collections, the checkpoint choice and the
test grid), in proportion to its box's own `minutes` among the training stages not yet run:

    cap_k = (60 M - elapsed - reserve ahead) * w_k / sum(w of the training stages from k on)

so a slow stage (generation, a compile) costs the later ones, and time a stage leaves unused goes to
them. A stage's step count is only an upper bound (its box's steps scaled by cap_k over its own
minutes, times HEADROOM): the cap ends it, and train.loop fits the learning-rate schedule to the cap.
Allotments are written to `budget.json` under the root when made, and a rerun reuses them, so a
resumed stage keeps its length; the recipe's wall time so far goes to `budget_clock.json`, so a rerun
divides what the recipe has left, not a fresh budget. Outside the budget: the ablations, which get
the measured time of what they are compared with (`equal_minutes`, `equal_training`), and the
benchmarks.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time

import numpy as np

from fpjax import checkpoint
from train import common, loop

HEADROOM = 4.0  # budgeted stages' steps: this many times the box's steps per minute, so the cap binds
MIN_STAGE_S = 30.0  # a stage whose share is spent still trains this long, to leave a checkpoint
ROUND_STAGES = ("dagger", "latents_agg", "phase2_agg")  # an aggregation round: collect, encode, train
# Hard wall limit of a budgeted stage past its cap: the checkpoint and the post-training summary, whose
# validation loss and plan error compile cold in over 2 minutes on an H200 host (results/recipe_stages.json).
STAGE_MARGIN_S = 300.0


@dataclasses.dataclass(frozen=True)
class TrainBox:
    """One training stage's length, batch and time boxes."""

    steps: int  # loop.steps: also the length of the LR schedule
    batch_size: int
    minutes: float = 0.0  # loop.max_minutes: checkpoint and stop at the first log step past it; 0: none
    timeout_s: float = 0.0  # hard wall limit of the stage (the cap above is the graceful one); 0: none


class Budget:
    """`--minutes` over the training stages in `boxes` (stage name -> TrainBox, the weights); `reserve_s`
    maps the fixed stages that count against the budget to their expected seconds."""

    def __init__(self, minutes: float, boxes: dict, reserve_s: dict, path: str, clock=time.perf_counter):
        bad = [n for n, b in boxes.items() if b.minutes <= 0]
        if bad:
            shown = ", ".join(bad)
            raise ValueError(f"--minutes needs a share for every training stage: {shown} has minutes=0")
        floor = sum(reserve_s.values()) + MIN_STAGE_S * len(boxes)
        if minutes * 60 < floor:
            raise ValueError(
                f"--minutes={minutes:g} leaves nothing to train: the collections and the evaluation are "
                f"expected to take {sum(reserve_s.values()) / 60:.1f} min, and each of the {len(boxes)} "
                f"training stages needs at least {MIN_STAGE_S:g} s ({floor / 60:.1f} min in all)"
            )
        self.minutes, self.boxes, self.reserve_s = minutes, boxes, reserve_s
        self.path, self.clock = path, clock
        self.t0 = clock()
        try:
            with open(path) as f:
                self.allotted = json.load(f)
        except FileNotFoundError:
            self.allotted = {}
        # The wall time earlier invocations of this recipe spent (a rerun after an interruption): the
        # budget is the recipe's, not each invocation's, so it is counted on rather than restarted.
        self.clock_path = os.path.splitext(path)[0] + "_clock.json"
        try:
            with open(self.clock_path) as f:
                self.spent_before_s = float(json.load(f)["spent_s"])
        except FileNotFoundError:
            self.spent_before_s = 0.0

    def spent_s(self) -> float:
        """Wall seconds of the recipe so far, earlier invocations included (as of their last save)."""
        return self.spent_before_s + self.clock() - self.t0

    def save_clock(self) -> None:
        """Records `spent_s` (at each allotment and after each stage): an interrupted run loses at most
        the time since, which a rerun then does not count."""
        common.write_json_atomic(self.clock_path, {"spent_s": round(self.spent_s(), 3)})

    def allot(self, name: str, order: list[str], done: dict) -> dict:
        """{"minutes", "steps", "timeout_s"} of training stage `name` (of the stage names `order`, the
        run's plan) starting now; made once and kept in `path`."""
        if name in self.allotted:
            return self.allotted[name]
        ahead = order[order.index(name) :]
        reserve = sum(self.reserve_s.get(n, 0.0) for n in ahead if n not in done)
        left_s = self.minutes * 60 - self.spent_s() - reserve
        weights = [self.boxes[n].minutes for n in ahead if n in self.boxes and n not in done]
        box = self.boxes[name]
        cap_s = max(left_s * box.minutes / sum(weights), MIN_STAGE_S)
        scale = max(cap_s / (60 * box.minutes), 1.0) * HEADROOM
        out = {
            "minutes": round(cap_s / 60, 3),
            "steps": math.ceil(box.steps * scale),
            "timeout_s": round(cap_s + STAGE_MARGIN_S, 1) if box.timeout_s else 0.0,
        }
        self.allotted[name] = out
        common.write_json_atomic(self.path, self.allotted)
        self.save_clock()
        return out


def with_length(train_cfg, steps: int, minutes: float):
    """A train.vae / distill / wam config with loop.steps and loop.max_minutes replaced (the warmup
    kept within the run)."""
    loop_cfg = dataclasses.replace(train_cfg.loop, steps=steps, max_minutes=minutes)
    opt = dataclasses.replace(train_cfg.optim, warmup_steps=min(train_cfg.optim.warmup_steps, steps))
    return dataclasses.replace(train_cfg, loop=loop_cfg, optim=opt)


def steady_rate(run_dir: str) -> tuple[float, float] | None:
    """(steps per second after compilation, seconds before the first logged step) of a train.loop run
    from its metrics.jsonl (rows of one invocation, `wall_s` since its start); None if it cannot tell."""
    rows = [r for r in loop.metrics_rows(run_dir) if "wall_s" in r and r.get("finite", True)]
    if len(rows) < 2 or rows[-1]["wall_s"] <= rows[0]["wall_s"]:
        return None
    rate = (rows[-1]["step"] - rows[0]["step"]) / (rows[-1]["wall_s"] - rows[0]["wall_s"])
    return rate, rows[0]["wall_s"]


def equal_minutes(bc, stages: list, done: dict):
    """The ablation's run given the GPU minutes the aggregation rounds took (collection, encoding and
    training, as measured): that time cap, and a step count (the schedule's length) that fills it at
    the rounds' steady training rate after the overhead (compilation) one training stage had."""
    rounds = [st for st in stages if st.name.startswith(ROUND_STAGES) and st.name in done]
    wall = sum(done[st.name]["wall_s"] for st in rounds)
    trains = [st for st in rounds if st.name.startswith("phase2_agg")]
    rates = [steady_rate(st.cfg.run_dir) for st in trains]
    if trains and all(rates):
        rate = float(np.mean([r for r, _ in rates]))
        overhead = float(np.mean([done[st.name]["wall_s"] - st.cfg.loop.steps / rate for st in trains]))
        steps = rate * max(wall - max(overhead, 0.0), 0.0)
    else:  # no timing in the logs: the rounds' steps per second of wall time
        train_wall = sum(done[st.name]["wall_s"] for st in trains)
        steps = sum(st.cfg.loop.steps for st in trains) * wall / max(train_wall, 1e-9)
    return with_length(bc, max(1, round(steps)), wall / 60)


def _full_model_training(name: str) -> bool:
    """Phase 1, Phase 2 and every round's training: what the action-only model's budget matches."""
    return name in ("phase1", "phase2") or name.startswith("phase2_agg")


def equal_training(ao, stages: list, done: dict):
    """The action-only model's run given what the full model's training took: the steps its Phase 1,
    Phase 2 and rounds' runs reached (their latest checkpoints) and their measured minutes."""
    runs = [st for st in stages if _full_model_training(st.name) and st.name in done]
    steps = sum(checkpoint.latest_step(st.cfg.run_dir) or 0 for st in runs)
    wall = sum(done[st.name]["wall_s"] for st in runs)
    return with_length(ao, max(1, steps), wall / 60)
