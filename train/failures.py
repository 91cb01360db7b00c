"""Where a planner's collisions come from: the plan it chose, or the flight after a clear plan.

`python -m train.failures` flies planners over the test grid exactly as train.evaluate does (the
same episodes and replan keys, ideal sensing, so its success rates are evaluate's), while a shadow
privileged expert plans from every state the planner visits (recorded, never flown). A plan is
*clear* over a window when the drone's centre, following the plan's curve, stays `drone_radius` off
every obstacle and the ground at `check_points` instants (envs.world.collides). Lead 0 is the replan
whose plan was being tracked when the drone hit. ``escape_lead_s`` is how long before the hit the
shadow expert last had a plan clear over `check_s`; ``seen_lead_s`` how long before the hit the
struck trunk (the one nearest the drone at the end of the hit's step) first came into the camera's
view and range (envs.visibility, no occlusion; looking back 2 s). Each collision falls in one class:

- ``ground``: the drone hit the ground, not an obstacle.
- ``tracking``: the plan flown at the hit was clear over the replan interval: the vehicle left it.
- ``no_escape``: the shadow expert had no clear plan from any state of the flight.
- ``unseen``: the trunk came into view only after the last replan that had an escape.
- ``ignored``: the trunk was in view while an escape existed, and the planner's plans ran into it
  (``reaction_window_s`` = seen_lead_s - escape_lead_s: the time it had to turn away).

Per collision it also records ``commit_s``, how long the planner's plans had been continuously
unclear over `check_s` before the hit. Per speed: the share of replans whose plan was not clear
(``unclear_plan_rate``), of those where the expert's from the same state was (``avoidable``), and
the mean distance between the planner's and the expert's plan over the check window, by outcome.

Shapes: B episodes, S replans, P check instants, N trees.
"""

from __future__ import annotations

import dataclasses
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs import closed_loop, quadrotor, scenes, visibility
from envs import env as envlib
from envs import expert as expertlib
from envs.world import collides
from fpjax import bernstein as bz
from fpjax import statevec as sv
from train import common, evaluate, stats

CLASSES = ("tracking", "ignored", "unseen", "no_escape", "ground")


@dataclasses.dataclass(frozen=True)
class FailuresConfig:
    eval: evaluate.EvalConfig = evaluate.EvalConfig(
        planners=("flowpilot",), generalisation=(), indoor=False, figures=False, trials=25,
        speeds=(4.0, 8.0),
    )  # fmt: skip
    check_s: float = 1.0  # s of a plan tested for clearance (8 m at 8 m/s, beyond the camera's 6 m)
    check_points: int = 21  # instants over check_s (and as many over the replan interval)
    out: str = ""  # JSON path; empty: print only

    def __post_init__(self):
        if not 0 < self.check_s <= bz.HORIZON_S:
            raise ValueError(f"FailuresConfig.check_s={self.check_s!r}: in (0, {bz.HORIZON_S}] s")
        if self.check_points < 2:
            raise ValueError(f"FailuresConfig.check_points={self.check_points!r}: at least 2")


def fly_with_shadow(planner: closed_loop.Planner, state_B: envlib.State, key, max_steps: int):
    """closed_loop.run of `planner` (the same replan keys), recording per replan the pre-step pose,
    the flown and the shadow expert's plans in the world frame, and the outcome after the step.
    -> (final state, trace of (S, B, ...) arrays)."""
    keys = jax.random.split(key, max_steps)
    ecfg = expertlib.ExpertConfig()

    def body(carry, k):
        memory, state = carry
        qs = jax.vmap(quadrotor.read_state)(state.data)
        yaw = jax.vmap(sv.yaw_of_quat)(qs.quat_x4)
        memory, ctrl = planner.plan(memory, state, k)
        shadow, _ = closed_loop.expert_plan_batch(state, jax.random.fold_in(k, 1), ecfg)
        to_world = jax.vmap(sv.ego_to_world_points)
        new = envlib.step_batch(state, ctrl)
        row = {
            "pos": qs.pos_x3, "quat": qs.quat_x4, "live": ~state.status.done,
            "plan_w": to_world(ctrl, qs.pos_x3, yaw), "expert_w": to_world(shadow, qs.pos_x3, yaw),
            "hit": new.status.collision & ~state.status.done,
            "end_pos": jax.vmap(quadrotor.read_state)(new.data).pos_x3,
        }  # fmt: skip
        return (memory, new), row

    (_, final), trace = jax.lax.scan(body, (planner.init(state_B), state_B), keys)
    return final, trace


