"""train.failures: plan clearance against closed-form geometry, the collision classes on made-up
flights, and the shadow-expert flight reproducing train.evaluate's outcomes."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import env as envlib
from envs.world import from_arrays
from fpjax import statevec as sv
from train import evaluate, failures

T = 1.6
ENV = envlib.EnvConfig()
TRUNK_X, TRUNK_R = 5.0, 0.3


def _line(v, y=0.0, z=1.5):
    """Control points of a constant-velocity flight along +x from (0, y, z) at v m/s: x(t) = v t."""
    k = np.arange(8)[:, None]
    return np.concatenate([k / 7 * v * T, np.full((8, 1), y), np.full((8, 1), z)], 1).astype(np.float32)


def _world():
    w = from_arrays([0, 0, 1.5], [30, 0, 1.5], trees_Nx3=[[TRUNK_X, 0.0, TRUNK_R]])
    return jax.tree.map(lambda a: a[None], w)  # one world (B = 1)


def test_plan_checks_match_the_closed_form_clearance():
    # Straight at 5 m/s the centre comes within drone + trunk radius (0.5 m) of the axis at
    # x = 4.5 m, t = 0.9 s: unclear over 1 s, clear over 0.8 s and over the 0.1 s replan interval.
    # The expert's plan, 1 m to the side, stays 0.7 m from the surface: clear; the gap is 1 m.
    plan, side = _line(5.0), _line(5.0, y=1.0)
    trace = {"plan_w": jnp.asarray(plan)[None, None], "expert_w": jnp.asarray(side)[None, None]}
    for check_s, clear_win in ((1.0, False), (0.8, True)):
        cfg = failures.FailuresConfig(check_s=check_s, check_points=41)
        now, win, exp, gap = (np.asarray(a)[0, 0] for a in failures.plan_checks(trace, _world(), ENV, cfg))
        assert bool(now) and bool(win) == clear_win and bool(exp)
        assert float(gap) == pytest.approx(1.0, abs=1e-5)
    with pytest.raises(ValueError, match="check_s"):
        failures.FailuresConfig(check_s=2.0)


def _flight(yaw=0.0, ground=False):
    """S = 8 replans of one world flying +x at 5 m/s toward the trunk, hitting it after replan 6."""
    S = 8
    x = 0.5 * np.arange(S, dtype=np.float32)
    pos = np.stack([x, np.zeros(S), np.full(S, 1.5)], -1).astype(np.float32)
    end = pos + np.array([0.5, 0, 0], np.float32)
    end[6] = [3.49, 0.0, 1.5]  # (the struck trunk is the one nearest the end, the only one here)
    if ground:
        end[6] = [3.0, 0.0, 0.1]
    hit = np.zeros(S, bool)
    hit[6] = True
    quat = np.tile(np.asarray(sv.yaw_quat(jnp.float32(yaw))), (S, 1))
    return {"pos": pos[:, None], "end_pos": end[:, None], "hit": hit[:, None], "quat": quat[:, None]}


def _checks(now_at_hit=False):
    S = 8
    now = np.ones(S, bool)
    now[6] = now_at_hit
    win = np.arange(S) < 3  # the planner's plans unclear from replan 3 on
    exp = np.arange(S) <= 4  # the expert's clear up to replan 4: escape lead 2 replans
    return tuple(a[:, None] for a in (now, win, exp, np.zeros(S, np.float32)))


def test_collisions_fall_in_the_class_their_flight_shows():
    world = _world()
    (rec,) = failures.classify(_flight(), _checks(), world, ENV)
    # Facing the trunk from 5 m (inside the camera's 6 m) at every replan: seen since lead 6.
    assert rec["class"] == "ignored" and rec["step"] == 6
    assert rec["commit_s"] == pytest.approx(0.4) and rec["escape_lead_s"] == pytest.approx(0.2)
    assert rec["seen_lead_s"] == pytest.approx(0.6) and rec["speed_at_hit"] == pytest.approx(4.9, abs=1e-4)
    assert failures.classify(_flight(), _checks(now_at_hit=True), world, ENV)[0]["class"] == "tracking"
    # Flying backwards (camera facing away) the trunk is never in view.
    assert failures.classify(_flight(yaw=np.pi), _checks(), world, ENV)[0]["class"] == "unseen"
    assert failures.classify(_flight(ground=True), _checks(), world, ENV)[0]["class"] == "ground"
    no_exit = _checks()[:2] + (np.zeros((8, 1), bool), _checks()[3])
    assert failures.classify(_flight(), no_exit, world, ENV)[0]["class"] == "no_escape"
    speeds, ok = np.array([5.0]), np.array([False])
    summary = failures.summarize([rec], speeds, ok, _checks(), np.ones((8, 1), bool))["5"]
    assert summary["classes"]["ignored"] == 1 and summary["reaction_window_s_median"] == pytest.approx(0.4)
    assert summary["unclear_plan_rate"] == pytest.approx(5 / 8) and summary["avoidable_unclear_rate"] == 2 / 8


@pytest.mark.slow
def test_the_shadow_flight_reproduces_the_evaluation(tmp_path):
    ev = dataclasses.replace(
        failures.FailuresConfig().eval, planners=("yopo",), flowpilot_run="", trials=2, speeds=(8.0,),
        sparsities=(10.0,), max_time_s=4.0, out_dir=str(tmp_path / "eval"), latency_runs=1,
    )  # fmt: skip
    out = failures.main(failures.FailuresConfig(eval=ev, out=str(tmp_path / "f.json")))
    state, speeds = evaluate.grid_states(ev)
    planner = evaluate.make_planners(ev)["yopo"][0]
    final, _ = evaluate.Flyer(ev)("yopo", planner, state, False)
    want = np.asarray(final.status.success).mean()
    entry = out["planners"]["yopo"]["grid"]["10"]
    assert entry["by_speed"]["8"]["success"]["rate"] == pytest.approx(want)
    assert entry["by_speed"]["8"]["collisions"] == int(np.asarray(final.status.collision).sum())
    assert (tmp_path / "f.json").exists()
