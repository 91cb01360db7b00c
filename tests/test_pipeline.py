"""train.pipeline: the stages it plans, their paths and time boxes, the checks before the first stage."""

import dataclasses
import json
import os
import subprocess
import sys
import time

import pytest

from fpjax.base import cli
from train import budget, phase2, pipeline

QUICK = pipeline.PRESETS["quick"]


def _stages(cfg):
    return {st.name: st for st in pipeline.plan(cfg)}


def test_quick_plans_every_stage_on_one_set_of_paths(tmp_path):
    cfg = dataclasses.replace(QUICK, root=str(tmp_path))
    st = _stages(cfg)
    assert list(st) == ["generate", "frames", "vae", "distill", "latents", "phase1", "phase2", "dagger1",
                        "latents_agg1", "phase2_agg1", "choose", "phase2_bc", "evaluate"]  # fmt: skip
    gen, frames, vae, enc, lat, p1, p2, agg, lat_agg, p2_agg, choose, bc, ev = (st[n].cfg for n in st)
    # The frames stage decodes exactly the VAE's data, before the VAE's time box starts.
    assert frames == vae.data
    # The latents stages encode exactly the next training stage's data, which then finds them cached.
    assert lat == p1 and lat_agg == p2_agg
    # The choice flies the runs on validation scenes only, never the test grid's.
    assert choose.scene_set == "val" and ev.scene_set == "test"
    assert choose.planners == ("flowpilot", "depth_frozen")  # the choice picks the sampler too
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
    assert list(more)[12:] == ["action_only", "evaluate", "envs.bench", "envs.bench_writer", "train.bench",
                               "export.bench"]  # fmt: skip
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
    assert boxes == {"generate": 420, "generate_rich": 420, "frames": 600, "vae": 600, "distill": 300,
                     "latents": 600, "phase1": 900, "phase2": 900,
                     "dagger1": 300, "latents_agg1": 600, "phase2_agg1": 600,
                     "dagger2": 300, "latents_agg2": 600, "phase2_agg2": 600,
                     "choose": 600, "phase2_bc": 1800, "action_only": 900 + 900 + 600 + 600,
                     "evaluate": 600, "evaluate_rich": 600}  # fmt: skip
    assert st["action_only"].cfg.loop.max_minutes == 2.5 + 5.0 + 1.5 + 1.5  # the full model's minutes
    minutes = {n: st[n].cfg.loop.max_minutes for n in ("vae", "phase1", "phase2")}
    assert minutes == {"vae": 3.5, "phase1": 2.5, "phase2": 5.0}
    p2 = st["phase2"].cfg
    assert (p2.loop.steps, p2.loop.batch_size, p2.loop.compute_dtype) == (16000, 128, "bfloat16")
    assert p2.optim.warmup_steps == 300 and p2.model.d_video == st["phase1"].cfg.model.d_video
    # Under --minutes the caps refit each schedule; the warmup shrinks with it (the quick preset,
    # no --minutes, keeps train.phase2's own optimizer so the two resume each other's runs).
    assert {s.cfg.optim.warmup_frac for s in st.values() if hasattr(s.cfg, "optim")} == {0.1}


def test_cpu_preset_budgets_every_training_stage_and_has_no_wall_limits(tmp_path):
    cfg = dataclasses.replace(pipeline.PRESETS["cpu"], root=str(tmp_path))
    stages = pipeline.plan(cfg)
    st = {s.name: s for s in stages}
    assert "phase2_bc" not in st and st["evaluate"].cfg.sensing == ("ideal", "realistic")
    assert not any(s.timeout_s for s in stages)  # a CPU's speed varies: the budget's caps end stages
    spend = pipeline.recipe_budget(cfg, stages)  # raises where the hour cannot hold the stages
    rounds = {"phase2_agg1", "phase2_agg2", "phase2_agg3"}
    assert set(spend.boxes) == {"vae", "distill", "phase1", "phase2", *rounds}
    # float32 on a CPU (bf16 matmuls are emulated there), the small WAM on the tiny VAE's latents
    p2 = st["phase2"].cfg
    assert p2.loop.compute_dtype == "float32" and p2.model.d_video == 128 and p2.loop.batch_size == 16
    assert st["generate"].cfg.worlds == 64 and st["evaluate"].cfg.trials == 25


