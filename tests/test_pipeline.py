"""train.pipeline: the stages it plans, their paths and time boxes, the checks before the first stage."""

import dataclasses
import json
import os
import subprocess
import sys
import time

import pytest

from fpjax.base import cli
from train import phase2, pipeline

QUICK = pipeline.PRESETS["quick"]


def _stages(cfg):
    return {st.name: st for st in pipeline.plan(cfg)}


def test_quick_plans_every_stage_on_one_set_of_paths(tmp_path):
    cfg = dataclasses.replace(QUICK, root=str(tmp_path))
    st = _stages(cfg)
    assert list(st) == ["generate", "vae", "distill", "phase1", "phase2", "dagger1", "phase2_agg1", "choose",
                        "phase2_bc", "evaluate"]  # fmt: skip
    gen, vae, enc, p1, p2, agg, p2_agg, choose, bc, ev = (st[n].cfg for n in st)
    # The choice flies the runs on validation scenes only, never the test grid's.
    assert choose.scene_set == "val" and ev.scene_set == "test" and choose.planners == ("flowpilot",)
    data = vae.data
    assert data.sim == (gen.out_dir,) and gen.out_dir == str(tmp_path / "data")
    assert all(c.data == data for c in (enc, p1, p2, bc))
    assert enc.vae_run == p1.vae_run == p2.vae_run == p2_agg.vae_run == bc.vae_run == vae.run_dir
    assert p2.init_from == p1.run_dir and p2.phase == 2 and p1.phase == 1
    # The round flies Phase 2's policy (with the onboard encoder); the next run trains on base + round.
    assert agg.policy_run == p2.run_dir and agg.distill_run == enc.run_dir and agg.round == 1
    assert p2_agg.init_from == p2.run_dir and p2_agg.data.sim == (gen.out_dir, agg.out_dir)
    assert bc.init_from == p2.run_dir and bc.phase == p2_agg.phase == 2  # the ablation: base data only
    assert ev.flowpilot_run == p2_agg.run_dir and ev.bc_run == bc.run_dir and ev.distill_run == enc.run_dir
    assert not ev.action_only_run and "action_only" not in ev.planners and "flowpilot_bc" in ev.planners
    for c in (vae, enc, p1, p2, p2_agg, bc):
        assert os.path.dirname(c.run_dir) == str(tmp_path)
        assert c.loop.resume and not c.loop.overwrite
    assert (vae.loop.steps, p2.loop.steps, p2.loop.batch_size) == (60, 150, 8)
    assert gen.worlds == 8 and ev.trials == 2
    assert not any(s.timeout_s for s in st.values())  # no wall limits on a CPU of unknown speed

    more = _stages(dataclasses.replace(cfg, with_action_only=True, bench=True))
    assert list(more)[9:] == ["action_only", "evaluate", "envs.bench", "train.bench", "export.bench"]
    ao, ev = more["action_only"].cfg, more["evaluate"].cfg
    assert not ao.model.video and not ao.init_from and not more["action_only"].required
    # Equal budget: the full model's data (base and the round) and its training steps (60 + 150 + 40).
    assert ao.data == more["phase2_agg1"].cfg.data and ao.loop.steps == 60 + 150 + 40
    assert ev.action_only_run == ao.run_dir and "action_only" in ev.planners


def test_quick_stages_are_train_phase2s_quick_chain(tmp_path):
    """`python -m train.phase2` and `python -m train.pipeline --preset=quick` share runs/quick: the
    same configs, so either resumes the other's runs."""
    root = str(tmp_path)
    st = _stages(dataclasses.replace(QUICK, root=root))
    p2 = phase2.PRESETS["quick"]
    upstream, wam = pipeline.upstream_stages(dataclasses.replace(p2.wam, run_dir=f"{root}/phase2"), root)
    for up in upstream:
        assert up.cfg == st[up.name].cfg, up.name
    assert dataclasses.replace(st["phase2"].cfg, loop=wam.loop) == wam
    assert QUICK.root == p2.upstream_root


def test_phase2_hyperparameters_match_train_phase2():
    assert pipeline.PHASE2_OPTIM["quick"] == phase2.PRESETS["quick"].wam.optim
    assert pipeline.PHASE2_OPTIM["base"] == phase2.PRESETS["base"].wam.optim


