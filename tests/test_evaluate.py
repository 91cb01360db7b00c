"""train.evaluate: progress, result table, figure check, written flights; eval_report's intervals."""

import dataclasses
import io
import json
import os
import re
import time

import jax
import numpy as np
import pytest

from tests.test_flight_mcap import check_markers, check_stamps, read, xyz
from train import eval_report, evaluate
from train import flight_mcap as fm


def _pool(n, success, collision, timeout, out_of_bounds=0):
    rates = {"success": success, "collision": collision, "timeout": timeout, "out_of_bounds": out_of_bounds}
    out = {"episodes": n, "diverged_rate": 0.0, **{f"{k}_rate": v / n for k, v in rates.items()}}
    return out | {k: [1.0, 0.1] for k in ("time", "mean_speed", "peak_speed", "v_cmd_ratio", "norm_jerk")}


def _results():
    cell = {"pooled": _pool(40, 30, 8, 2), "by_speed": {"5": _pool(20, 20, 0, 0), "8": _pool(20, 10, 8, 2)}}
    return {
        "grid": {"ego": {"15": cell}},
        "indoor": {"ego": _pool(20, 0, 19, 0, 1)},
        "latency_ms": {"ego": 3.0},
    }


def test_wilson_interval_matches_the_closed_form_values():
    np.testing.assert_allclose(eval_report.wilson(8, 10), (0.4902, 0.9433), atol=1e-4)
    np.testing.assert_allclose(eval_report.wilson(0, 20), (0.0, 0.1611), atol=1e-4)  # never empty at 0 ...
    np.testing.assert_allclose(eval_report.wilson(20, 20), (0.8389, 1.0), atol=1e-4)  # ... nor at n
    lo, hi = eval_report.wilson(10, 20)
    assert lo == pytest.approx(1 - hi) and hi - lo < 0.45


def test_console_table_gives_counts_and_intervals_per_planner_and_cell():
    lines = eval_report.console_table(_results()).splitlines()
    rows = [re.split(r"\s{2,}", r) for r in lines[1:2] + lines[3:]]
    assert rows[0] == ["planner", "cell", "success", "rate [95 % CI]", "collision", "timeout", "other"]
    assert rows[1:] == [
        ["ego", "sparsity 15, 5 m/s", "20/20", "100% [84%, 100%]", "0", "0", "0"],
        ["ego", "sparsity 15, 8 m/s", "10/20", "50% [30%, 70%]", "8", "2", "0"],
        ["ego", "grid, all cells", "30/40", "75% [60%, 86%]", "8", "2", "0"],
        ["ego", "indoor", "0/20", "0% [0%, 16%]", "19", "0", "1"],  # left the world: "other"
    ]
    assert "| ego | 100% [84%, 100%] | 50% [30%, 70%] |" in eval_report.markdown(_results())


def test_flight_json_keys_cells_by_sparsity_and_speed_with_pooled_intervals():
    r = _results()
    thin = {"pooled": _pool(20, 5, 15, 0), "by_speed": {"5": _pool(20, 5, 15, 0)}}
    r["grid"]["flowpilot_bc"] = r["grid"]["flowpilot"] = r["grid"]["ego"]
    r["generalisation"] = {"ego": {"thin": thin}}
    r["config"] = {"trials": 20, "scene_set": "test", "seed": 3, "generalisation_forests": {"thin": {"x": 1}}}
    done = {"dagger1": {"wall_s": 30.0}, "phase2_agg1": {"wall_s": 50.0}, "phase2_bc": {"wall_s": 79.0},
            "phase2": {"wall_s": 100.0}}  # fmt: skip
    out = json.loads(json.dumps(eval_report.flight_json(r, (), done), allow_nan=False))  # valid JSON
    ego = out["test_grid"]["planners"]["ego"]
    assert ego["cells"] == {"15/5": 1.0, "15/8": 0.5} and ego["pooled_success"] == 0.75
    np.testing.assert_allclose(ego["pooled_ci95"], eval_report.wilson(30, 40))
    assert out["test_grid"]["trials_per_cell"] == 20 and "'test', seed 3" in out["test_grid"]["seeds"]
    assert out["generalization"]["planners"]["ego"]["cells"] == {"thin/5": 0.25}
    assert out["bc_vs_aggregation"]["rounds_wall_s"] == 80.0 and out["bc_vs_aggregation"]["bc_wall_s"] == 79.0
    assert out["recipe_minutes"] == pytest.approx(180.0 / 60)  # the ablation is not part of the recipe


