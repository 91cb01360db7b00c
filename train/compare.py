"""`python -m train.compare`: two train.evaluate runs' planners paired on the same episodes.

The test grid is fixed by its config (scene set, seed, trials, speeds, sparsities, scene kind), so
two evaluations with the same grid fly the same episodes whatever model they load: a checkpoint
against an earlier one, a 25-minute recipe against a 60-minute one, behaviour cloning against
aggregation trained in separate runs. This pairs planner `planner_a` of run `a` with `planner_b` of
run `b` episode by episode (train.stats: success difference a - b with Newcombe's paired 95 %
interval, McNemar's exact p), pooled and per cell, on the grid and the generalisation forests and on
realistic sensing where both planners flew them. Runs whose grids differ are refused, naming
the field.

    python -m train.compare --a=runs/gpu/eval/results.json --b=runs/gpu60/eval/results.json
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys

from fpjax.base import cli
from train import common, eval_report, stats

# EvalConfig fields that fix the grid's episodes and how an episode can end: equal in both runs.
EPISODE_FIELDS = (
    "scene_set",
    "seed",
    "trials",
    "speeds",
    "sparsities",
    "generalisation",
    "scene",
    "max_time_s",
)


@dataclasses.dataclass(frozen=True)
class CompareConfig:
    a: str = ""  # results.json of one train.evaluate run
    b: str = ""  # results.json of the other (the same grid)
    planner_a: str = "flowpilot"  # the planner of run a compared ...
    planner_b: str = ""  # ... with this planner of run b; empty: the same name
    out: str = ""  # also write the comparison here as JSON; empty: print only


def load(path: str) -> dict:
    if not os.path.isfile(path):
        raise cli.ConfigError(f"{path}: no such file (give a train.evaluate results.json)")
    with open(path) as f:
        results = json.load(f)
    if "episodes" not in results:
        raise cli.ConfigError(f"{path}: holds no per-episode outcomes ('episodes'): rerun train.evaluate")
    return results


def check_same_grid(a: dict, b: dict, path_a: str, path_b: str) -> None:
    ca, cb = a.get("config", {}), b.get("config", {})
    for k in EPISODE_FIELDS:
        if ca.get(k) != cb.get(k):
            raise cli.ConfigError(
                f"{path_a} and {path_b} flew different grids: config.{k} is {ca.get(k)!r} and {cb.get(k)!r}"
            )


def _flew(section: dict, planner: str) -> bool:
    return all(planner in e["success"] for e in section.values())


def _not_flown(section: dict, group: str, planner: str, path: str) -> cli.ConfigError:
    flown = sorted({n for e in section.values() for n in e["success"]})
    return cli.ConfigError(f"{path}: planner {planner!r} did not fly the {group} (flown: {', '.join(flown)})")


def pair(a: dict, b: dict, planner_a: str, planner_b: str, path_a: str = "a", path_b: str = "b") -> dict:
    """{"<group>": stats.compare_cells of a's planner_a against b's planner_b} for the grid, the
    generalisation forests and realistic sensing's grid, where both runs have them."""
    check_same_grid(a, b, path_a, path_b)
    out = {}
    sources = {"grid": (a["episodes"], b["episodes"], "grid"),
               "generalisation": (a["episodes"], b["episodes"], "generalisation"),
               "realistic": (a.get("realistic", {}).get("episodes", {}),
                             b.get("realistic", {}).get("episodes", {}), "grid")}  # fmt: skip
    for name, (ea, eb, group) in sources.items():
        if not ea.get(group) or not eb.get(group):
            continue
        sa, sb = ea[group], eb[group]
        missing = [(sec, pl, path) for sec, pl, path in ((sa, planner_a, path_a), (sb, planner_b, path_b))
                   if not _flew(sec, pl)]  # fmt: skip
        if missing and name == "grid":  # the test grid is required; the other sections where both flew
            sec, pl, path = missing[0]
            raise _not_flown(sec, group, pl, path)
        if missing:
            continue
        if {k: e["speed_cmd"] for k, e in sa.items()} != {k: e["speed_cmd"] for k, e in sb.items()}:
            raise cli.ConfigError(f"{path_a} and {path_b}: the {name} episodes differ (forests or speeds)")
        x, y = eval_report.outcomes_of(sa, planner_a), eval_report.outcomes_of(sb, planner_b)
        out[name] = stats.compare_cells(x, y, eval_report.cells_of(sa))
    if "grid" not in out:
        raise cli.ConfigError(f"{path_a} and {path_b}: no grid flown by both")
    return out


def main(cfg: CompareConfig) -> dict:
    if not cfg.a or not cfg.b:
        raise cli.ConfigError("train.compare needs --a and --b, two train.evaluate results.json files")
    planner_b = cfg.planner_b or cfg.planner_a
    a, b = load(cfg.a), load(cfg.b)
    out = {"a": cfg.a, "b": cfg.b, "planner_a": cfg.planner_a, "planner_b": planner_b,
           "comparison": pair(a, b, cfg.planner_a, planner_b, cfg.a, cfg.b)}  # fmt: skip
    x, y = f"{cfg.planner_a} (a)", f"{planner_b} (b)"
    for group, r in out["comparison"].items():
        print(f"{group}: " + stats.describe(x, y, r["pooled"]))
        for cell, c in r["cells"].items():
            lo, hi = c["difference_ci95"]
            print(f"  {cell}: {100 * c['difference']:+.1f} points [{100 * lo:+.1f}, {100 * hi:+.1f}], "
                  f"{c['only_x']} vs {c['only_y']} discordant")  # fmt: skip
    if cfg.out:
        common.write_json_atomic(cfg.out, out)
        print(f"wrote {cfg.out}", file=sys.stderr)
    return out


if __name__ == "__main__":
    cli.run_main(main, CompareConfig, {"default": CompareConfig()}, prog="train.compare")
