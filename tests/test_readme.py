"""The README's onboard example runs as written: it is executed against a randomly initialised tiny
export (the weights do not matter here, the calls, shapes and frames do)."""

import re
import types
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from export import runtime  # noqa: E402
from export import torch as export_torch  # noqa: E402
from export.bench import d455_frame  # noqa: E402
from fpjax.base import model_spec as ms  # noqa: E402

README = Path(__file__).resolve().parents[1] / "README.md"


def onboard_example() -> str:
    text = README.read_text()
    section = text[text.index("## Flying the exported planner onboard") :]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_readme_onboard_example_runs(tmp_path, monkeypatch):
    mcfg, ecfg = ms.MODEL_PRESETS["tiny"], ms.ENCODER_PRESETS["tiny"]
    bundle = export_torch.random_bundle(mcfg, ecfg, steps=ms.SAMPLE_STEPS, shift=ms.SAMPLE_SHIFT)
    export_torch.save(bundle, tmp_path / "flowpilot.pt")
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(onboard_example(), "README.md", "exec"), scope)
    yaw = 0.3
    odom = types.SimpleNamespace(
        p=np.array([1.0, 2.0, 1.5]),
        v=np.array([2.0, 0.5, 0.0]),
        q_wxyz=np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]),
    )
    scope["on_depth"](0.0, d455_frame(), odom)
    planner = scope["planner"]
    assert isinstance(planner, runtime.OnboardPlanner) and planner.last is not None
    pos, vel, acc, jerk, yaw_ref, yaw_rate = scope["on_control"](0.0)
    np.testing.assert_allclose(pos, odom.p, atol=1e-9)  # the plan starts at the measured state
    np.testing.assert_allclose(vel, odom.v, atol=1e-6)
    later = scope["on_control"](0.5)
    assert all(np.all(np.isfinite(x)) for x in later)