def test_onboard_latency_scales_every_planner_by_flowpilots_factor_and_sensing_json_compares():
    cfg = evaluate.EvalConfig(onboard_ms=16.0)
    got, scale = evaluate.onboard_latency_ms(cfg, {"flowpilot": 2.0, "yopo": 0.5, "expert": 9.0})
    assert scale == 8.0 and got == {"flowpilot": 16.0, "yopo": 4.0}  # the privileged expert flies ideal only
    assert evaluate.onboard_latency_ms(cfg, {"ego": 3.0}) == ({"ego": 3.0}, 1.0)
    given = dataclasses.replace(cfg, latency_scale=5.0)
    assert evaluate.onboard_latency_ms(given, {"flowpilot": 2.0, "ego": 3.0}) == (
        {"flowpilot": 10.0, "ego": 15.0},
        5.0,
    )
    with pytest.raises(ValueError, match="EvalConfig.sensing"):
        evaluate.EvalConfig(sensing=("perfect",))
    r = _results()
    worse = {"pooled": _pool(40, 20, 18, 2), "by_speed": {"5": _pool(20, 15, 5, 0), "8": _pool(20, 5, 13, 2)}}
    r["realistic"] = {"grid": {"ego": {"15": worse}}, "latency_ms": {"ego": 4.0}, "latency_scale": 2.0}
    out = json.loads(json.dumps(eval_report.sensing_json(r)))
    assert out["ideal"]["planners"]["ego"]["pooled_success"] == 0.75
    assert out["realistic"]["planners"]["ego"]["pooled_success"] == 0.5
    assert out["degradation_points"] == {"ego": 25.0} and out["realistic"]["latency_ms"] == {"ego": 4.0}


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_progress_writes_plain_lines_off_a_terminal_and_a_live_line_on_one():
    log = io.StringIO()
    p = evaluate.Progress(log)
    p.status("tracing x")  # a live line only: nothing in a log
    with p.ticker(lambda: "still compiling", every_s=0.01):
        for _ in range(500):  # until the heartbeat thread has written once
            if log.getvalue():
                break
            time.sleep(0.01)
    p.line("compiled x in 1.0 s")
    lines = log.getvalue().splitlines()
    assert "\r" not in log.getvalue() and lines[-1] == "evaluate: compiled x in 1.0 s"
    assert lines[0] == "evaluate: still compiling"  # the heartbeat, as whole lines
    tty = _Tty()
    p = evaluate.Progress(tty)
    p.status("tracing x")
    p.line("compiled x")
    assert tty.getvalue() == "\r\x1b[Kevaluate: tracing x" + "\r\x1b[K" + "evaluate: compiled x\n"


def test_figures_are_turned_off_with_a_note_without_matplotlib(monkeypatch):
    log = io.StringIO()
    real = evaluate.importlib.util.find_spec
    monkeypatch.setattr(
        evaluate.importlib.util, "find_spec", lambda n: None if n == "matplotlib" else real(n)
    )
    cfg = evaluate.figures_available(evaluate.EvalConfig(), evaluate.Progress(log))
    assert not cfg.figures
    assert log.getvalue() == (
        "evaluate: figures skipped: matplotlib is not installed (pip install -e '.[plots]')\n"
    )
    assert not evaluate.figures_available(evaluate.EvalConfig(figures=False), evaluate.Progress(log)).figures
    with pytest.raises(ValueError, match="flights_mcap"):
        evaluate.EvalConfig(flights_mcap=-1)
    with pytest.raises(ValueError, match="sample_mode='warm'"):
        evaluate.EvalConfig(sample_mode="warm")


def test_plan_latencies_compile_side_by_side_and_time_each_planner():
    from envs import closed_loop
    from envs import expert as expertlib
    from envs.baselines import blind, yopo

    planners = {"yopo": yopo.planner(), "blind": blind.planner(),
                "expert": closed_loop.expert_planner(expertlib.ExpertConfig())}  # fmt: skip
    lines = io.StringIO()
    got = evaluate.plan_latencies_ms(planners, evaluate.envlib.EnvConfig(), 2, evaluate.Progress(lines))
    assert list(got) == list(planners) and all(0.0 < ms < 60e3 for ms in got.values())
    assert [ln.split(":")[1].strip() for ln in lines.getvalue().splitlines()] == list(planners)


