"""train.loop's progress line: compilation reported apart from the rate; plain lines in log files."""

import io

import jax.numpy as jnp
import numpy as np

from fpjax import optim
from train import loop


class _Clock:
    def __init__(self, *times):
        self.times = list(times)

    def __call__(self):
        return self.times.pop(0)


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_compile_time_apart_and_the_rate_over_the_steps_after_it():
    out = io.StringIO()  # not a terminal, as a log file
    # Created at t=0, first step done at 40 s (compilation), step 1 logged, step 5 logged at 42 s.
    p = loop._Progress(10, 0, "vae", clock=_Clock(0.0, 40.0, 42.0), stream=out)
    p.compiled()
    p.update(1, {"loss": 0.5}, samples_per_step=8)
    p.update(5, {"loss": 0.25}, samples_per_step=8)
    p.close()
    lines = out.getvalue().split("\n")
    assert "\r" not in out.getvalue() and lines[-1] == ""
    assert lines[0] == "vae: compiled in 40.0 s (first step)"
    assert lines[1] == f"vae [{'#' * 2}{'.' * 22}] 1/10 compiled in 40.0 s loss=0.5"
    # 4 steps in the 2 s after the first: 2 it/s, not 5 steps / 42 s.
    assert lines[2] == f"vae [{'#' * 12}{'.' * 12}] 5/10 2.00 it/s 16.0 samples/s loss=0.25"


def test_resumed_run_counts_from_its_first_step_and_a_terminal_redraws_in_place():
    out = _Tty()
    p = loop._Progress(200, 100, "phase2", clock=_Clock(0.0, 10.0, 15.0), stream=out)
    p.compiled()
    p.update(110, {}, samples_per_step=4)  # steps 102..110 in 5 s
    p.close()
    text = out.getvalue()
    assert text.startswith("phase2: compiled in 10.0 s (first step)\n\rphase2 [")
    assert "110/200 1.80 it/s 7.2 samples/s" in text and text.endswith("\n")


def test_run_reports_compilation_then_plain_lines(tmp_path, capsys):
    def loss(params, batch, key):
        return jnp.mean((batch["x"] * params["w"] - 1.0) ** 2), {}

    cfg = loop.LoopConfig(steps=4, batch_size=2, log_every=2, ckpt_every=4)
    opt = optim.OptimConfig(lr=1e-2, warmup_steps=1)
    batch = {"x": np.ones((2, 3), np.float32)}
    loop.run(str(tmp_path), cfg, opt, loss, lambda: {"w": jnp.zeros(3)}, lambda s: batch, {}, desc="toy")
    err = capsys.readouterr().err
    compiled = [line for line in err.splitlines() if line.startswith("toy: compiled in ")]
    bars = [line for line in err.splitlines() if line.startswith("toy [")]
    assert len(compiled) == 1 and compiled[0].endswith(" s (first step)") and "\r" not in err
    assert [line.split("] ")[1].split()[0] for line in bars] == ["2/4", "4/4"]
    assert all("it/s" in line for line in bars)