def test_the_sensing_limited_teacher_labels_every_level_and_round_and_is_flown(tmp_path):
    cfg = dataclasses.replace(pipeline.PRESETS["gpu"], root=str(tmp_path), expert_sensing_limited=True)
    st = _stages(cfg)
    teachers = [st[n].cfg.expert for n in ("generate", "generate_rich", "dagger1", "dagger2")]
    assert all(t.sensing_limited for t in teachers) and "expert_fov" in st["evaluate"].cfg.planners
    plain = _stages(dataclasses.replace(cfg, expert_sensing_limited=False))
    assert (
        not plain["generate"].cfg.expert.sensing_limited and not plain["dagger1"].cfg.expert.sensing_limited
    )
    assert "expert_fov" not in plain["evaluate"].cfg.planners
    # Rounds from the second on fly their own commanded speeds (biased high), the base data and the
    # first round the env's 3-8 m/s; the rounds' env configs (compiled into their program) are one.
    assert plain["generate"].cfg.env.speed_range == (3.0, 8.0)
    assert [plain[n].cfg.speed_range for n in ("dagger1", "dagger2")] == [None, (5.0, 9.0)]
    assert plain["dagger1"].cfg.env == plain["dagger2"].cfg.env
    slow = _stages(dataclasses.replace(cfg, dagger_speed_range=(3.0, 4.0), dagger_speed_from=1))
    assert [slow[n].cfg.speed_range for n in ("dagger1", "dagger2")] == [(3.0, 4.0)] * 2
    with pytest.raises(ValueError, match="speed_range"):
        _stages(dataclasses.replace(cfg, dagger_speed_range=(6.0, 4.0)))
    assert "flowpilot_ranked" not in plain["evaluate"].cfg.planners
    ranked = _stages(dataclasses.replace(cfg, eval_ranked=True))["evaluate"].cfg
    assert (
        "flowpilot_ranked" in ranked.planners and ranked.flowpilot_run == plain["evaluate"].cfg.flowpilot_run
    )


def test_recovery_data_reach_every_generated_level(tmp_path):
    cfg = dataclasses.replace(pipeline.PRESETS["gpu"], root=str(tmp_path), recovery_fraction=0.5)
    st = _stages(cfg)
    assert st["generate"].cfg.perturb.fraction == 0.5 and st["generate_rich"].cfg.perturb.fraction == 0.5
    assert not _stages(dataclasses.replace(cfg, recovery_fraction=0.0))["generate"].cfg.perturb.on
    with pytest.raises(ValueError, match="PerturbConfig.fraction"):
        _stages(dataclasses.replace(cfg, recovery_fraction=2.0))


def test_a_validation_tie_goes_to_the_lower_action_loss(tmp_path, monkeypatch):
    from train import evaluate

    runs = [str(tmp_path / n) for n in ("phase2", "phase2_agg1", "phase2_agg2")]
    for run, loss in zip(runs, (0.017, 0.060, None), strict=True):
        os.makedirs(run)
        with open(os.path.join(run, "summary.json"), "w") as f:
            json.dump({} if loss is None else {"val_loss_action": loss}, f)
    rates = {runs[0]: 0.0, runs[1]: 0.0, runs[2]: 0.0}
    monkeypatch.setattr(evaluate, "success_by_mode", lambda c, cfg, modes: {m: dict(rates) for m in modes})
    joint = evaluate.EvalConfig(planners=("flowpilot",))  # the choice without the sampler
    assert pipeline._chooser(runs)(joint)["chosen"] == runs[0]  # tie: the lowest loss, not the latest
    rates[runs[2]] = 0.1
    out = pipeline._chooser(runs)(joint)
    assert out["chosen"] == runs[2] and out["val_loss_action"][runs[2]] == float("inf")  # success first
    assert out["sample_mode"] == "full" and list(out["val_success_by_mode"]) == ["full"]
    assert json.load(open(tmp_path / "choose.json"))["chosen"] == runs[2]
    # Both samplers: the better (run, sampler) pair on validation wins; a tie goes to depth-frozen.
    both = evaluate.EvalConfig(planners=("flowpilot", "depth_frozen"))
    frozen = {runs[0]: 0.3, runs[1]: 0.0, runs[2]: 0.1}
    by_mode = {"full": rates, "frozen": frozen}
    monkeypatch.setattr(
        evaluate, "success_by_mode", lambda c, cfg, modes: {m: dict(by_mode[m]) for m in modes}
    )
    out = pipeline._chooser(runs)(both)
    assert (out["chosen"], out["sample_mode"]) == (runs[0], "frozen") and out["val_success"] == rates
    frozen[runs[0]] = 0.0  # runs[2] ties with itself across samplers
    assert (pipeline._chooser(runs)(both)["chosen"], pipeline._chooser(runs)(both)["sample_mode"]) == (
        runs[2], "frozen")  # fmt: skip