def test_grid_labels_name_each_episode_of_the_batch():
    cfg = evaluate.EvalConfig(speeds=(3.0, 5.5), sparsities=(10.0, 15.0), trials=3, generalisation=())
    labels = evaluate.grid_labels(cfg)
    for j, (s, f) in enumerate(zip(cfg.sparsities, evaluate.forests(cfg), strict=True)):
        keys, speeds = evaluate.scenes_of(cfg, f)
        mine = labels[j * 6 : (j + 1) * 6]
        assert [float(m["speed_cmd"]) for _, _, m in mine] == np.asarray(speeds).tolist()
        assert {m["sparsity"] for _, _, m in mine} == {f"{s:g}"}
        kd = np.asarray(jax.random.key_data(keys))
        for (_, ta, _), a in zip(mine, kd, strict=True):  # same trial <=> same scene key
            assert all((ta == tb) == np.array_equal(a, b) for (_, tb, _), b in zip(mine, kd, strict=True))
    assert labels[7][0] == "s15_v5.5" and labels[7][1] == 0
    eps = evaluate.flight_episodes(dataclasses.replace(cfg, flights_mcap=5), "ego", labels)
    assert [stem for _, stem, _ in eps] == ["ego_s10_v3_00", "ego_s10_v5.5_00", "ego_s15_v3_00",
                                            "ego_s15_v5.5_00", "ego_s10_v3_01"]  # fmt: skip


