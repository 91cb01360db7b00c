"""train.loop: exact resume, the non-finite guard, and sharded == single-device steps."""

import dataclasses
import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fpjax import checkpoint, optim
from train import loop

OPT = optim.OptimConfig(lr=1e-2, warmup_steps=1, ema_decay=0.9)


def _init():
    k1, k2 = jax.random.split(jax.random.key(1))
    return {"w": jax.random.normal(k1, (3, 4)), "b": jax.random.normal(k2, (3,))}


def _loss(params, batch, key):
    noise = 0.01 * jax.random.normal(key, batch["y"].shape)
    pred = batch["x"] @ params["w"].T + params["b"]
    return jnp.mean((pred - batch["y"] - noise) ** 2), {"pred_mean": jnp.mean(pred)}


def _batch_at(step):
    rng = np.random.default_rng(step)
    x = rng.normal(size=(8, 4)).astype(np.float32)
    return {"x": x, "y": (x @ np.arange(12.0).reshape(3, 4).T).astype(np.float32)}


def _run(run_dir, steps, resume=False, batch_at=_batch_at, max_nonfinite=10):
    cfg = loop.LoopConfig(
        steps=steps, batch_size=8, log_every=1, ckpt_every=2, resume=resume, max_nonfinite=max_nonfinite
    )
    return loop.run(str(run_dir), cfg, OPT, _loss, _init, batch_at, {"test": True})


