"""train.compare: two evaluation runs' planners paired episode by episode, and runs of other grids refused."""

import json

import pytest

from fpjax.base import cli
from train import compare


def _results(grid: dict, real: dict | None = None, **config):
    cfg = {"scene_set": "test", "seed": 0, "trials": 2, "speeds": [5.0, 8.0], "sparsities": [15.0],
           "generalisation": [], "scene": "plain", "max_time_s": 30.0} | config  # fmt: skip
    out = {"config": cfg, "episodes": {"grid": {"15": {"speed_cmd": "5,8,5,8", "success": grid}}}}
    if real is not None:
        out["realistic"] = {"episodes": {"grid": {"15": {"speed_cmd": "5,8,5,8", "success": real}}}}
    return out


def _write(tmp_path, name, results):
    path = tmp_path / name
    path.write_text(json.dumps(results))
    return str(path)


def test_two_runs_pair_episode_by_episode_per_cell(tmp_path, capsys):
    a = _write(tmp_path, "a.json", _results({"flowpilot": "1111", "ego": "1111"}, {"flowpilot": "1101"}))
    b = _write(tmp_path, "b.json", _results({"flowpilot": "1010"}, {"flowpilot": "1000"}))
    out = compare.main(compare.CompareConfig(a=a, b=b, out=str(tmp_path / "c.json")))
    grid = out["comparison"]["grid"]
    assert grid["pooled"]["only_x"] == 2 and grid["pooled"]["only_y"] == 0
    assert grid["cells"]["15/8"]["difference"] == 1.0 and grid["cells"]["15/5"]["difference"] == 0.0
    assert out["comparison"]["realistic"]["pooled"]["difference"] == 0.5
    assert json.load(open(tmp_path / "c.json"))["comparison"]["grid"]["pooled"]["episodes"] == 4
    printed = capsys.readouterr().out
    assert printed.startswith("grid: flowpilot (a) - flowpilot (b): +50.0 points [")
    # Another planner of run b, through the command line.
    argv = [f"--a={b}", f"--b={a}", "--planner_b=ego"]
    got = cli.run_main(compare.main, compare.CompareConfig, {"default": compare.CompareConfig()}, "cmp", argv)
    assert "flowpilot (a) - ego (b): -50.0 points" in capsys.readouterr().out
    assert list(got["comparison"]) == [
        "grid"
    ]  # ego flew no realistic grid in run a: that section is left out


def test_runs_of_other_grids_or_without_the_planner_are_refused(tmp_path):
    a = _write(tmp_path, "a.json", _results({"flowpilot": "1111"}))
    other = _write(tmp_path, "o.json", _results({"flowpilot": "1111"}, seed=3))
    with pytest.raises(cli.ConfigError, match="config.seed is 0 and 3"):
        compare.main(compare.CompareConfig(a=a, b=other))
    yopo = _write(tmp_path, "y.json", _results({"yopo": "1111"}))
    with pytest.raises(
        cli.ConfigError, match=r"y.json: planner 'flowpilot' did not fly the grid \(flown: yopo\)"
    ):
        compare.main(compare.CompareConfig(a=a, b=yopo))
    old = _write(tmp_path, "old.json", {"config": {}, "grid": {}})
    with pytest.raises(cli.ConfigError, match="no per-episode outcomes"):
        compare.main(compare.CompareConfig(a=a, b=old))
    with pytest.raises(cli.ConfigError, match="no such file"):
        compare.main(compare.CompareConfig(a=a, b=str(tmp_path / "missing.json")))