@pytest.mark.slow  # compiles a closed loop, a batch-1 plan and the replay: ~1 min on 2 cores
def test_evaluate_reports_progress_skips_figures_and_writes_flights(tmp_path, monkeypatch, capsys):
    real = evaluate.importlib.util.find_spec
    monkeypatch.setattr(
        evaluate.importlib.util, "find_spec", lambda n: None if n == "matplotlib" else real(n)
    )
    flown = {}

    class Spy(evaluate.Flyer):
        def __call__(self, name, planner, state, record):
            flown[name] = out = super().__call__(name, planner, state, record)
            return out

    monkeypatch.setattr(evaluate, "Flyer", Spy)
    cfg = evaluate.EvalConfig(
        planners=("yopo",), speeds=(5.0,), sparsities=(15.0,), trials=2, max_time_s=0.5, indoor=False,
        latency_runs=1, flights_mcap=1, out_dir=str(tmp_path / "eval"), sensing=("ideal", "realistic"),
    )  # fmt: skip
    results = evaluate.main(cfg)
    # The same grid on realistic sensing, its plan late by its measured latency (no FlowPilot: unscaled).
    real = results["realistic"]
    assert set(real["grid"]) == {"yopo"} and real["latency_scale"] == 1.0
    assert real["latency_ms"]["yopo"] == results["latency_ms"]["yopo"]
    tick = 0.01
    assert real["applied_latency_s"]["yopo"] == pytest.approx(
        min(np.ceil(real["latency_ms"]["yopo"] / 1e3 / tick - 1e-9), 9) * tick
    )
    both = json.load(open(tmp_path / "eval" / "sim_to_real.json"))
    assert set(both["ideal"]["planners"]) == set(both["realistic"]["planners"]) == {"yopo"}
    # Per-episode outcomes of both profiles, paired: the points lost are those of the rates above.
    for section, profile in ((results, "ideal"), (real, "realistic")):
        ep = section["episodes"]["grid"]["15"]
        assert ep["speed_cmd"] == "5,5" and len(ep["success"]["yopo"]) == 2
        assert ep["success"]["yopo"].count("1") == round(
            both[profile]["planners"]["yopo"]["pooled_success"] * 2
        )
    lost = both["degradation_paired"]["yopo"]
    assert 100 * lost["difference"] == pytest.approx(both["degradation_points"]["yopo"])
    out, err = capsys.readouterr()
    # Progress: which closed loop compiles and how long it took, as plain lines (stderr is no terminal).
    assert "evaluate: compiling yopo grid (5 steps, recorded) (traced in" in err
    assert "evaluate: compiled yopo grid (5 steps, recorded) in " in err
    # The ideal loop compiles beside the latency's replan and before its timing; the realistic one
    # (late by that latency) after it.
    assert "evaluate: compiled yopo@realistic grid (5 steps) in " in err and "(0 of its batch left)" in err
    lines = err.splitlines()
    at = {k: next(i for i, ln in enumerate(lines) if k in ln)
          for k in ("compiled yopo grid", "yopo: planning latency", "compiling yopo@realistic")}  # fmt: skip
    assert at["compiled yopo grid"] < at["yopo: planning latency"] < at["compiling yopo@realistic"]
    assert "\r" not in err
    assert "figures skipped: matplotlib is not installed" in err.splitlines()[0]
    assert not [f for f in os.listdir(tmp_path / "eval") if f.endswith(".png")]
    # The result table on stdout.
    (row,) = [r for r in out.splitlines() if r.startswith("yopo") and "5 m/s" in r]
    k = round(results["grid"]["yopo"]["15"]["by_speed"]["5"]["success_rate"] * 2)
    assert f"{k}/2" in row and "%]" in row
    # One flight per planner: trial 0 of the only cell, the temp file renamed.
    assert results["flights"] == ["flights/yopo_s15_v5_00.mcap"]
    assert os.listdir(tmp_path / "eval" / "flights") == ["yopo_s15_v5_00.mcap"]
    saved = json.load(open(tmp_path / "eval" / "results.json"))
    assert saved["flights"] == results["flights"] and saved["config"]["figures"] is False
    topics, meta = read(str(tmp_path / "eval" / results["flights"][0]))
    check_stamps(topics)
    assert meta[fm.METADATA_NAME]["planner"] == "yopo" and meta[fm.METADATA_NAME]["cell"] == "s15_v5"
    # The path is the recorded flight of episode 0, the markers its world's trunks.
    final, trace = flown["yopo"]
    state, _ = evaluate.grid_states(cfg)
    tr = jax.device_get(trace)
    n = fm.steps_flown(tr["done"][:, 0])
    ((_, _, path),) = topics[fm.TOPIC_PATH]
    want = np.concatenate([np.asarray(state.world.start_x3[:1]), tr["pos"][:n, 0]])
    np.testing.assert_allclose([xyz(p.pose.position) for p in path.poses], want, rtol=1e-6)
    check_markers(topics[fm.TOPIC_OBSTACLES][0][2].markers, jax.tree.map(lambda a: a[0], state.world), 1.0)
    assert len(topics[fm.TOPIC_DEPTH]) == n + 1 and len(topics[fm.TOPIC_PLAN]) == n
    # The future-depth figure's replay of episode 0 (its recorded plans, no planner) flies that flight.
    states = eval_report.replay_first(state, tr["ctrl_ego"][:, 0], n)
    flew = np.stack([np.asarray(s.data.qpos[0, :3]) for s in states[1:]])
    np.testing.assert_allclose(flew, tr["pos"][: n - 1, 0], atol=1e-4)
    assert np.linalg.norm(flew[-1] - flew[0]) > 0.1  # and it moved


def test_the_rich_grid_flies_rich_forests_on_trials_of_its_own():
    plain = evaluate.EvalConfig(sparsities=(10.0, 15.0), trials=2, generalisation=("thin",))
    rich = dataclasses.replace(plain, scene="rich")
    fp, fr = evaluate.forests(plain), evaluate.forests(rich)
    assert not any(f.world.rich for f in fp) and all(f.world.rich for f in fr)
    assert [f.world.sparsity for f in fr] == [f.world.sparsity for f in fp]  # the same grid cells
    assert fr[-1].world.radius_max == fp[-1].world.radius_max == 0.10  # generalisation kept
    assert {f.world.n_caps for f in fr} == {fr[0].world.n_caps}  # one shape: one compiled loop
    for a, b in zip(fp, fr, strict=True):
        ka, kb = (
            np.asarray(jax.random.key_data(evaluate.scenes_of(c, f)[0])) for c, f in ((plain, a), (rich, b))
        )
        assert not np.array_equal(ka, kb)
    with pytest.raises(ValueError, match="EvalConfig.scene='jungle'"):
        evaluate.EvalConfig(scene="jungle")