def plan_checks(trace, world_B, env_cfg: envlib.EnvConfig, cfg: FailuresConfig):
    """Per (S, B): the flown plan clear over the replan interval and over check_s, the shadow
    expert's clear over check_s, and the mean gap between the two plans over check_s (m)."""
    t_now = jnp.linspace(0.0, env_cfg.replan_dt, cfg.check_points)
    t_win = jnp.linspace(0.0, cfg.check_s, cfg.check_points)
    r = env_cfg.drone_radius

    def clear(world, ctrl_8x3, t_P):
        pts = jax.vmap(lambda t: bz.position(ctrl_8x3, t, env_cfg.horizon_s))(t_P)
        return ~jnp.any(jax.vmap(lambda p: collides(world, p, r))(pts))

    def one(world, plan, expert):
        apart = jax.vmap(
            lambda t: bz.position(plan, t, env_cfg.horizon_s) - bz.position(expert, t, env_cfg.horizon_s)
        )
        gap = jnp.mean(jnp.linalg.norm(apart(t_win), axis=-1))
        return clear(world, plan, t_now), clear(world, plan, t_win), clear(world, expert, t_win), gap

    per_ep = jax.vmap(one, in_axes=(0, 0, 0))  # over B
    return jax.jit(jax.vmap(per_ep, in_axes=(None, 0, 0)))(world_B, trace["plan_w"], trace["expert_w"])


def struck_tree(world, pos_x3):
    """Index of the trunk nearest to a point (horizontal surface distance) and that distance."""
    d = jnp.linalg.norm(world.trees_Nx3[:, :2] - pos_x3[:2], axis=-1) - world.trees_Nx3[:, 2]
    d = jnp.where(world.tree_valid_N, d, jnp.inf)
    return jnp.argmin(d), jnp.min(d)


def trunk_in_view(world, idx, pos_Jx3, quat_Jx4, cam):
    """Whether trunk `idx` is in the camera's view and range from each pose (envs.visibility), (J,)."""
    one = lambda p, q: visibility.seen_masks(world, p, q, cam, 0.0)[0][idx]  # noqa: E731
    return jax.vmap(one)(jnp.asarray(pos_Jx3), jnp.asarray(quat_Jx4))


def _false_run(ok_S, s: int) -> int:
    """How many replans from s back (s, s-1, ...) were False before a True: s + 1 if none was."""
    back = ok_S[s::-1]
    return int(np.argmax(back)) if back.any() else s + 1


def classify(trace, checks, world_B, env_cfg: envlib.EnvConfig) -> list[dict]:
    """One record per collision: its class, leads, speed and whether the struck trunk was seen."""
    tr = jax.device_get(trace)
    now_ok, win_ok, exp_ok, _ = (np.asarray(a) for a in jax.device_get(checks))
    hit_SxB = np.asarray(tr["hit"])
    dt = env_cfg.replan_dt
    out = []
    for b in np.flatnonzero(hit_SxB.any(0)):
        s_hit = int(np.argmax(hit_SxB[:, b]))  # the replan whose plan was flown into the obstacle
        end = tr["end_pos"][s_hit, b]
        world = jax.tree.map(lambda a, b=b: a[b], world_B)
        idx, d = (np.asarray(x) for x in struck_tree(world, jnp.asarray(end)))
        ground = bool(end[2] < env_cfg.drone_radius and d >= env_cfg.drone_radius)
        commit, escape = _false_run(win_ok[:, b], s_hit), _false_run(exp_ok[:, b], s_hit)
        # Replans (looking back up to `look` of them) at which the struck trunk was in the camera's
        # view and range; the first sighting bounds how early a depth-only planner could react.
        look = min(s_hit, int(round(2.0 / dt)))
        at_J = s_hit - np.arange(look + 1)  # the replans at leads 0..look
        seen_J = np.asarray(
            trunk_in_view(world, idx, tr["pos"][at_J, b], tr["quat"][at_J, b], env_cfg.camera)
        )
        seen_lead = int(np.flatnonzero(seen_J).max()) if seen_J.any() else -1
        if ground:
            cls = "ground"
        elif now_ok[s_hit, b]:
            cls = "tracking"
        elif escape > s_hit:
            cls = "no_escape"  # the expert had no clear plan from any state of the flight
        elif seen_lead < escape:
            cls = "unseen"  # not in view at (or before) the last replan that had an escape
        else:
            cls = "ignored"  # in view while an escape existed; the planner's plans stayed unclear
        speed = float(np.linalg.norm(tr["end_pos"][s_hit, b] - tr["pos"][s_hit, b]) / dt)
        out.append({
            "episode": int(b), "class": cls, "step": s_hit, "commit_s": commit * dt,
            "escape_lead_s": escape * dt, "seen_lead_s": seen_lead * dt if seen_lead >= 0 else None,
            "struck_distance_m": float(d),
            "speed_at_hit": speed,
        })  # fmt: skip
    return out