def test_the_grid_and_the_export_fly_the_chosen_sampler(tmp_path):
    cfg = dataclasses.replace(pipeline.PRESETS["cpu"], root=str(tmp_path))
    stages = pipeline.plan(cfg)
    ev = next(st for st in stages if st.name == "evaluate")
    run = str(tmp_path / "phase2_agg2")
    got = pipeline.at_start(ev, stages, {}, {"chosen": run, "sample_mode": "frozen"}, None).cfg
    assert (got.flowpilot_run, got.sample_mode) == (run, "frozen")
    assert got.planners[:3] == ("flowpilot", "flowpilot_joint", "depth_frozen")  # the ablation's row
    older = pipeline.at_start(ev, stages, {}, {"chosen": run}, None).cfg  # an older run: no sampler
    assert older.sample_mode == "full" and "flowpilot_joint" not in older.planners
    p2 = next(st.cfg for st in stages if st.name == "phase2")
    lines = pipeline.next_steps(p2, quick=False, distill_run="d", mode="frozen")
    assert "--sample_mode=frozen" in lines[0] and "--mode=frozen" in lines[1]
    assert "-mode=" not in " ".join(pipeline.next_steps(p2, quick=False, distill_run="d"))


def test_the_ablation_gets_the_rounds_measured_minutes(tmp_path):
    st = pipeline.plan(dataclasses.replace(pipeline.PRESETS["gpu"], root=str(tmp_path)))
    done = {"phase2": {"wall_s": 999.0}, "dagger1": {"wall_s": 60.0}, "phase2_agg1": {"wall_s": 90.0},
            "dagger2": {"wall_s": 70.0}, "phase2_agg2": {"wall_s": 80.0}}  # fmt: skip
    bc = next(s.cfg for s in st if s.name == "phase2_bc")
    got = budget.equal_minutes(bc, st, done)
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
    got = budget.equal_minutes(bc, st, done)
    assert got.loop.steps == round(100 * (300 - 45)) and got.loop.max_minutes == pytest.approx(5.0)


