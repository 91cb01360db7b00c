"""train.targets: issue 20's flight-quality targets read from a flight.json and issue 22's sensing targets
from a sim_to_real.json, met or missed by how much."""

import json

import pytest

from train import targets


def _planner(pooled, cells, speed=6.0, ratio=0.95, jerk=10.0):
    return {"pooled_success": pooled, "pooled_ci95": [pooled - 0.02, pooled + 0.02], "cells": cells,
            "mean_speed": speed, "v_cmd_ratio": ratio, "norm_jerk": jerk}  # fmt: skip


def _flight():
    keys = [f"{s}/{v}" for s in (10, 15) for v in range(3, 9)]
    fp = dict.fromkeys(keys, 0.98) | {"10/8": 0.70, "10/7": 0.86}  # the last full run's 8 m/s weakness
    yopo = dict.fromkeys(keys, 0.96)
    ego = dict.fromkeys(keys, 0.94) | {"15/3": 1.0}
    planners = {
        "flowpilot": _planner(0.89, fp, speed=5.2, ratio=0.84, jerk=12.0),
        "depth_frozen": _planner(0.85, fp),
        "action_only": _planner(0.91, fp),
        "expert": _planner(1.0, dict.fromkeys(keys, 1.0), speed=6.0, ratio=0.96, jerk=10.0),
        "yopo": _planner(0.96, yopo),
        "ego": _planner(0.95, ego),
    }
    paired = {"flowpilot vs yopo": {"pooled": {"verdict": "lower"}}}
    return {"device": "NVIDIA H100 80GB HBM3", "recipe_minutes": 24.0,
            "test_grid": {"planners": planners, "paired": paired}}  # fmt: skip


def test_each_target_is_met_or_missed_by_how_much():
    rows = {r["target"]: r for r in targets.check(_flight())}
    pooled = rows["FlowPilot pooled success"]
    assert pooled["met"] is False and pooled["short_by"] == pytest.approx(0.08)
    worst = rows["FlowPilot's worst cell"]
    assert worst["cell"] == "10/8" and worst["short_by"] == pytest.approx(0.20)
    yopo = rows["FlowPilot pooled success at or above yopo's"]
    assert yopo["met"] is False and yopo["short_by"] == pytest.approx(0.07) and yopo["paired"] == "lower"
    cells = rows["cells where FlowPilot is at or above yopo and ego"]
    assert cells["value"] == 9 and cells["threshold"] == 10 and cells["of"] == 12 and cells["short_by"] == 1
    assert rows["depth_frozen below full FlowPilot (pooled success)"]["met"] is True
    action = rows["action_only below full FlowPilot (pooled success)"]
    assert action["met"] is False and action["short_by"] == pytest.approx(0.02)
    speed = rows["FlowPilot mean_speed (expert's minus 10 %)"]
    assert speed["threshold"] == pytest.approx(5.4) and speed["short_by"] == pytest.approx(0.2)
    assert rows["FlowPilot v_cmd_ratio (expert's minus 10 %)"]["met"] is False
    assert rows["FlowPilot norm_jerk (at most the expert's)"]["short_by"] == pytest.approx(2.0)
    assert rows["recipe wall minutes"]["met"] is True
    line = targets.describe(yopo)
    assert "MISSED by 0.07" in line and "paired: lower" in line
    json.dumps(list(rows.values()), allow_nan=False)


def test_a_frozen_choice_measures_the_ablation_against_the_joint_sampler():
    flight = _flight()
    planners = flight["test_grid"]["planners"]
    planners["depth_frozen"] = dict(planners["flowpilot"])  # the choice flew FlowPilot frozen
    planners["flowpilot_joint"] = _planner(0.80, planners["flowpilot"]["cells"])
    flight["test_grid"]["paired"]["flowpilot vs depth_frozen"] = {"pooled": {"verdict": "not separated"}}
    # FlowPilot (frozen) above its joint sampler, paired: the full model is the lower one.
    flight["test_grid"]["paired"]["flowpilot vs flowpilot_joint"] = {"pooled": {"verdict": "higher"}}
    rows = {r["target"]: r for r in targets.check(flight)}
    row = rows["depth_frozen below full FlowPilot (pooled success)"]
    assert row["met"] is False and row["short_by"] == pytest.approx(0.09) and row["paired"] == "lower"
    del flight["test_grid"]["paired"]["flowpilot vs flowpilot_joint"]
    rows = {r["target"]: r for r in targets.check(flight)}
    # Never the pairing of FlowPilot with depth_frozen, its own alias here.
    assert rows["depth_frozen below full FlowPilot (pooled success)"]["paired"] is None


def test_planners_not_flown_leave_their_targets_unchecked():
    flight = _flight()
    for name in ("ego", "action_only", "expert"):
        del flight["test_grid"]["planners"][name]
    rows = {r["target"]: r for r in targets.check(flight)}
    assert rows["FlowPilot pooled success at or above ego's"]["met"] is None
    assert "cells where FlowPilot is at or above yopo" in rows  # the baselines flown
    assert "not checked (the grid did not fly expert)" in targets.describe(
        rows["speed and smoothness against the expert"]
    )
    assert targets.check({"test_grid": {"planners": {}}})[0]["met"] is None


def test_sensing_targets_read_the_loss_and_the_lead_on_realistic_sensing():
    def p(x):
        return {"pooled_success": x}

    both = {
        "ideal": {"planners": {"flowpilot": p(0.95), "yopo": p(0.95), "ego": p(1.0)}},
        "realistic": {"planners": {"flowpilot": p(0.88), "yopo": p(0.80), "ego": p(0.99)},
                      "paired": {"flowpilot vs ego": {"pooled": {"verdict": "lower"}}}},
        "degradation_paired": {"flowpilot": {"difference_ci95": [0.03, 0.11]}},
    }  # fmt: skip
    rows = {r["target"]: r for r in targets.check_sensing(both)}
    loss = rows["FlowPilot's loss on realistic sensing (pooled success)"]
    assert loss["met"] is False and loss["short_by"] == pytest.approx(0.02) and loss["ci95"] == [0.03, 0.11]
    yopo = rows["FlowPilot's lead over yopo on realistic sensing"]
    assert (
        yopo["met"] is False
        and yopo["value"] == pytest.approx(0.08)
        and yopo["short_by"] == pytest.approx(0.02)
    )
    ego = rows["FlowPilot's lead over ego on realistic sensing"]
    assert ego["short_by"] == pytest.approx(0.21) and ego["paired"] == "lower"
    del both["realistic"]["planners"]["flowpilot"]
    assert targets.check_sensing(both)[0]["met"] is None  # the classical planners' run: nothing to check