def _median(x):
    return float(np.median(x)) if len(x) else None


def summarize(records: list[dict], speeds_B, success_B, checks, live_SxB) -> dict:
    """Class counts and lead medians per commanded speed, and the plan gap by outcome."""
    speeds_B = np.asarray(speeds_B)
    gap_SxB = np.asarray(jax.device_get(checks[3]))
    win_ok = np.asarray(jax.device_get(checks[1]))
    exp_ok = np.asarray(jax.device_get(checks[2]))
    live = np.asarray(live_SxB)
    out = {}
    for v in sorted(set(speeds_B.tolist())):
        mine = [r for r in records if speeds_B[r["episode"]] == v]
        n_ep = int(np.sum(speeds_B == v))
        ok = np.asarray(success_B)[speeds_B == v]
        cols = speeds_B == v
        lv = live[:, cols]
        # Replans where the expert's plan from the same state was clear and the planner's was not.
        avoidable = (~win_ok[:, cols]) & exp_ok[:, cols] & lv
        entry = {
            "episodes": n_ep,
            "success": {"rate": float(ok.mean()), "wilson95": stats.wilson(int(ok.sum()), n_ep)},
            "collisions": len(mine),
            "classes": {c: sum(r["class"] == c for r in mine) for c in CLASSES},
            "reaction_window_s_median": _median(
                [r["seen_lead_s"] - r["escape_lead_s"] for r in mine if r["class"] == "ignored"]
            ),
            "commit_s_median": _median([r["commit_s"] for r in mine]),
            "escape_lead_s_median": _median([r["escape_lead_s"] for r in mine]),
            "unclear_plan_rate": float(((~win_ok[:, cols]) & lv).sum() / max(lv.sum(), 1)),
            "avoidable_unclear_rate": float(avoidable.sum() / max(lv.sum(), 1)),
            "expert_unclear_rate": float(((~exp_ok[:, cols]) & lv).sum() / max(lv.sum(), 1)),
        }
        for name, sel in (("success", ok), ("failure", ~ok)):
            g = gap_SxB[:, cols][:, sel][lv[:, sel]]
            entry[f"plan_gap_m_{name}"] = float(np.mean(g)) if g.size else None
        out[f"{v:g}"] = entry
    return out


def describe(e: dict) -> str:
    """One console line of a speed's summary."""
    gaps = "/".join(
        "-" if e[k] is None else f"{e[k]:.2f}" for k in ("plan_gap_m_success", "plan_gap_m_failure")
    )
    return (
        f"success {e['success']['rate']:.2f}, {e['collisions']} collisions {e['classes']}, "
        f"reaction window {e['reaction_window_s_median']} s, escape lead {e['escape_lead_s_median']} s, "
        f"unclear plans {e['unclear_plan_rate']:.3f} (avoidable {e['avoidable_unclear_rate']:.3f}), "
        f"plan gap to the expert success/failure {gaps} m"
    )


def main(cfg: FailuresConfig) -> dict:
    ev = cfg.eval
    planners = evaluate.make_planners(ev)
    state, speeds = evaluate.grid_states(ev)
    steps = int(round(state.cfg.max_time / state.cfg.replan_dt))
    key = scenes.stream_key(ev.seed, ev.scene_set, evaluate._REPLAN_STREAM)
    results = {"config": dataclasses.asdict(cfg), "device": jax.devices()[0].device_kind, "planners": {}}
    for name, (planner, _) in planners.items():
        t0 = time.perf_counter()
        fn = jax.jit(lambda c, s, k, p=planner: fly_with_shadow(closed_loop.bind(p, c), s, k, steps))
        final, trace = fn(planner.consts, state, key)
        checks = plan_checks(trace, final.world, state.cfg, cfg)
        per = {}
        for f, sl, ep, _ in evaluate.by_forest(ev, final, speeds):
            tr = jax.tree.map(lambda a, sl=sl: a[:, sl], trace)
            ck = tuple(a[:, sl] for a in checks)
            recs = classify(tr, ck, evaluate._rows(final.world, sl), state.cfg)
            per[f.label] = {
                "by_speed": summarize(recs, speeds[sl], ep["success"], ck, np.asarray(tr["live"])),
                "collisions": recs,
            }
        results["planners"][name] = {"grid": per, "wall_s": time.perf_counter() - t0}
        for label, entry in per.items():
            for v, e in entry["by_speed"].items():
                print(f"{name} sparsity {label} speed {v}: " + describe(e), file=sys.stderr, flush=True)
    if cfg.out:
        common.write_json_atomic(cfg.out, results)
    return results


if __name__ == "__main__":
    from fpjax.base import cli

    cli.run_main(main, FailuresConfig, {"default": FailuresConfig()}, prog="train.failures")