def test_the_budget_divides_what_is_left_among_the_training_stages_ahead(tmp_path):
    clock = [0.0]
    boxes = {"a": budget.TrainBox(steps=100, batch_size=8, minutes=1.0, timeout_s=60),
             "b": budget.TrainBox(steps=300, batch_size=8, minutes=3.0)}  # fmt: skip
    order = ["gen", "a", "collect", "b", "eval"]
    path = str(tmp_path / "budget.json")
    spend = budget.Budget(10.0, boxes, {"collect": 60.0, "eval": 120.0}, path, clock=lambda: clock[0])
    clock[0] = 60.0  # generation took a minute: 600 - 60 - 180 reserved = 360 s for a (1/4) and b (3/4)
    a = spend.allot("a", order, {"gen": {}})
    assert a["minutes"] == pytest.approx(1.5) and a["timeout_s"] == pytest.approx(90 + budget.STAGE_MARGIN_S)
    assert a["steps"] == 100 * 1.5 * budget.HEADROOM  # an upper bound: the cap ends the stage
    clock[0] = 60.0 + 60.0 + 30.0  # a ended 30 s early, the collection took its minute: b gets the rest
    b = spend.allot("b", order, {"gen": {}, "a": {}, "collect": {}})
    assert b["minutes"] == pytest.approx((600 - 150 - 120) / 60) and b["timeout_s"] == 0.0
    # A rerun resumes with the allotments made, whatever its own clock says.
    again = budget.Budget(10.0, boxes, {"collect": 60.0, "eval": 120.0}, path, clock=lambda: 0.0)
    assert again.allot("a", order, {}) == a and json.load(open(path)) == {"a": a, "b": b}
    # A run interrupted after a's allotment (60 s in): its rerun counts on from there, so b gets what
    # the recipe has left, not a fresh budget. The rerun's own clock starts at 0 and reads 30 s.
    path2 = str(tmp_path / "b2" / "budget.json")
    os.makedirs(os.path.dirname(path2))
    first = budget.Budget(10.0, boxes, {"collect": 60.0, "eval": 120.0}, path2, clock=lambda: 60.0)
    first.t0 = 0.0  # started at 0, allots a at 60 s, then the process dies
    first.allot("a", order, {"gen": {}})
    rerun_clock = [0.0]
    rerun = budget.Budget(10.0, boxes, {"collect": 60.0, "eval": 120.0}, path2, clock=lambda: rerun_clock[0])
    rerun_clock[0] = 30.0
    b2 = rerun.allot("b", order, {"gen": {}, "a": {}, "collect": {}})
    assert rerun.spent_s() == pytest.approx(90.0)
    assert b2["minutes"] == pytest.approx((600 - 90 - 120) / 60)
    # A budget that the reserved stages alone exceed, or a stage without a share, is refused.
    with pytest.raises(ValueError, match=r"--minutes=3 leaves nothing to train"):
        budget.Budget(3.0, boxes, {"collect": 60.0, "eval": 120.0}, path)
    with pytest.raises(ValueError, match="b has minutes=0"):
        budget.Budget(10.0, {**boxes, "b": budget.TrainBox(steps=1, batch_size=8)}, {}, path)


def test_the_gpu_preset_spends_its_minutes_on_the_training_stages(tmp_path):
    cfg = dataclasses.replace(pipeline.PRESETS["gpu"], root=str(tmp_path))
    assert cfg.minutes == 24.0 and QUICK.minutes == 0.0  # a CPU's quick run keeps its step counts
    stages = pipeline.plan(cfg)
    spend = pipeline.recipe_budget(cfg, stages)
    assert set(spend.boxes) == {"vae", "distill", "phase1", "phase2", "phase2_agg1", "phase2_agg2"}
    # Each round's collection and its latent encoding are reserved, not taken from its training's share.
    assert spend.reserve_s == {"dagger1": 228.0, "dagger2": 228.0, "latents_agg1": 150.0,
                               "latents_agg2": 150.0, "evaluate": 300.0}  # fmt: skip
    st = {s.name: s for s in stages}
    vae = pipeline.at_start(st["vae"], stages, {"generate": {"wall_s": 0.0}}, {}, spend)
    # 24 min less 17.6 reserved, shared by weight: the VAE's 3.5 of 3.5 + 1.5 + 2.5 + 5 + 1.5 + 1.5 minutes.
    assert vae.cfg.loop.max_minutes == pytest.approx((24 - 1056 / 60) * 3.5 / 15.5, abs=0.01)
    assert vae.cfg.loop.steps > st["vae"].cfg.loop.steps and vae.cfg.optim == st["vae"].cfg.optim
    assert vae.timeout_s == pytest.approx(60 * vae.cfg.loop.max_minutes + budget.STAGE_MARGIN_S, abs=0.1)
    gen = pipeline.at_start(st["generate"], stages, {}, {}, spend)
    assert gen == st["generate"]  # fixed stages keep their configs
    with pytest.raises(cli.ConfigError, match="--minutes=5 leaves nothing"):
        pipeline.recipe_budget(dataclasses.replace(cfg, minutes=5.0), stages)


