"""Tables and figures of train.evaluate: Markdown like the paper's Table I, a plain-text table of success
rates with 95 % Wilson intervals for the terminal, paired comparisons of planners on the same episodes
(train.stats), Fig. 4, 5 and 6 as PNG."""

from __future__ import annotations

import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np

from envs import closed_loop, forest
from envs import env as envlib
from train import stats, targets
from train.stats import wilson

_ROWS = [
    ("success_rate", "Success rate", "{:.0%}"),
    ("collision_rate", "Collision rate", "{:.0%}"),
    ("ground_hit_rate", "  of which the ground", "{:.0%}"),
    ("timeout_rate", "Timeout rate", "{:.0%}"),
    ("out_of_bounds_rate", "Left the world", "{:.0%}"),
    ("diverged_rate", "Non-finite state", "{:.0%}"),
    ("time", "Task time (s)", "{:.2f} ± {:.2f}"),
    ("mean_speed", "Mean speed (m/s)", "{:.2f} ± {:.2f}"),
    ("peak_speed", "Peak speed (m/s)", "{:.2f} ± {:.2f}"),
    ("v_cmd_ratio", "v_cmd ratio", "{:.3f} ± {:.3f}"),
    ("norm_jerk", "Normalized jerk", "{:.3g} ± {:.3g}"),
]


_OUTCOMES = ("success", "collision", "timeout", "out_of_bounds", "diverged", "ground_hit")


def counts(pooled: dict) -> dict:
    """Episodes of each outcome of one `closed_loop.pool` result, from its rates."""
    n = pooled["episodes"]
    # Results written before ground hits were recorded have no such rate: their count reads as absent.
    return {"episodes": n, **{k: round(pooled[f"{k}_rate"] * n) for k in _OUTCOMES if f"{k}_rate" in pooled}}


def _sum_counts(cells) -> dict:
    out: dict = {}
    for c in cells:
        for k, v in counts(c).items():
            out[k] = out.get(k, 0) + v
    return out or {"episodes": 0, **dict.fromkeys(_OUTCOMES, 0)}


def _ci(c: dict) -> str:
    lo, hi = wilson(c["success"], c["episodes"])
    return f"[{lo:.0%}, {hi:.0%}]"


def _rate_ci(c: dict) -> str:
    return f"{c['success'] / c['episodes']:.0%} {_ci(c)}"


def _console_rows(results: dict) -> list[list[str]]:
    """planner, cell, success k/n, rate [95 % CI], collisions, timeouts, other failures."""
    rows = []

    def add(name, cell, c):
        other = c["out_of_bounds"] + c["diverged"]
        rows.append([name, cell, f"{c['success']}/{c['episodes']}", _rate_ci(c), str(c["collision"]),
                     str(c["timeout"]), str(other)])  # fmt: skip

    for name, by_sparsity in results["grid"].items():
        for s, cell in by_sparsity.items():
            for v, r in cell["by_speed"].items():
                add(name, f"sparsity {s}, {v} m/s", counts(r))
        add(name, "grid, all cells", _sum_counts(c["pooled"] for c in by_sparsity.values()))
    for name, by_forest in results.get("generalisation", {}).items():
        for f, cell in by_forest.items():
            add(name, f"{f} forest, all speeds", counts(cell["pooled"]))
        add(name, "generalisation, all", _sum_counts(c["pooled"] for c in by_forest.values()))
    for name, r in results.get("indoor", {}).items():
        add(name, "indoor", counts(r))
    return rows


def console_table(results: dict) -> str:
    """Success per planner and cell with 95 % Wilson intervals, and the failures by kind, as aligned text."""
    header = ["planner", "cell", "success", "rate [95 % CI]", "collision", "timeout", "other"]
    rows = _console_rows(results)
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]

    def fmt(r):
        left = [c.ljust(w) for c, w in zip(r[:2], widths[:2], strict=True)]
        return "  ".join(left + [c.rjust(w) for c, w in zip(r[2:], widths[2:], strict=True)]).rstrip()

    lines = ["Success rate with 95 % Wilson intervals; failures by kind (other: left the world or diverged)",
             fmt(header), fmt(["-" * w for w in widths]), *map(fmt, rows)]  # fmt: skip
    episodes = results.get("episodes", {})
    pairs = [(f"{g}: ", key.split(" vs "), r["pooled"]) for g in ("grid", "generalisation")
             for key, r in paired(episodes, g).items()]  # fmt: skip
    real = degradation_paired(episodes, results.get("realistic", {}).get("episodes", {}))
    pairs += [("realistic sensing: ", (f"{n} ideal", "realistic"), r) for n, r in real.items()]
    if pairs:
        lines += [
            "",
            "Paired on the same episodes: success difference [95 % Newcombe interval], McNemar's exact p",
        ]
    lines += [where + stats.describe(x, y, r) for where, (x, y), r in pairs]
    return "\n".join(lines) + "\n"


