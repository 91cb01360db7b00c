"""The flight-quality targets (issue 20) checked against a flight.json (eval_report.flight_json), and
the onboard-sensing ones (issue 22) against a sim_to_real.json (eval_report.sensing_json).

Each target is one row: its value, the threshold, whether it is met and, where it is missed, by how
much (`short_by`, in the value's unit, always >= 0). A planner the run did not fly leaves its rows
unchecked (`met` None, with why). Rates are fractions; the paired verdicts (train.stats) are given
beside the point estimates where they exist, since "at or above" on 50 trials a cell is a point
estimate, not a separation.
"""

from __future__ import annotations

import math

POOLED_SUCCESS = 0.97
CELL_SUCCESS = 0.90
CELLS_AT_OR_ABOVE = 10 / 12  # of the grid's cells, FlowPilot at or above both classical baselines
SPEED_MARGIN = 0.10  # mean speed and v_cmd ratio at or above the expert's minus 10 %
RECIPE_MINUTES = 25.0
BASELINES = ("yopo", "ego")
_REVERSED = {"higher": "lower", "lower": "higher"}  # a paired verdict read from the other side
SENSING_LOSS = 0.05  # FlowPilot loses at most 5 points of pooled success on realistic sensing
SENSING_LEAD = 0.10  # and leads both classical baselines there by at least 10 points


def _row(name: str, value, threshold, at_least: bool = True, strictly: bool = False, **extra) -> dict:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return {"target": name, "value": None, "threshold": threshold, "met": None, **extra}
    if strictly:
        met = value > threshold if at_least else value < threshold
    else:
        met = value >= threshold if at_least else value <= threshold
    short = 0.0 if met else abs(threshold - value)
    return {
        "target": name,
        "value": value,
        "threshold": threshold,
        "met": bool(met),
        "short_by": short,
        **extra,
    }


def _missing(name: str, why: str) -> dict:
    return {"target": name, "value": None, "threshold": None, "met": None, "why": why}


def _verdict(paired: dict, pair: str):
    """The pooled paired verdict of `pair` ("flowpilot vs <name>"), or None where it was not paired."""
    return paired.get(pair, {}).get("pooled", {}).get("verdict")


def _lead_rows(template: str, planners: dict, paired: dict, threshold: float, grid: str) -> list[dict]:
    """FlowPilot's pooled success minus each classical baseline's, against `threshold`."""
    rows = []
    for b in BASELINES:
        name = template.format(b)
        if b not in planners:
            rows.append(_missing(name, f"the {grid} did not fly {b}"))
            continue
        verdict = _verdict(paired, f"flowpilot vs {b}")
        lead = planners["flowpilot"]["pooled_success"] - planners[b]["pooled_success"]
        rows.append(_row(name, lead, threshold, paired=verdict))
    return rows


def check(flight: dict) -> list[dict]:
    """Rows of every flight-quality target that `flight` (flight.json's layout) can answer."""
    planners = flight.get("test_grid", {}).get("planners", {})
    paired = flight.get("test_grid", {}).get("paired", {})
    fp = planners.get("flowpilot")
    if fp is None:
        return [_missing("FlowPilot targets", "the grid did not fly flowpilot")]
    rows = [
        _row("FlowPilot pooled success", fp["pooled_success"], POOLED_SUCCESS, ci95=fp.get("pooled_ci95")),
        _row(
            "FlowPilot's worst cell",
            min(fp["cells"].values()),
            CELL_SUCCESS,
            cell=min(fp["cells"], key=fp["cells"].get),
        ),  # fmt: skip
    ]
    rows += _lead_rows("FlowPilot pooled success at or above {}'s", planners, paired, 0.0, "grid")
    flown = [b for b in BASELINES if b in planners]
    if flown:
        cells = fp["cells"]
        above = sum(all(cells[c] >= planners[b]["cells"].get(c, 0.0) for b in flown) for c in cells)
        need = math.ceil(CELLS_AT_OR_ABOVE * len(cells) - 1e-9)
        rows.append(_row(f"cells where FlowPilot is at or above {' and '.join(flown)}", above, need,
                         of=len(cells)))  # fmt: skip
    for variant in ("depth_frozen", "action_only"):
        name = f"{variant} below full FlowPilot (pooled success)"
        if variant not in planners:
            rows.append(_missing(name, f"the grid did not fly {variant}"))
            continue
        # Where FlowPilot flew the frozen sampler (the pipeline's choice), "full" is its joint-sampler
        # row and FlowPilot's own row is the variant, so the pairing is FlowPilot's with flowpilot_joint,
        # read the other way round. The verdict is always the full model's against the variant.
        joint = variant == "depth_frozen" and "flowpilot_joint" in planners
        full = planners["flowpilot_joint"] if joint else fp
        gap = full["pooled_success"] - planners[variant]["pooled_success"]
        verdict = _verdict(paired, "flowpilot vs flowpilot_joint" if joint else f"flowpilot vs {variant}")
        if joint:
            verdict = _REVERSED.get(verdict, verdict)
        rows.append(_row(name, gap, 0.0, strictly=True, paired=verdict))
    expert = planners.get("expert")
    if expert is None:
        rows.append(_missing("speed and smoothness against the expert", "the grid did not fly expert"))
    else:
        for key in ("mean_speed", "v_cmd_ratio"):
            if fp.get(key) is not None and expert.get(key) is not None:
                rows.append(
                    _row(f"FlowPilot {key} (expert's minus 10 %)", fp[key], expert[key] * (1 - SPEED_MARGIN))
                )
        if fp.get("norm_jerk") is not None and expert.get("norm_jerk") is not None:
            jerk = (fp["norm_jerk"], expert["norm_jerk"])
            rows.append(_row("FlowPilot norm_jerk (at most the expert's)", *jerk, at_least=False))
    if "recipe_minutes" in flight:
        rows.append(_row("recipe wall minutes", flight["recipe_minutes"], RECIPE_MINUTES, at_least=False,
                         device=flight.get("device")))  # fmt: skip
    return rows


def check_sensing(sim_to_real: dict) -> list[dict]:
    """Rows of the realistic-sensing targets that `sim_to_real` (sim_to_real.json's layout) can answer."""
    real = sim_to_real.get("realistic", {}).get("planners", {})
    lost = sim_to_real.get("degradation_paired", {})
    if "flowpilot" not in real:
        return [_missing("FlowPilot on realistic sensing", "the realistic grid did not fly flowpilot")]
    fp = lost.get("flowpilot", {})
    loss = (
        sim_to_real["ideal"]["planners"]["flowpilot"]["pooled_success"] - real["flowpilot"]["pooled_success"]
    )
    rows = [_row("FlowPilot's loss on realistic sensing (pooled success)", loss, SENSING_LOSS, at_least=False,
                 ci95=fp.get("difference_ci95"))]  # fmt: skip
    paired = sim_to_real.get("realistic", {}).get("paired", {})
    rows += _lead_rows(
        "FlowPilot's lead over {} on realistic sensing", real, paired, SENSING_LEAD, "realistic grid"
    )
    return rows


def describe(row: dict) -> str:
    """One line: 'met', 'MISSED by x' or 'not checked (why)'."""
    if row["met"] is None:
        return f"{row['target']}: not checked ({row.get('why', 'no value')})"
    v, t = row["value"], row["threshold"]
    state = "met" if row["met"] else f"MISSED by {row['short_by']:.4g}"
    extra = f", paired: {row['paired']}" if row.get("paired") else ""
    return f"{row['target']}: {v:.4g} against {t:.4g}: {state}{extra}"
