"""Every float32 contraction in our geometry, physics glue and planners asks for HIGHEST precision.

At the default precision an Ampere or Hopper GPU rounds float32 dot inputs to TF32 (10 mantissa bits),
so code that is exact on the CPU runs at about 1e-3 relative error on the GPU, which the CPU cannot
show by running it. The lowered program can: each stablehlo.dot_general names its precision and, with
debug info, the source line that emitted it. These tests lower one closed-loop replan of each planner
(the env step with its depth camera, controller and vehicle, plus the planner) and check every dot
that our own modules emitted; MuJoCo MJX's own dots are left to MJX.
"""

import os
import re

import jax
import jax.numpy as jnp
import pytest

from envs import closed_loop, forest
from envs import env as envlib
from envs import expert as expertlib
from envs.baselines import ego, yopo
from fpjax import bernstein as bz

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OURS = (os.path.join(REPO, "envs") + os.sep, os.path.join(REPO, "fpjax", "bernstein.py"))


def _innermost_file(ref: str, locs: dict) -> str:
    """The file of the innermost frame of an MLIR location reference (#locN or an inline loc)."""
    for _ in range(10_000):
        body = locs.get(ref, ref)
        m = re.match(r'loc\("([^"]+)":\d+', body)
        if m:
            return m.group(1)
        m = re.match(r"loc\(callsite\((#loc\d+) at", body) or re.match(r'loc\("[^"]*"\((#loc\d+)\)\)', body)
        if not m:
            return ""
        ref = m.group(1)
    raise RuntimeError(f"location chain too deep at {ref}")


def our_dots(fn, *args) -> list[tuple[str, str]]:
    """(precision, file) of every dot_general in the lowered fn that our modules emitted."""
    text = jax.jit(fn).lower(*args).as_text(debug_info=True)
    locs = dict(line.split(" = ", 1) for line in text.splitlines() if line.startswith("#loc"))
    out = []
    for line in text.splitlines():
        if "stablehlo.dot_general" not in line:
            continue
        prec = re.search(r"precision = \[(\w+), (\w+)\]", line)
        where = _innermost_file(re.search(r"loc\((#loc\d+)\)\s*$", line).group(1), locs)
        if where.startswith(OURS):
            out.append(("DEFAULT" if prec is None else prec.group(1), where))
    return out


def test_detector_sees_default_and_highest():
    """The checker itself: a default-precision dot in bernstein's file would be caught."""
    c = jnp.ones((8, 3))
    got = our_dots(lambda c, t: bz.position(c, t), c, jnp.linspace(0.1, 1.0, 4))
    assert got and all(p == "HIGHEST" for p, _ in got)
    outside = our_dots(lambda a: a @ a, jnp.ones((3, 3)))
    assert outside == []  # this test file is not one of ours
    import envs.depth as depth_mod  # a default dot emitted from inside envs/ must show as DEFAULT

    src = os.path.join(os.path.dirname(depth_mod.__file__), "_precision_probe.py")
    with open(src, "w") as f:
        f.write("def mm(a):\n    return a @ a\n")
    try:
        import importlib

        probe = importlib.import_module("envs._precision_probe")
        assert our_dots(probe.mm, jnp.ones((3, 3))) == [("DEFAULT", src)]
    finally:
        os.remove(src)


@pytest.mark.parametrize("name", ["expert", "yopo", "ego"])
def test_closed_loop_replan_dots_are_highest(name):
    planner = {
        "expert": lambda: closed_loop.expert_planner(expertlib.ExpertConfig()),
        "yopo": yopo.planner,
        "ego": ego.planner,
    }[name]()
    cfg = envlib.EnvConfig(world=forest.WorldConfig(sparsity=15.0))
    state = closed_loop.reset_episodes(jax.random.split(jax.random.key(0), 2), jnp.full((2,), 4.0), cfg)
    dots = our_dots(lambda s, k: closed_loop.run(planner, s, k, 1), state, jax.random.key(1))
    files = {os.path.relpath(f, REPO) for _, f in dots}
    assert "envs/controller.py" in files and "fpjax/bernstein.py" in files  # the checker saw the step
    bad = sorted({(p, os.path.relpath(f, REPO)) for p, f in dots if p != "HIGHEST"})
    assert not bad, f"float32 dots without precision=HIGHEST: {bad}"