def _cell_rates(by_forest: dict) -> dict:
    """{"<sparsity or forest>/<speed>": success fraction} of one planner's section."""
    return {
        f"{f}/{v}": r["success_rate"] for f, cell in by_forest.items() for v, r in cell["by_speed"].items()
    }


def _planner_entry(by_forest: dict) -> dict:
    c = _sum_counts(cell["pooled"] for cell in by_forest.values())
    lo, hi = wilson(c["success"], c["episodes"])
    return {"pooled_success": c["success"] / max(c["episodes"], 1), "pooled_ci95": [lo, hi],
            "episodes": c["episodes"], "collisions": c["collision"], "ground_hits": c.get("ground_hit"),
            "cells": _cell_rates(by_forest)}  # fmt: skip


REFERENCE = "flowpilot"  # the planner every other is compared with, where the run flew it


def outcomes_of(section: dict, name: str) -> np.ndarray:
    """One planner's per-episode success over an "episodes" group's forests, in their order."""
    return np.concatenate([stats.decode(e["success"][name]) for e in section.values()])


def cells_of(section: dict) -> list[str]:
    """Each episode's cell, "<forest>/<speed>", in `outcomes_of`'s order."""
    return [f"{label}/{v}" for label, e in section.items() for v in e["speed_cmd"].split(",")]


def paired(episodes: dict, group: str = "grid", reference: str = REFERENCE) -> dict:
    """{"<reference> vs <other>": stats.compare_cells} for every other planner of an "episodes"
    section's group (train.evaluate.record_outcomes), cells keyed "<forest>/<speed>"; {} without the
    reference planner or the per-episode outcomes (results older than them)."""
    section = episodes.get(group, {})
    if not section or any(reference not in e["success"] for e in section.values()):
        return {}
    cells = cells_of(section)
    others = [n for n in next(iter(section.values()))["success"] if n != reference]
    x = outcomes_of(section, reference)
    return {f"{reference} vs {o}": stats.compare_cells(x, outcomes_of(section, o), cells) for o in others}


def degradation_paired(ideal: dict, realistic: dict, group: str = "grid") -> dict:
    """Each onboard planner on ideal against realistic sensing, same episodes: the difference is the
    points realistic sensing costs it, with its paired interval."""
    a, b = ideal.get(group, {}), realistic.get(group, {})
    if not a or not b or a.keys() != b.keys():
        return {}
    names = [n for n in next(iter(b.values()))["success"] if all(n in e["success"] for e in a.values())]
    return {n: stats.compare(outcomes_of(a, n), outcomes_of(b, n)) for n in names}


def flight_json(results: dict, stages=(), done=None) -> dict:
    """The flight-quality summary (results/flight.json's layout) of one train.evaluate result, with
    the training runs' validation figures and wall times when a train.pipeline run gives them."""
    cfg = results.get("config", {})
    seeds = f"scene set {cfg.get('scene_set', 'test')!r}, seed {cfg.get('seed', 0)} (envs.scenes)"
    grid = {n: _planner_entry(by) for n, by in results["grid"].items()}
    for n in results["grid"]:
        pooled = _pooled_over_sparsity(results, n)
        means = {k: pooled[k][0] for k in ("mean_speed", "v_cmd_ratio", "norm_jerk")}
        grid[n].update({k: v if math.isfinite(v) else None for k, v in means.items()})  # JSON has no NaN
    episodes = results.get("episodes", {})
    out = {
        "device": results.get("device"),
        "test_grid": {"trials_per_cell": cfg.get("trials"), "seeds": seeds, "planners": grid,
                      "paired": paired(episodes)},
        "generalization": {"forests": cfg.get("generalisation_forests", {}),
                           "planners": {n: _planner_entry(by)
                                        for n, by in results.get("generalisation", {}).items()},
                           "paired": paired(episodes, "generalisation")},
        "evaluate_wall_s": results.get("wall_s"),
    }  # fmt: skip
    done = done or {}
    runs = {
        st.name: st.cfg.run_dir
        for st in stages
        if st.name.startswith("phase2") and hasattr(st.cfg, "run_dir")
    }
    val = {}
    for name, run_dir in runs.items():
        path = os.path.join(run_dir, "summary.json")
        if os.path.isfile(path):
            with open(path) as f:
                summary = json.load(f)
            val[name] = {
                k: v for k, v in summary.items() if k.startswith(("val_", "plan_error", "train_", "steps"))
            }
    out["validation"] = val
    if "flowpilot_bc" in grid:
        rounds = [n for n in done if n.startswith(("dagger", "phase2_agg"))]
        out["bc_vs_aggregation"] = {
            "aggregation": grid["flowpilot"]["pooled_success"],
            "aggregation_ci95": grid["flowpilot"]["pooled_ci95"],
            "bc": grid["flowpilot_bc"]["pooled_success"], "bc_ci95": grid["flowpilot_bc"]["pooled_ci95"],
            "rounds_wall_s": sum(done[n]["wall_s"] for n in rounds),
            "bc_wall_s": done.get("phase2_bc", {}).get("wall_s"),
            "paired": out["test_grid"]["paired"].get("flowpilot vs flowpilot_bc", {}).get("pooled"),
        }  # fmt: skip
    if done:
        out["stages_wall_s"] = {n: d["wall_s"] for n, d in done.items()}
        outside = ("phase2_bc", "action_only", "evaluate_rich", "envs.bench", "train.bench", "export.bench")
        out["recipe_minutes"] = sum(d["wall_s"] for n, d in done.items() if n not in outside) / 60
    out["targets"] = targets.check(out)
    return out