def test_two_plus_two_steps_equal_four(tmp_path):
    full = _run(tmp_path / "a", 4)
    _run(tmp_path / "b", 2)
    resumed = _run(tmp_path / "b", 4, resume=True)
    assert int(resumed.step) == 4
    for a, b in zip(jax.tree.leaves(full.params), jax.tree.leaves(resumed.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for a, b in zip(jax.tree.leaves(full.opt), jax.tree.leaves(resumed.opt), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    lines = [json.loads(x) for x in open(tmp_path / "b" / "metrics.jsonl")]
    assert [r["step"] for r in lines] == [1, 2, 3, 4]
    # The loss actually goes down on this convex problem.
    first = [json.loads(x) for x in open(tmp_path / "a" / "metrics.jsonl")]
    assert first[-1]["loss"] < first[0]["loss"]


def test_max_minutes_stops_with_a_checkpoint_and_resume_finishes_exactly(tmp_path):
    full = _run(tmp_path / "a", 4)
    cfg = loop.LoopConfig(steps=4, batch_size=8, log_every=1, ckpt_every=100, max_minutes=1e-9)
    cut = loop.run(str(tmp_path / "b"), cfg, OPT, _loss, _init, _batch_at, {"test": True})
    assert int(cut.step) == 1  # the deadline passes during the first step
    assert checkpoint.latest_step(tmp_path / "b") == 1  # saved although 1 is not a ckpt_every step
    resumed = _run(tmp_path / "b", 4, resume=True)
    for a, b in zip(jax.tree.leaves(full.params), jax.tree.leaves(resumed.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_the_schedule_is_as_long_as_the_run(tmp_path):
    # loop.steps is the schedule's one home: a 6-step run's cosine reaches its floor at step 6.
    _run(tmp_path / "a", 6)
    lrs = [json.loads(x)["lr"] for x in open(tmp_path / "a" / "metrics.jsonl")]
    np.testing.assert_allclose(lrs, [float(optim.learning_rate(i, OPT, 6)) for i in range(6)], rtol=1e-6)
    assert lrs[0] == pytest.approx(OPT.lr) and lrs[-1] < lrs[1]
    assert float(optim.learning_rate(6, OPT, 6)) == pytest.approx(OPT.lr * OPT.final_lr_frac)
    # A warmup longer than the run would never end: refused before anything is written.
    cfg = loop.LoopConfig(steps=3, batch_size=8)
    with pytest.raises(ValueError, match=r"optim\.warmup_steps=4 exceeds loop\.steps=3"):
        long_warmup = dataclasses.replace(OPT, warmup_steps=4)
        loop.run(str(tmp_path / "b"), cfg, long_warmup, _loss, _init, _batch_at, {})
    assert not (tmp_path / "b").exists()


def test_fitted_schedule_ends_where_the_cap_stops_the_run():
    # 10 steps in the 10 s after compilation (1 step/s), 30 s left: the cap stops the run at step 41.
    assert loop.fitted_schedule((0.0, 1), 11, deadline=40.0, steps=1000, now=10.0) == 41
    assert loop.fitted_schedule((0.0, 1), 11, deadline=40.0, steps=30, now=10.0) == 30  # steps bound it
    assert loop.fitted_schedule((0.0, 1), 11, deadline=5.0, steps=1000, now=10.0) == 12  # past the cap
    assert loop.fitted_schedule(None, 11, deadline=40.0, steps=1000, now=10.0) == 1000  # no rate yet
    assert loop.fitted_schedule((0.0, 11), 11, deadline=40.0, steps=1000, now=10.0) == 1000


@pytest.mark.parametrize("fit", [True, False])
def test_a_time_capped_run_ends_its_schedule_at_the_cap(tmp_path, fit):
    # Steps take about 20 ms (the batch sleeps), so a 3 s cap (compilation included) stops a 100000-step
    # run after some 100 steps: with the fitted schedule its learning rate is near the floor there,
    # without it still at the peak.
    import time

    def slow_batch_at(step):
        time.sleep(0.02)
        return _batch_at(step)

    cfg = loop.LoopConfig(steps=100_000, batch_size=8, log_every=2, ckpt_every=10**6, max_minutes=0.05,
                          fit_schedule=fit)  # fmt: skip
    state = loop.run(str(tmp_path / "a"), cfg, OPT, _loss, _init, slow_batch_at, {"test": True})
    rows = [json.loads(x) for x in open(tmp_path / "a" / "metrics.jsonl")]
    assert 10 <= int(state.step) < 5000
    last_lr = rows[-1]["lr"]
    if fit:
        assert last_lr < 0.35 * OPT.lr, rows[-1]
        assert rows[-1]["schedule_steps"] < 5000
    else:
        assert last_lr > 0.99 * OPT.lr and rows[-1]["schedule_steps"] == 100_000


def test_existing_run_dir_is_refused_without_resume(tmp_path):
    _run(tmp_path / "a", 2)
    with pytest.raises(FileExistsError, match="resume"):
        _run(tmp_path / "a", 4)


def test_nonfinite_step_is_skipped_then_stops(tmp_path):
    def bad_at(step):
        b = _batch_at(step)
        if step == 1:
            b["y"] = b["y"] * np.nan
        return b

    state = _run(tmp_path / "a", 3, batch_at=bad_at)
    ref = _run(tmp_path / "r", 1)
    assert int(state.skipped) == 1
    logs = [json.loads(x) for x in open(tmp_path / "a" / "metrics.jsonl")]
    assert logs[1]["finite"] is False and logs[2]["finite"] is True
    # The skipped step changed nothing: state after step 2 (skip) equals the state after step 1.
    template = loop.init_state(_init(), OPT, 0)
    ckpt_step2 = jax.tree.leaves(checkpoint.load(checkpoint.step_dir(tmp_path / "a", 2), template).params)
    for a, b in zip(ckpt_step2, jax.tree.leaves(ref.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

    def always_bad(step):
        b = _batch_at(step)
        b["y"] = b["y"] * np.inf
        return b

    with pytest.raises(FloatingPointError, match="non-finite steps in a row"):
        _run(tmp_path / "c", 10, batch_at=always_bad, max_nonfinite=3)


def test_a_skipped_step_between_log_lines_is_logged(tmp_path):
    def bad_at(step):
        b = _batch_at(step)
        if step in (1, 3):  # steps 2 and 4 (1-based) go bad; lines are due at 3 and 6 only
            b["y"] = b["y"] * np.nan
        return b

    cfg = loop.LoopConfig(steps=6, batch_size=8, log_every=3, ckpt_every=100)
    state = loop.run(str(tmp_path / "a"), cfg, OPT, _loss, _init, bad_at, {"test": True})
    assert int(state.skipped) == 2
    logs = [json.loads(x) for x in open(tmp_path / "a" / "metrics.jsonl")]
    assert [(r["step"], r["finite"]) for r in logs] == [(2, False), (3, True), (4, False), (6, True)]
    assert np.isnan(logs[0]["loss"]) and logs[3]["skipped_total"] == 2
    resumed = loop.run(str(tmp_path / "a"), dataclasses.replace(cfg, steps=6, resume=True), OPT, _loss,
                       _init, bad_at, {"test": True})  # fmt: skip
    assert int(resumed.step) == 6  # nothing left to do; the log is untouched
    assert len(open(tmp_path / "a" / "metrics.jsonl").readlines()) == 4


def test_a_skipped_step_names_its_first_non_finite_gradient(tmp_path, capsys):
    def loss(params, batch, key):  # only w's gradient goes NaN with s (b's is 2b)
        return jnp.sum(params["w"]) * jnp.mean(batch["s"]) + jnp.sum(params["b"] ** 2), {}

    def batch_at(step):
        return {"s": np.full(8, np.nan if step == 1 else 1.0, np.float32)}

    cfg = loop.LoopConfig(steps=3, batch_size=8, log_every=3, ckpt_every=100)
    state = loop.run(str(tmp_path / "a"), cfg, OPT, loss, _init, batch_at, {"test": True})
    assert int(state.skipped) == 1
    logs = [json.loads(x) for x in open(tmp_path / "a" / "metrics.jsonl")]
    assert [(r["step"], r["finite"]) for r in logs] == [(2, False), (3, True)]
    assert logs[0]["nonfinite_grad"] == "['w']" and "nonfinite_grad" not in logs[1]
    assert "nonfinite_grad_leaf" not in logs[0] and "nonfinite_grad_leaf" not in logs[1]
    err = capsys.readouterr().err
    assert "step 2 skipped" in err and "first non-finite gradient ['w']" in err


SHARDED_SCRIPT = textwrap.dedent(
    """
    import jax, numpy as np
    import tests.test_loop as t
    from fpjax.mesh import data_mesh
    from train import loop
    assert jax.device_count() == 8, jax.devices()
    out = {}
    for n in (1, 8):
        mesh = data_mesh(jax.devices()[:n])
        step = loop.make_train_step(t._loss, t.OPT, mesh=mesh, total_steps=10)
        state = loop.replicate(loop.init_state(t._init(), t.OPT, 0), mesh)
        losses = []
        for i in range(3):
            state, m = step(state, loop.shard_batch(t._batch_at(i), mesh))
            losses.append(float(m["loss"]))
        out[n] = (losses, [np.asarray(x) for x in jax.tree.leaves(state.params)])
    np.testing.assert_allclose(out[1][0], out[8][0], rtol=1e-6, atol=1e-6)
    for a, b in zip(out[1][1], out[8][1]):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    # The FlowPilot step itself (tiny preset, Phase-2 losses) on the same global batch.
    from fpjax import flow, model as M, optim
    from train.bench import synthetic_batch
    mcfg = M.PRESETS["tiny"]
    ocfg = optim.OptimConfig(lr=1e-3, warmup_steps=1)
    loss = lambda p, b, k: flow.loss(p, mcfg, k, b, lam=1.0, mask_mode="full")
    batch = jax.device_get(synthetic_batch(mcfg, 8, jax.random.key(3)))
    res = {}
    for n in (1, 8):
        mesh = data_mesh(jax.devices()[:n])
        step = loop.make_train_step(loss, ocfg, mesh=mesh, total_steps=10)
        state = loop.replicate(loop.init_state(M.init(jax.random.key(0), mcfg), ocfg, 0), mesh)
        losses = []
        for i in range(2):
            state, m = step(state, loop.shard_batch(batch, mesh))
            losses.append(float(m["loss"]))
        res[n] = (losses, [np.asarray(x) for x in jax.tree.leaves(state.params)])
    np.testing.assert_allclose(res[1][0], res[8][0], rtol=1e-6, atol=1e-6)
    for a, b in zip(res[1][1], res[8][1]):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    print("SHARDED_OK")
    """
)


def test_sharded_step_equals_single_device():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8", JAX_PLATFORMS="cpu")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    res = subprocess.run(
        [sys.executable, "-c", SHARDED_SCRIPT], env=env, cwd=root, capture_output=True, text=True, timeout=300
    )
    assert "SHARDED_OK" in res.stdout, res.stderr[-3000:]


MULTIPROCESS_SCRIPT = textwrap.dedent(
    """
    import json, os, sys
    import jax, numpy as np
    from fpjax.mesh import maybe_initialize_distributed
    from train import loop
    maybe_initialize_distributed()  # from the FLOWPILOT_* variables
    import tests.test_loop as t
    pid = jax.process_index()
    cfg = loop.LoopConfig(steps=4, batch_size=8, log_every=1, ckpt_every=2,
                          max_minutes=float(os.environ["MAX_MINUTES"]))
    rows = lambda s: {k: v[4 * pid : 4 * pid + 4] for k, v in t._batch_at(s).items()}  # this process's half
    state = loop.run(sys.argv[1], cfg, t.OPT, t._loss, t._init, rows, {"test": True})
    leaves = [np.asarray(jax.device_get(x)).tolist() for x in jax.tree.leaves(state.params)]
    print("RESULT " + json.dumps({"n": jax.process_count(), "step": int(state.step), "params": leaves}))
    """
)


def _two_processes(run_dir, max_minutes):
    import socket

    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    procs = []
    for pid, mm in enumerate(max_minutes):
        env = {**os.environ, "PYTHONPATH": root, "FLOWPILOT_COORDINATOR": f"localhost:{port}"}
        env.update(FLOWPILOT_NUM_PROCESSES="2", FLOWPILOT_PROCESS_ID=str(pid), MAX_MINUTES=str(mm))
        env.pop("XLA_FLAGS", None)
        cmd = [sys.executable, "-c", MULTIPROCESS_SCRIPT, str(run_dir)]
        procs.append(
            subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        )
    outs = []
    try:
        for p in procs:
            out, _ = p.communicate(timeout=240)
            assert p.returncode == 0, out[-3000:]
            outs.append(json.loads(out.split("RESULT ")[-1]))
    finally:
        for p in procs:  # a process stuck on a collective would outlive the test
            p.kill()
    return outs


def test_two_processes_under_jax_distributed_equal_one_and_stop_together(tmp_path):
    """Multi-host through jax.distributed on two local CPU processes: each feeds its half of the global
    batch, and the result equals one process fed the whole batch. Then process 0's wall-time budget
    (spent at once) stops process 1 too, though its own budget is huge: otherwise it would wait forever
    on a collective its peer never joins."""
    single = _run(tmp_path / "single", 4)
    outs = _two_processes(tmp_path / "multi", [0.0, 0.0])
    for out in outs:
        assert out["n"] == 2 and out["step"] == 4
        for a, b in zip(out["params"], jax.tree.leaves(single.params), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)
    rows = [json.loads(x) for x in open(tmp_path / "multi" / "metrics.jsonl")]
    assert [r["step"] for r in rows] == [1, 2, 3, 4]  # process 0's log alone, not one per process
    outs = _two_processes(tmp_path / "cut", [1e-9, 1e6])
    assert [o["step"] for o in outs] == [1, 1]
    assert checkpoint.latest_step(tmp_path / "cut") == 1


def test_loss_tail_measures_the_trend_of_the_last_fifth(tmp_path):
    from train import common

    # Loss falls 1 % per logged step over steps 10..100: the fit over the last fifth (steps 80..100,
    # 3 rows) is too short; over the last 30 % (70..100) it is -3/1.0 of the window's mean.
    rows = [{"step": s, "loss": 2.0 - 0.01 * s, "finite": True} for s in range(10, 101, 10)]
    rows.insert(3, {"step": 35, "loss": float("nan"), "finite": False})
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert common.loss_tail(str(tmp_path)) == {}
    got = common.loss_tail(str(tmp_path), frac=0.3)
    window = np.array([2.0 - 0.01 * s for s in (70, 80, 90, 100)])
    assert got["loss_tail_change"] == pytest.approx(-0.3 / window.mean())
    assert got["loss_tail_from_step"] == 70
    flat = [{"step": s, "loss": 1.0 + 0.01 * (-1) ** (s // 10)} for s in range(10, 101, 10)]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in flat))
    assert abs(common.loss_tail(str(tmp_path), frac=0.3)["loss_tail_change"]) < 0.03
    assert common.loss_tail(str(tmp_path / "missing")) == {}