def test_gpu_preset_keeps_the_time_boxes():
    st = _stages(dataclasses.replace(pipeline.PRESETS["gpu"], with_action_only=True))
    boxes = {n: s.timeout_s for n, s in st.items()}
    assert boxes == {"generate": 420, "vae": 600, "distill": 300, "phase1": 900, "phase2": 900,
                     "dagger1": 300, "phase2_agg1": 600, "dagger2": 300, "phase2_agg2": 600,
                     "choose": 600, "phase2_bc": 1800, "action_only": 900 + 900 + 600 + 600,
                     "evaluate": 600}  # fmt: skip
    assert st["action_only"].cfg.loop.max_minutes == 2.5 + 5.0 + 1.5 + 1.5  # the full model's minutes
    minutes = {n: st[n].cfg.loop.max_minutes for n in ("vae", "phase1", "phase2")}
    assert minutes == {"vae": 3.5, "phase1": 2.5, "phase2": 5.0}
    p2 = st["phase2"].cfg
    assert (p2.loop.steps, p2.loop.batch_size, p2.loop.compute_dtype) == (16000, 128, "bfloat16")
    assert p2.optim.warmup_steps == 300 and p2.model.d_video == st["phase1"].cfg.model.d_video


def test_the_ablation_gets_the_rounds_measured_minutes(tmp_path):
    st = pipeline.plan(dataclasses.replace(pipeline.PRESETS["gpu"], root=str(tmp_path)))
    done = {"phase2": {"wall_s": 999.0}, "dagger1": {"wall_s": 60.0}, "phase2_agg1": {"wall_s": 90.0},
            "dagger2": {"wall_s": 70.0}, "phase2_agg2": {"wall_s": 80.0}}  # fmt: skip
    bc = next(s.cfg for s in st if s.name == "phase2_bc")
    got = pipeline.equal_minutes(bc, st, done)
    assert got.loop.max_minutes == pytest.approx(300.0 / 60)  # collection and training of both rounds
    # No timing in the logs: steps at the rounds' steps per wall second (2 x 4000 in 170 s) over 300 s.
    assert got.loop.steps == round(8000 * 300 / 170) and got.data == bc.data and got.init_from == bc.init_from
    # With the logs' timing: the steady rate (100 steps/s after 10 s of compiling) fills the 300 s less
    # one stage's overhead (90 - 4000/100 = 50 s and 80 - 40 = 40 s: 45 s on average).
    for r in (1, 2):
        run = tmp_path / f"phase2_agg{r}"
        run.mkdir()
        rows = [{"step": 100 * k, "wall_s": 10.0 + k, "finite": True} for k in range(1, 41)]
        (run / "metrics.jsonl").write_text("".join(json.dumps(x) + "\n" for x in rows))
    got = pipeline.equal_minutes(bc, st, done)
    assert got.loop.steps == round(100 * (300 - 45)) and got.loop.max_minutes == pytest.approx(5.0)


def test_every_stage_is_checked_before_the_first_runs(tmp_path, monkeypatch):
    import jax

    cfg = dataclasses.replace(QUICK, root=str(tmp_path / "q"))
    monkeypatch.setattr(jax, "device_count", lambda: 3)  # no stage's batch divides over 3 devices
    with pytest.raises(cli.ConfigError, match="vae: batch_size=4 is not divisible by the 3 devices"):
        pipeline.main(cfg)
    monkeypatch.setattr(jax, "local_device_count", lambda: 3)
    with pytest.raises(cli.ConfigError, match="generate: worlds=8 is not divisible"):
        pipeline.main(cfg)
    monkeypatch.undo()
    with pytest.raises(cli.ConfigError, match="--model='nope'"):
        pipeline.main(dataclasses.replace(cfg, model="nope"))
    assert not (tmp_path / "q").exists()  # nothing was generated or trained


def test_time_box_stops_a_stage():
    with pytest.raises(pipeline.StageTimeout, match="slow ran past its 0.05 s time box"):
        with pipeline._time_box("slow", 0.05):
            time.sleep(2)
    with pipeline._time_box("fast", 5):
        pass


def test_help_runs():
    out = subprocess.run([sys.executable, "-m", "train.pipeline", "--help"], capture_output=True, text=True,
                         timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "--phase2.minutes" in out.stdout and "quick" in out.stdout
