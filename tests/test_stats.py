"""train.stats: McNemar's exact test against scipy, Newcombe's paired interval by its coverage in a float64
simulation, and the paired comparison train.evaluate and eval_report build from per-episode outcomes."""

import json
import re

import numpy as np
import pytest
from scipy import stats as sps

from train import eval_report, stats


@pytest.mark.parametrize("b,c", [(0, 0), (0, 3), (5, 1), (12, 2), (7, 7), (30, 18), (1, 40)])
def test_mcnemar_exact_p_is_scipys_two_sided_binomial_test(b, c):
    want = 1.0 if b + c == 0 else sps.binomtest(min(b, c), b + c, 0.5).pvalue
    assert stats.mcnemar_exact_p(b, c) == pytest.approx(want, rel=1e-12)


def _simulated_coverage(p_abcd, n, sims, seed):
    rng = np.random.default_rng(seed)
    truth = p_abcd[1] - p_abcd[2]
    tables = rng.multinomial(n, p_abcd, size=sims)
    hits = [lo <= truth <= hi for lo, hi in (stats.newcombe_interval(*map(int, t)) for t in tables)]
    return float(np.mean(hits))


@pytest.mark.parametrize(
    "p_abcd,n",
    [
        ((0.80, 0.10, 0.04, 0.06), 100),  # two good, correlated planners: the 8 m/s cells of a grid
        ((0.45, 0.15, 0.05, 0.35), 50),  # a worse pair at 50 trials, one cell
        ((0.90, 0.02, 0.06, 0.02), 600),  # a whole grid, close planners
    ],
)
def test_newcombe_interval_covers_the_true_difference_95_percent_of_the_time(p_abcd, n):
    coverage = _simulated_coverage(np.asarray(p_abcd), n, sims=2000, seed=n)
    assert 0.925 <= coverage <= 0.975, coverage  # 2000 draws: +-1 point of sampling error


def test_pairing_narrows_the_interval_and_swapping_planners_negates_it():
    a, b, c, d = 80, 9, 3, 8  # strongly concordant outcomes
    lo, hi = stats.newcombe_interval(a, b, c, d)
    assert lo < (b - c) / 100 < hi
    lo_swap, hi_swap = stats.newcombe_interval(a, c, b, d)
    assert (lo_swap, hi_swap) == pytest.approx((-hi, -lo), abs=1e-12)
    # The same margins without the correlation (phi = 0): Newcombe's interval for independent samples.
    p1, p2 = (a + b) / 100, (a + c) / 100
    (l1, u1), (l2, u2) = stats.wilson(a + b, 100), stats.wilson(a + c, 100)
    unpaired = (p1 - p2 - np.hypot(p1 - l1, u2 - p2), p1 - p2 + np.hypot(u1 - p1, p2 - l2))
    assert hi - lo < 0.8 * (unpaired[1] - unpaired[0])
    # Nothing discordant: a difference of zero, with room on both sides; all of [-1, 1] stays finite.
    lo0, hi0 = stats.newcombe_interval(50, 0, 0, 0)
    assert lo0 < 0 < hi0 and hi0 < 0.1
    assert -1 <= stats.newcombe_interval(0, 40, 0, 0)[0] <= stats.newcombe_interval(0, 40, 0, 0)[1] <= 1


def test_compare_cells_counts_discordant_pairs_per_cell_and_gives_a_verdict():
    rng = np.random.default_rng(0)
    cells = np.repeat(["10/3", "10/8", "15/3", "15/8"], 150)
    y = rng.random(600) < np.repeat([0.95, 0.60, 0.97, 0.75], 150)
    x = y | (rng.random(600) < 0.5)  # X succeeds wherever Y does, and in half of Y's failures
    r = stats.compare_cells(x, y, cells)
    p = r["pooled"]
    assert p["episodes"] == 600 and p["only_y"] == 0 and p["only_x"] == int(np.sum(x & ~y)) > 20
    assert p["difference"] == pytest.approx(np.mean(x) - np.mean(y))
    assert p["verdict"] == "higher" and p["difference_ci95"][0] > 0 and p["mcnemar_p"] < 1e-6
    assert list(r["cells"]) == ["10/3", "10/8", "15/3", "15/8"] and p["cells_at_or_above"] == 4
    assert r["cells"]["10/8"]["episodes"] == 150 and p["cells_lower"] == 0
    assert stats.compare(y, y)["verdict"] == "not separated"
    # 4 of 4 discordant pairs one way: the score interval excludes 0, the exact test cannot (p 0.125).
    few = stats.compare(np.zeros(4, bool), np.ones(4, bool))
    assert few["difference_ci95"][1] < 0 and few["mcnemar_p"] == 0.125 and few["verdict"] == "not separated"
    assert stats.compare(y, x)["verdict"] == "lower"
    with pytest.raises(ValueError, match="same episodes"):
        stats.compare(x, y[:10])