def sensing_json(results: dict) -> dict:
    """The grid under both sensing profiles (results/sim_to_real.json's `ideal` and `realistic`):
    per planner pooled success with its 95 % interval and cells, and the points each onboard planner
    loses on realistic sensing."""
    real = results.get("realistic", {})
    how = ("latency_ms", "applied_latency_s", "latency_scale", "sensing")
    out = {
        "ideal": {"planners": {n: _planner_entry(by) for n, by in results["grid"].items()}},
        "realistic": {"planners": {n: _planner_entry(by) for n, by in real.get("grid", {}).items()},
                      **{k: real.get(k) for k in how}},
    }  # fmt: skip
    ideal, realistic = out["ideal"]["planners"], out["realistic"]["planners"]
    out["degradation_points"] = {
        n: round(100 * (ideal[n]["pooled_success"] - r["pooled_success"]), 2) for n, r in realistic.items()
    }
    out["degradation_paired"] = degradation_paired(results.get("episodes", {}), real.get("episodes", {}))
    out["ideal"]["paired"] = paired(results.get("episodes", {}))
    out["realistic"]["paired"] = paired(real.get("episodes", {}))
    out["targets"] = targets.check_sensing(out)
    return out


def _fmt(fmt: str, value) -> str:
    return fmt.format(*value) if isinstance(value, list) else fmt.format(value)


def _pooled_over_sparsity(results: dict, name: str) -> dict:
    """Episode-weighted pooling of the per-sparsity pooled metrics (means only for the ± rows)."""
    cells = list(results["grid"][name].values())
    n = np.array([c["pooled"]["episodes"] for c in cells], float)
    out = {}
    for key, _, _ in _ROWS:
        if not all(key in c["pooled"] for c in cells):
            continue  # a metric these results predate
        vals = [c["pooled"][key] for c in cells]
        if isinstance(vals[0], list):
            means = np.array([v[0] for v in vals])
            stds = np.array([v[1] for v in vals])
            ok = np.isfinite(means)
            out[key] = [float(np.average(means[ok], weights=n[ok])) if ok.any() else float("nan"),
                        float(np.average(stds[ok], weights=n[ok])) if ok.any() else float("nan")]  # fmt: skip
        else:
            out[key] = float(np.average(vals, weights=n))
    return out


