"""Success-rate statistics of train.evaluate: a rate's Wilson interval, and the paired comparison of
two planners' success on the same episodes.

Every planner of a train.evaluate run flies the same episodes (worlds, starts, goals, commanded
speeds), so two planners' outcomes come in pairs, and the honest question "does X fly better than
Y?" is answered by the discordant pairs alone: b episodes X finishes and Y does not, c the other
way. Two separate Wilson intervals ignore that pairing and need far more trials to separate close
planners; the paired figures here do not.

  * difference in success rate, (b - c) / n, with Newcombe's hybrid score interval for paired
    proportions (Newcombe 1998, Statistics in Medicine 17:2635, method 10: each rate's Wilson
    interval, combined with the phi correlation of the 2x2 table);
  * McNemar's exact test: two-sided binomial p-value of min(b, c) among b + c discordant pairs at 1/2.

`compare_cells` adds per-cell comparisons; their verdicts use Holm's step-down adjustment of the
McNemar p-values over the comparison's cells (Holm 1979), so that the chance of any cell being
called separated when none differs stays below ALPHA (12 cells at 0.05 each would otherwise call one
in about 46 % of comparisons of equal planners). The pooled verdict is one test and stays unadjusted.

`compare(x, y)` takes two boolean arrays over the same episodes; `encode` / `decode` keep a planner's
per-episode outcomes in results.json as a string of '0' and '1', in the episodes' order.

Counts: a both succeed, b only X, c only Y, d neither; n = a + b + c + d.
"""

from __future__ import annotations

import math

import numpy as np


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial rate k / n (95 % for z = 1.96): unlike p +- z se it stays in
    [0, 1] and is not empty at k = 0 or k = n, the usual cells of a 20-trial grid."""
    if n <= 0:
        return float("nan"), float("nan")
    p, z2 = k / n, z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z / (1 + z2 / n) * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


ALPHA = 0.05  # the two-sided level of the verdicts (the 95 % intervals')


def encode(success_B) -> str:
    return "".join("1" if s else "0" for s in np.asarray(success_B, bool).ravel())


def decode(text: str) -> np.ndarray:
    if set(text) - {"0", "1"}:
        raise ValueError(f"per-episode outcomes must be a string of 0 and 1, got {text[:40]!r}")
    return np.frombuffer(text.encode(), np.uint8) == ord("1")


def table(x_B, y_B) -> tuple[int, int, int, int]:
    """(a, b, c, d) of two planners' successes over the same episodes."""
    x, y = np.asarray(x_B, bool), np.asarray(y_B, bool)
    if x.shape != y.shape:
        raise ValueError(f"paired outcomes need the same episodes: shapes {x.shape} and {y.shape}")
    return int(np.sum(x & y)), int(np.sum(x & ~y)), int(np.sum(~x & y)), int(np.sum(~x & ~y))


def mcnemar_exact_p(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value: P(at most min(b, c) of b + c fair coin flips) doubled, <= 1."""
    m = b + c
    if m == 0:
        return 1.0
    tail = sum(math.comb(m, k) for k in range(min(b, c) + 1)) / 2.0**m
    return min(1.0, 2.0 * tail)


def newcombe_interval(a: int, b: int, c: int, d: int, z: float = 1.96) -> tuple[float, float]:
    """Newcombe's method-10 interval of p_x - p_y = (b - c) / n from a paired 2x2 table."""
    n = a + b + c + d
    if n == 0:
        return float("nan"), float("nan")
    p1, p2 = (a + b) / n, (a + c) / n
    l1, u1 = wilson(a + b, n, z)
    l2, u2 = wilson(a + c, n, z)
    margins = (a + b) * (c + d) * (a + c) * (b + d)
    phi = (a * d - b * c) / math.sqrt(margins) if margins else 0.0
    diff = p1 - p2
    lower = math.sqrt(max((p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2, 0.0))
    upper = math.sqrt(max((u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2, 0.0))
    return max(-1.0, diff - lower), min(1.0, diff + upper)


def compare(x_B, y_B, z: float = 1.96) -> dict:
    """X against Y on the same episodes: rates, difference with its paired 95 % interval, the
    discordant pairs, McNemar's p, and a verdict: "higher" or "lower" where the interval excludes 0
    and McNemar's exact p is below ALPHA, else "not separated". Both, because at a few discordant
    pairs the score interval can exclude 0 while the exact test cannot reject (4 of 4 discordant pairs
    one way: p = 0.125)."""
    a, b, c, d = table(x_B, y_B)
    n = a + b + c + d
    lo, hi = newcombe_interval(a, b, c, d, z)
    p = mcnemar_exact_p(b, c)
    verdict = (
        "not separated" if p >= ALPHA else "higher" if lo > 0 else "lower" if hi < 0 else "not separated"
    )
    return {
        "episodes": n,
        "x_success": (a + b) / n if n else float("nan"),
        "y_success": (a + c) / n if n else float("nan"),
        "difference": (b - c) / n if n else float("nan"),
        "difference_ci95": [lo, hi],
        "only_x": b,
        "only_y": c,
        "mcnemar_p": p,
        "verdict": verdict,
    }


def holm(p_values) -> list[float]:
    """Holm's step-down adjusted p-values, in the input's order: the i-th smallest p times (m - i),
    i from 0, made non-decreasing in that order and capped at 1."""
    p = np.asarray(p_values, np.float64)
    order = np.argsort(p, kind="stable")
    adjusted = np.minimum(1.0, np.maximum.accumulate(p[order] * (len(p) - np.arange(len(p)))))
    out = np.empty_like(p)
    out[order] = adjusted
    return out.tolist()


def compare_cells(x_B, y_B, cells_B, z: float = 1.96) -> dict:
    """`compare` pooled and per cell: {"pooled": ..., "cells": {cell: ...}} with cells_B naming each
    episode's cell (for example "10/8"), in first-seen order. Each cell's verdict is decided on its
    Holm-adjusted p-value over the cells (`mcnemar_p_holm`; module doc)."""
    x, y, cells = np.asarray(x_B, bool), np.asarray(y_B, bool), np.asarray(cells_B)
    names = list(dict.fromkeys(cells.tolist()))
    by_cell = {k: compare(x[cells == k], y[cells == k], z) for k in names}
    for r, p_holm in zip(by_cell.values(), holm([r["mcnemar_p"] for r in by_cell.values()]), strict=True):
        r["mcnemar_p_holm"] = p_holm
        if p_holm >= ALPHA:
            r["verdict"] = "not separated"
    pooled = compare(x, y, z)
    pooled["cells_at_or_above"] = sum(r["difference"] >= 0 for r in by_cell.values())
    pooled["cells_lower"] = sum(r["verdict"] == "lower" for r in by_cell.values())
    pooled["cells"] = len(names)
    return {"pooled": pooled, "cells": by_cell}


def describe(name_x: str, name_y: str, r: dict) -> str:
    """One line for the terminal: 'x - y: +2.0 points [-0.8, +4.9], 12 vs 2 discordant, p 0.013'."""
    lo, hi = r["difference_ci95"]
    return (
        f"{name_x} - {name_y}: {100 * r['difference']:+.1f} points [{100 * lo:+.1f}, {100 * hi:+.1f}] "
        f"over {r['episodes']} paired episodes, {r['only_x']} vs {r['only_y']} discordant, "
        f"McNemar p {r['mcnemar_p']:.3g}: {r['verdict']}"
    )