def test_outcome_strings_round_trip_and_bad_ones_are_refused():
    ok = np.array([1, 0, 0, 1, 1], bool)
    assert stats.encode(ok) == "10011"
    np.testing.assert_array_equal(stats.decode("10011"), ok)
    with pytest.raises(ValueError, match="string of 0 and 1"):
        stats.decode("10x1")


def _episodes(outcomes: dict, speeds=("5", "5", "8", "8")) -> dict:
    return {"grid": {"15": {"speed_cmd": ",".join(speeds), "success": outcomes}}}


def test_eval_report_pairs_flowpilot_with_every_planner_and_each_planner_with_its_ideal_self():
    ep = _episodes({"flowpilot": "1111", "yopo": "1100", "ego": "1110", "expert": "1111"})
    out = eval_report.paired(ep)
    assert list(out) == ["flowpilot vs yopo", "flowpilot vs ego", "flowpilot vs expert"]
    yopo = out["flowpilot vs yopo"]
    assert yopo["pooled"]["only_x"] == 2 and yopo["cells"]["15/8"]["difference"] == 1.0
    assert yopo["cells"]["15/5"]["difference"] == 0.0 and yopo["pooled"]["cells_at_or_above"] == 2
    assert eval_report.paired(_episodes({"yopo": "1100"})) == {}  # no FlowPilot: nothing to compare
    assert eval_report.paired({}) == {}  # results from before per-episode outcomes
    real = _episodes({"flowpilot": "1110", "yopo": "0100"})
    lost = eval_report.degradation_paired(ep, real)
    assert set(lost) == {"flowpilot", "yopo"} and lost["yopo"]["difference"] == 0.25
    # The terminal table ends with the paired lines.
    results = {"grid": {}, "episodes": ep, "realistic": {"episodes": real}}
    tail = eval_report.console_table(results).splitlines()[-5:]
    assert tail[0].startswith("grid: flowpilot - yopo: +50.0 points [")
    assert re.search(r"over 4 paired episodes, 2 vs 0 discordant, McNemar p 0\.5: not separated", tail[0])
    assert tail[-1].startswith("realistic sensing: yopo ideal - realistic: +25.0 points [")
    json.dumps(out, allow_nan=False)  # a valid JSON section of flight.json


def test_holm_adjustment_by_hand_and_family_wise_error_under_the_null():
    # By hand: sorted 0.005 x 4, 0.01 x 3, 0.03 x 2, 0.04 x 1 -> 0.02, 0.03, 0.06, max(0.04, 0.06).
    np.testing.assert_allclose(stats.holm([0.01, 0.04, 0.03, 0.005]), [0.03, 0.06, 0.06, 0.02])
    assert stats.holm([0.5, 0.9]) == [1.0, 1.0] and stats.holm([]) == []
    rng = np.random.default_rng(0)
    p = rng.random((20000, 12))  # 12 cells of equal planners: uniform p-values
    any_raw = np.mean((p < 0.05).any(axis=1))
    any_holm = np.mean([min(stats.holm(row)) < 0.05 for row in p])
    assert 0.44 < any_raw < 0.48 and 0.04 < any_holm < 0.056  # 1 - 0.95^12 = 0.46; Holm <= 0.05


def test_per_cell_verdicts_are_holm_adjusted():
    rng = np.random.default_rng(3)
    cells = np.repeat([f"10/{v}" for v in range(3, 9)] + [f"15/{v}" for v in range(3, 9)], 50)
    y = rng.random(len(cells)) < 0.8
    x = y.copy()
    x[:8] = True  # cell 10/3: 8 episodes only X finishes
    y[:8] = False
    r = stats.compare_cells(x, y, cells)
    c = r["cells"]["10/3"]
    assert c["only_x"] == 8 and c["only_y"] == 0 and c["mcnemar_p"] == 2 * 0.5**8  # 0.0078
    assert c["mcnemar_p_holm"] == min(1.0, 12 * c["mcnemar_p"]) and c["verdict"] == "not separated"
    x[50:60], y[50:60] = True, False  # and 10/4: 10 of 0 -> 0.002 x 12 = 0.023 < 0.05
    r = stats.compare_cells(x, y, cells)
    assert r["cells"]["10/4"]["verdict"] == "higher" and r["cells"]["10/4"]["mcnemar_p_holm"] < 0.05
    assert r["cells"]["10/3"]["mcnemar_p_holm"] == 11 * r["cells"]["10/3"]["mcnemar_p"]