def markdown(results: dict) -> str:
    names = list(results["grid"])
    lines = ["## Closed-loop results (all speeds and sparsities pooled)", ""]
    lines.append("| Metric | " + " | ".join(names) + " |")
    lines.append("|---|" + "---|" * len(names))
    pooled = {n: _pooled_over_sparsity(results, n) for n in names}
    grid_counts = {n: _sum_counts(c["pooled"] for c in results["grid"][n].values()) for n in names}
    for key, label, fmt in _ROWS:
        if not all(key in pooled[n] for n in names):
            continue
        lines.append(f"| {label} | " + " | ".join(_fmt(fmt, pooled[n][key]) for n in names) + " |")
        if key == "success_rate":
            cis = " | ".join(_ci(grid_counts[n]) for n in names)
            lines.append(f"| Success, 95 % Wilson interval | {cis} |")
    lat = results.get("latency_ms", {})
    lines.append(
        "| Planning latency (ms) | " + " | ".join(f"{lat.get(n, float('nan')):.2f}" for n in names) + " |"
    )
    lines += ["", "## Success rate by sparsity and commanded speed [95 % Wilson interval]", ""]
    sparsities = list(next(iter(results["grid"].values())))
    for s in sparsities:
        speeds = list(results["grid"][names[0]][s]["by_speed"])
        lines.append(f"Sparsity {s}:")
        lines.append("")
        lines.append("| Planner | " + " | ".join(f"{v} m/s" for v in speeds) + " |")
        lines.append("|---|" + "---|" * len(speeds))
        for n in names:
            row = results["grid"][n][s]["by_speed"]
            lines.append(f"| {n} | " + " | ".join(_rate_ci(counts(row[v])) for v in speeds) + " |")
        lines.append("")
    gen = results.get("generalisation", {})
    if gen:
        forests = list(next(iter(gen.values())))
        shown = results.get("config", {}).get("generalisation_forests", {})
        title = "## Generalisation forests (unlike any training world), all speeds [95 % Wilson interval]"
        lines += [title, ""]
        lines += [f"- {f}: {shown[f]}" for f in forests if f in shown] + ([""] if shown else [])
        lines.append("| Planner | " + " | ".join(forests) + " | all |")
        lines.append("|---|" + "---|" * (len(forests) + 1))
        for n, by_forest in gen.items():
            cells = [_rate_ci(counts(by_forest[f]["pooled"])) for f in forests]
            total = _rate_ci(_sum_counts(c["pooled"] for c in by_forest.values()))
            lines.append(f"| {n} | " + " | ".join(cells) + f" | {total} |")
        lines.append("")
    if "indoor" in results:
        lines += ["## Zero-shot man-made layout (boxes and walls)", ""]
        lines.append("| Planner | Success | Collision | Mean speed (m/s) |")
        lines.append("|---|---|---|---|")
        guided = results.get("config", {}).get("indoor_guided_expert", False)
        for n, r in results["indoor"].items():
            label = f"{n} (guided: envs.guide)" if n == "expert" and guided else n
            rates = f"{r['success_rate']:.0%} | {r['collision_rate']:.0%}"
            lines.append(f"| {label} | {rates} | {r['mean_speed'][0]:.2f} |")
    lines.append("")
    lines.append(f"Device: {results.get('device')}, wall time {results.get('wall_s', float('nan')):.1f} s.")
    return "\n".join(lines) + "\n"