def test_the_gpu_small_preset_reserves_each_training_stages_overhead(tmp_path):
    cfg = dataclasses.replace(pipeline.PRESETS["gpu_small"], root=str(tmp_path))
    stages = pipeline.plan(cfg)
    spend = pipeline.recipe_budget(cfg, stages)
    trains = {"vae", "distill", "phase1", "phase2", "phase2_agg1", "phase2_agg2"}
    assert set(spend.boxes) == trains
    assert {n: spend.reserve_s[n] for n in trains} == dict.fromkeys(
        trains, cfg.train_overhead_s
    ) and cfg.train_overhead_s > 0
    st = {s.name: s for s in stages}
    vae = pipeline.at_start(st["vae"], stages, {"generate": {"wall_s": 0.0}}, {}, spend)
    # The VAE's share: the minutes less every reserve (its own overhead and the later stages'), by weight.
    left = 60 * cfg.minutes - sum(spend.reserve_s.values())
    weights = sum(b.minutes for b in spend.boxes.values())
    assert 60 * vae.cfg.loop.max_minutes == pytest.approx(left * cfg.vae.minutes / weights, abs=0.5)
    # Without it nothing is held back for the training stages, and the VAE's share grows by its part.
    loose = dataclasses.replace(cfg, train_overhead_s=0.0, root=str(tmp_path / "loose"))
    stages0 = pipeline.plan(loose)
    spend0 = pipeline.recipe_budget(loose, stages0)
    assert not set(spend0.reserve_s) & trains
    vae0 = pipeline.at_start(
        {s.name: s for s in stages0}["vae"], stages0, {"generate": {"wall_s": 0.0}}, {}, spend0
    )
    more = 6 * cfg.train_overhead_s * cfg.vae.minutes / weights
    assert 60 * (vae0.cfg.loop.max_minutes - vae.cfg.loop.max_minutes) == pytest.approx(more, abs=0.5)
    # A round's steps only bound it: at the H100's measured 330 steps/s its time cap ends it first.
    before = {
        s.name: {"status": "ok", "wall_s": 0.0}
        for s in stages[: [s.name for s in stages].index("phase2_agg2")]
    }
    agg = pipeline.at_start(st["phase2_agg2"], stages, before, {}, spend)
    assert agg.cfg.loop.steps / (60 * agg.cfg.loop.max_minutes) > 330


def test_action_only_gets_the_full_models_steps_and_minutes(tmp_path, monkeypatch):
    cfg = dataclasses.replace(pipeline.PRESETS["gpu"], root=str(tmp_path), with_action_only=True)
    stages = pipeline.plan(cfg)
    reached = {"phase1": 700, "phase2": 2000, "phase2_agg1": 500, "phase2_agg2": 400, "phase2_bc": 999}
    by_dir = {os.path.join(str(tmp_path), n): k for n, k in reached.items()}
    monkeypatch.setattr(budget.checkpoint, "latest_step", lambda run_dir: by_dir[str(run_dir)])
    done = {n: {"status": "ok", "wall_s": 60.0} for n in ["generate", "vae", "distill", *reached]}
    st = {s.name: s for s in stages}
    ao = pipeline.at_start(st["action_only"], stages, done, {}, None)
    assert ao.cfg.loop.steps == 700 + 2000 + 500 + 400  # not the ablation's, not the VAE's
    assert ao.cfg.loop.max_minutes == pytest.approx(4.0) and not ao.cfg.model.video
    assert ao.timeout_s == st["action_only"].timeout_s  # its own limit already exceeds 4 min


def test_level_one_data_join_every_training_stage(tmp_path):
    st = _stages(dataclasses.replace(QUICK, root=str(tmp_path), level1_segments=2))
    l1 = st["generate_l1"].cfg
    assert list(st)[:4] == ["generate", "generate_l1", "frames", "vae"]
    assert (l1.level, l1.stereo, l1.segments) == (1, True, 2)
    assert l1.out_dir == str(tmp_path / "data_l1") and l1.d455.threads == 0  # every host core matches
    for name in ("vae", "distill", "phase1", "phase2", "phase2_agg1", "phase2_bc"):
        assert st[name].cfg.data.photoreal == (l1.out_dir,), name
    assert "generate_l1" not in _stages(dataclasses.replace(QUICK, root=str(tmp_path)))