def figures(results: dict, traces: dict, planners: dict, cfg, state0=None) -> None:
    """success_vs_speed.png, flight.png (the first trace) and future_depth.png; `state0`: the grid's
    reset states, whose first episode the future-depth strip replays from the first trace when given."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results["grid"])
    sparsities = list(results["grid"][names[0]])
    fig, axes = plt.subplots(1, len(sparsities), figsize=(5 * len(sparsities), 3.6), squeeze=False)
    for ax, s in zip(axes[0], sparsities, strict=True):
        for n in names:
            row = results["grid"][n][s]["by_speed"]
            ax.plot([float(v) for v in row], [row[v]["success_rate"] for v in row], marker="o", label=n)
        ax.set(
            title=f"Sparsity {s}", xlabel="commanded speed (m/s)", ylabel="success rate", ylim=(-0.05, 1.05)
        )
        ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(cfg.out_dir, "success_vs_speed.png"), dpi=120)
    plt.close(fig)

    if traces:
        (name, s), (world, trace, ep) = next(iter(traces.items()))
        ok = np.nonzero(ep["success"])[0]
        b = int(ok[0]) if ok.size else 0
        done = np.asarray(trace["done"][:, b])
        end = int(np.argmax(done)) + 1 if done.any() else done.size
        pos, vel = np.asarray(trace["pos"][:end, b]), np.asarray(trace["vel"][:end, b])
        fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(9, 6), gridspec_kw={"height_ratios": [2, 1]})
        trees = world.trees_Nx3[b][world.tree_valid_N[b]]
        for x, y, r in trees:
            ax0.add_patch(plt.Circle((x, y), r, color="0.4"))
        keep = world.cap_valid_K[b]  # a rich forest's capsules, seen from above
        for a, e, r in zip(
            world.cap_a_Kx3[b][keep], world.cap_b_Kx3[b][keep], world.cap_r_K[b][keep], strict=True
        ):
            if r > 2.0:  # a mound: its cap's outline on the ground
                ax0.add_patch(plt.Circle(a[:2], np.sqrt(max(r * r - a[2] ** 2, 0.0)), color="0.85", zorder=0))
            elif np.allclose(a, e):
                ax0.add_patch(plt.Circle(a[:2], r, color="0.55"))
            else:
                ax0.plot([a[0], e[0]], [a[1], e[1]], color="0.4", lw=max(0.5, 40 * r), solid_capstyle="round")
        ax0.plot(pos[:, 0], pos[:, 1], "r-", lw=2, label=f"{name} (sparsity {s})")
        ax0.plot(*world.start_x3[b][:2], "go")
        ax0.plot(*world.goal_x3[b][:2], "b*", ms=12)
        ax0.set(aspect="equal", xlabel="x (m)", ylabel="y (m)")
        ax0.legend(loc="upper left", fontsize=8)
        t = np.arange(end) * 0.1
        ax1.plot(t, np.linalg.norm(vel, axis=-1))
        ax1.axhline(ep["speed_cmd"][b], ls="--", c="k", lw=0.8, label="commanded")
        ax1.set(xlabel="time (s)", ylabel="speed (m/s)")
        ax1.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(os.path.join(cfg.out_dir, "flight.png"), dpi=120)
        plt.close(fig)

    if (
        "flowpilot" in planners
        and planners["flowpilot"][1] is not None
        and planners["flowpilot"][1].cfg.video
    ):
        flown = None
        if state0 is not None and traces and next(iter(traces))[0] == "flowpilot":
            flown = next(iter(traces.values()))[1]["ctrl_ego"][:, 0]  # the batch's first episode
        future_depth_strip(planners["flowpilot"][1], cfg, plt, state0=state0, ctrl_Sx8x3=flown)


def replay_first(state0_B: envlib.State, ctrl_Sx8x3, n: int) -> list:
    """The batch's first episode flown again with the plans it flew (ego frame, a trace's ctrl_ego)
    -> its states at replans 0..n-1, each a batch of one."""
    state = jax.tree.map(lambda a: a[:1], state0_B)
    out = []
    for i in range(n):
        out.append(state)
        state = envlib.step_batch(state, jnp.asarray(ctrl_Sx8x3[i])[None])
    return out


def future_depth_strip(policy, cfg, plt, at_step: int = 6, state0=None, ctrl_Sx8x3=None) -> None:
    """Fig. 6: predicted (VAE-decoded) against observed future depth along one closed-loop flight.
    Given the grid's reset states and the plans FlowPilot flew in its first episode, that flight is
    replayed (no planner in the program: one compile less); else a fresh episode flies."""
    n = at_step + 17
    if ctrl_Sx8x3 is not None:
        states = replay_first(state0, ctrl_Sx8x3, n)
    else:
        ecfg = envlib.EnvConfig(world=forest.WorldConfig(sparsity=cfg.sparsities[0]))
        state = closed_loop.reset_episodes(jax.random.key(cfg.seed)[None], jnp.array([cfg.speeds[0]]), ecfg)
        planner = policy.planner()
        plan_step = jax.jit(
            lambda c, s, k: envlib.step_batch(s, closed_loop.bind(planner, c).plan((), s, k)[1])
        )
        states = []
        for i in range(n):
            states.append(state)
            state = plan_step(planner.consts, state, jax.random.key(100 + i))
    o = states[at_step].obs
    out = policy.plan(jax.random.key(3), o.depth_HxW, o.state_goal_25, o.speed_cmd, o.prev_ctrl_8x3,
                      o.prev_valid)  # fmt: skip
    pred = np.asarray(policy.decode_future(policy.cond_latent(o.depth_HxW), out["future_latent"])[0])
    frames = [np.asarray(s.obs.depth_HxW[0]) for s in states]
    real = np.stack(frames[at_step : at_step + 17 : 2])
    fig, axes = plt.subplots(2, 9, figsize=(18, 3.2))
    for k in range(9):
        for row, img, label in ((0, real[k], "observed"), (1, pred[k], "predicted")):
            axes[row][k].imshow(img, vmin=0, vmax=6, cmap="turbo")
            axes[row][k].set_xticks([])
            axes[row][k].set_yticks([])
            if k == 0:
                axes[row][k].set_ylabel(label)
        axes[0][k].set_title(f"t + {0.2 * k:.1f} s", fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(cfg.out_dir, "future_depth.png"), dpi=110)
    plt.close(fig)