def test_rich_forests_join_the_base_data_and_get_their_own_grid(tmp_path):
    cfg = dataclasses.replace(QUICK, root=str(tmp_path), rich_segments=1, rich_worlds=4, eval_rich=True,
                              level1_segments=1)  # fmt: skip
    st = _stages(cfg)
    rich, l1 = st["generate_rich"].cfg, st["generate_l1"].cfg
    assert rich.env.world.rich and rich.worlds == 4 and rich.seed != st["generate"].cfg.seed
    assert l1.env.world.rich and not st["generate"].cfg.env.world.rich  # the pyramid's middle level
    for name in ("vae", "phase1", "phase2", "phase2_agg1", "phase2_bc"):
        assert rich.out_dir in st[name].cfg.data.sim, name
    ev, ev_rich = st["evaluate"].cfg, st["evaluate_rich"].cfg
    assert (ev.scene, ev_rich.scene) == ("plain", "rich") and ev_rich.planners == ev.planners
    assert ev_rich.out_dir == str(tmp_path / "eval_rich") and not st["evaluate_rich"].required
    plain = _stages(dataclasses.replace(cfg, level1_scene="plain"))["generate_l1"].cfg
    assert not plain.env.world.rich
    with pytest.raises(cli.ConfigError, match="level1_scene='moon'"):
        _stages(dataclasses.replace(cfg, level1_scene="moon"))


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


def test_a_rerun_keeps_finished_stages_and_redoes_the_rest(tmp_path, monkeypatch):
    cfg = dataclasses.replace(QUICK, root=str(tmp_path))
    ran, fail = [], {"phase1"}  # the first run is cut short in Phase 1
    real_plan = pipeline.plan

    def stand_in(st):
        def run(c):
            ran.append(st.name)
            if st.name in fail:
                raise pipeline.StageTimeout(f"{st.name} ran past its time box")
            return {"chosen": c.flowpilot_run, "val_success": {}} if st.name == "choose" else {}

        return st._replace(run=run)

    monkeypatch.setattr(pipeline, "plan", lambda c: [stand_in(st) for st in real_plan(c)])
    with pytest.raises(pipeline.StageTimeout):
        pipeline.main(cfg)
    assert ran == ["generate", "frames", "vae", "distill", "latents", "phase1"]
    ran.clear(), fail.clear()
    summary = pipeline.main(cfg)  # resumes at Phase 1: the finished stages are kept, not trained on
    assert ran == ["phase1", "phase2", "dagger1", "latents_agg1", "phase2_agg1", "choose", "phase2_bc",
                   "evaluate"]  # fmt: skip
    assert summary["stages"]["vae"]["earlier_run"] and "earlier_run" not in summary["stages"]["phase1"]
    ran.clear()
    pipeline.main(cfg)
    assert ran == []  # everything finished
    # A stage whose config changed runs again (here the grid's trials); so does one whose record is gone.
    os.remove(tmp_path / pipeline.RECORDS_DIR / "vae.json")
    ran.clear()
    pipeline.main(dataclasses.replace(cfg, trials=3))
    assert ran == ["vae", "evaluate"]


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


def test_compile_cache_keeps_compiled_programs_under_the_root(tmp_path):
    """--compile_cache: a fresh process's compiles land in root/jax_cache, and a second process running
    the same program loads it from there (JAX counts the hit)."""
    code = f"""
import dataclasses, jax, jax.numpy as jnp
from jax._src import monitoring
from train import pipeline
hits = []
monitoring.register_event_listener(lambda name, **kw: name.endswith("cache_hits") and hits.append(name))
cfg = dataclasses.replace(pipeline.PRESETS["gpu"], root={str(tmp_path)!r})
print(pipeline.use_compile_cache(cfg))
jax.jit(lambda x: jnp.sin(x) @ x.T)(jnp.ones((64, 64))).block_until_ready()
print(len(hits))
"""
    env = {**os.environ, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0", "JAX_PLATFORMS": "cpu"}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    runs = [subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
            for _ in range(2)]  # fmt: skip
    (where, first_hits), (_, second_hits) = (r.stdout.split() for r in runs)
    assert where == str(tmp_path / "jax_cache") and os.listdir(where)
    assert int(first_hits) == 0 and int(second_hits) >= 1
    off = dataclasses.replace(pipeline.PRESETS["gpu"], root=str(tmp_path), compile_cache=False)
    assert pipeline.use_compile_cache(off) is None and QUICK.compile_cache is False
