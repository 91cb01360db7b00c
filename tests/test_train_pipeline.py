"""train.vae -> train.phase1 -> train.phase2 -> train.policy on tiny configs and a tiny shard set."""

import copy
import dataclasses
import json
import os

import jax
import numpy as np
import pytest

from envs import forest
from fpjax import bernstein as bz
from fpjax import model as M
from fpjax import optim
from fpjax.base import cli, mcap_shards
from fpjax.base import geometry as geo
from train import common, distill, loop, phase1, phase2, vae, wam
from train.policy import Policy
from train.wam import WAMTrainConfig, initial_params


def _write_shards(out_dir, n=24, seed=0):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.5, 6.0, size=(n, 9, 96, 160)).astype(np.float32)
    depth[:, :, :10] = 0.0  # invalid rows, as the sky reads
    sg = np.zeros((n, 25), np.float32)
    sg[:, geo.V0] = rng.normal(size=(n, 3)) * [3, 0.5, 0.2]
    sg[:, geo.Q] = [1, 0, 0, 0]
    sg[:, geo.PG] = [30, 0, 0]
    batch = {
        "depth": depth,
        "state_goal": sg,
        "speed_cmd": rng.uniform(3, 8, n).astype(np.float32),
        "prev_ctrl": rng.normal(size=(n, 8, 3)).astype(np.float32),
        "prev_valid": rng.uniform(size=n) > 0.3,
        "label_free": rng.normal(size=(n, 5, 3)).astype(np.float32),
        "episode_id": np.arange(n, dtype=np.int64),
        "world_id": np.arange(n, dtype=np.int64),
        "level": np.zeros(n, np.int8),
    }
    with mcap_shards.ShardWriter(str(out_dir), n, {"config": {}, "seed": seed, "level": 0}) as w:
        w.add(batch)
    return batch


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipeline")
    _write_shards(root / "data")
    data = common.DataConfig(
        sim=(str(root / "data"),), cache_dir=str(root / "cache"), level_weights=(1, 0, 0)
    )
    tiny_loop = loop.LoopConfig(steps=3, batch_size=4, log_every=1, ckpt_every=3)
    opt = optim.OptimConfig(lr=1e-3, warmup_steps=1)
    tiny_vae = vae.PRESETS["tiny"]
    vae_opt = dataclasses.replace(tiny_vae.optim, warmup_steps=tiny_loop.steps)  # no longer than the run
    vae_cfg = dataclasses.replace(
        tiny_vae, run_dir=str(root / "vae"), data=data, loop=tiny_loop, optim=vae_opt
    )
    vae_summary = vae.main(vae_cfg)
    model = M.PRESETS["tiny"]
    p1 = WAMTrainConfig(run_dir=str(root / "p1"), phase=1, data=data, vae_run=str(root / "vae"),
                        model=model, loop=tiny_loop, optim=opt)  # fmt: skip
    phase1.main(p1)
    p2 = phase2.Phase2Config(
        wam=dataclasses.replace(p1, run_dir=str(root / "p2"), phase=2, init_from=str(root / "p1"))
    )
    p2_summary = phase2.main(p2)
    return root, vae_summary, p2_summary, p1


def test_vae_summary_and_stats(runs):
    root, vae_summary, _, _ = runs
    assert {"vae_future_l1_m", "copy_last_frame_l1_m"} <= set(vae_summary)
    stats = json.load(open(root / "vae" / common.STATS_FILE))
    assert len(stats["mean"]) == vae.PRESETS["tiny"].vae.latent_channels
    assert all(s > 0 for s in stats["std"])


def test_phase2_starts_from_phase1_and_trains_both_losses(runs):
    root, _, p2_summary, p1 = runs
    assert (
        p2_summary["steps"] == 3
        and np.isfinite(p2_summary["loss_action"])
        and np.isfinite(p2_summary["loss_video"])
    )
    logs = [json.loads(x) for x in open(root / "p1" / "metrics.jsonl")]
    assert "loss_action" not in logs[-1] and "loss_video" in logs[-1]
    # Phase 2's initial parameters are Phase 1's EMA weights: check one video-stream leaf that
    # both runs saved, through the config the checkpoint carries.
    params1, cfg1 = common.latest_params(str(root / "p1"), M.init(jax.random.key(0), p1.model))
    assert cli.from_dict(WAMTrainConfig, cfg1).phase == 1
    fresh = M.init(jax.random.key(p1.loop.seed), p1.model)
    init2 = initial_params(dataclasses.replace(p1, phase=2, init_from=str(root / "p1")))
    for a, b in zip(jax.tree.leaves(init2), jax.tree.leaves(params1), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert any(not np.array_equal(np.asarray(b), np.asarray(c)) for b, c in
               zip(jax.tree.leaves(params1), jax.tree.leaves(fresh), strict=True))  # fmt: skip


@pytest.mark.parametrize("mode", ["full", "frozen"])
def test_policy_plans_from_a_checkpoint(runs, mode):
    root = runs[0]
    pol = Policy(str(root / "p2"), mode=mode)
    rng = np.random.default_rng(1)
    B = 3
    sg = np.zeros((B, 25), np.float32)
    sg[:, geo.V0] = rng.normal(size=(B, 3))
    sg[:, geo.A0] = rng.normal(size=(B, 3))
    sg[:, geo.Q] = [1, 0, 0, 0]
    depth = rng.uniform(0, 6, (B, 96, 160)).astype(np.float32)
    speed, prev = np.full(B, 5.0, np.float32), np.zeros((B, 8, 3), np.float32)
    out = pol.plan(jax.random.key(0), depth, sg, speed, prev, np.zeros(B, bool))
    ctrl = np.asarray(out["ctrl"])
    assert ctrl.shape == (B, 8, 3) and np.all(np.isfinite(ctrl))
    np.testing.assert_allclose(np.asarray(bz.velocity(ctrl, 0.0)), sg[:, geo.V0], atol=1e-4)
    np.testing.assert_allclose(np.asarray(bz.acceleration(ctrl, 0.0)), sg[:, geo.A0], atol=1e-3)
    frames = np.asarray(
        pol.decode_future(pol.cond_latent(np.ones((1, 96, 160), np.float32)), out["future_latent"][:1])
    )
    assert frames.shape == (1, 9, 96, 160)


def test_distilled_encoder_regresses_the_vae_latent(runs):
    root, _, _, p1 = runs
    cfg = dataclasses.replace(
        distill.PRESETS["quick"], run_dir=str(root / "distill"), data=p1.data, vae_run=str(root / "vae"),
        loop=loop.LoopConfig(steps=30, batch_size=4, log_every=10, ckpt_every=30),
        optim=optim.OptimConfig(lr=3e-3, warmup_steps=2),
    )  # fmt: skip
    summary = distill.main(cfg)
    # Trained, the regression beats predicting the mean (the standardised targets' variance).
    assert summary["val_mse_standardised"] < summary["target_variance"]
    assert summary["distilled_encoder_ms"] > 0 and summary["vae_encoder_ms"] > 0
    pol = Policy(str(root / "p2"), distill_run=str(root / "distill"))
    z = np.asarray(pol.cond_latent(np.ones((2, 96, 160), np.float32)))
    assert z.shape == (2, *p1.model.latent_hw, p1.model.latent_channels) and np.all(np.isfinite(z))


def test_missing_vae_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="vae_run"):
        phase1.main(WAMTrainConfig(run_dir=str(tmp_path / "x"), phase=1))
    with pytest.raises(ValueError, match="phase"):
        WAMTrainConfig(phase=3)


@pytest.mark.slow
def test_evaluate_grid_compiles_each_planner_once_and_writes_results(runs, tmp_path, monkeypatch):
    from train import evaluate

    root = runs[0]
    cfg = evaluate.EvalConfig(
        flowpilot_run=str(root / "p2"), planners=("flowpilot",), speeds=(5.0,), sparsities=(10.0, 15.0),
        trials=2, max_time_s=0.5, indoor=False, figures=False, latency_runs=1, out_dir=str(tmp_path / "eval"),
        generalisation=(),
    )  # fmt: skip
    # Both sparsities share array shapes (trees padded to the densest cell's count) ...
    e10, e15 = (evaluate.forest_env(cfg, f) for f in evaluate.forests(cfg))
    assert e15.world.n_trees == e10.world.n_trees == forest.WorldConfig(sparsity=10.0).n_target
    assert e15.world.n_target < e10.world.n_target  # ... but stay different forests
    flyers = []

    class Spy(evaluate.Flyer):
        def __init__(self, c):
            super().__init__(c)
            flyers.append(self)

    monkeypatch.setattr(evaluate, "Flyer", Spy)
    results = evaluate.main(cfg)
    # ... so one compiled closed loop flew the whole grid, in one batch.
    (fly,) = flyers
    assert len(fly._fns) == 1 and set(fly.compile_s) == {"flowpilot"}
    state, speeds = evaluate.grid_states(cfg)
    assert state.world.trees_Nx3.shape[0] == speeds.shape[0] == 4  # 2 sparsities x 2 trials x 1 speed
    n_trees = np.asarray(state.world.tree_valid_N).sum(1)
    assert n_trees[:2].min() > n_trees[2:].max()  # sparsity-major: the denser forests first
    saved = json.load(open(tmp_path / "eval" / "results.json"))
    for s in ("10", "15"):
        pooled = saved["grid"]["flowpilot"][s]["pooled"]
        assert 0.0 <= pooled["success_rate"] <= 1.0 and pooled["episodes"] == 2
        outcomes = saved["episodes"]["grid"][s]["success"]["flowpilot"]  # per episode, for paired tests
        assert len(outcomes) == 2 and outcomes.count("1") == round(2 * pooled["success_rate"])
    assert set(results["latency_ms"]) == {"flowpilot"} and results["latency_ms"]["flowpilot"] > 0
    assert "| Success rate |" in open(tmp_path / "eval" / "table.md").read()


def test_latent_cache_gives_the_encoders_numbers_and_is_reused(runs, tmp_path):
    from train import latent_cache

    root, _, _, p1 = runs
    frozen = common.FrozenVAE(str(root / "vae"))
    ds = common.build_dataset(p1.data, 4, 0)
    (path,) = latent_cache.cache_files(ds, frozen, p1.data.cache_dir)  # one per input file
    assert os.path.isfile(path)  # the training runs of the fixture built it
    mtime = os.stat(path).st_mtime_ns
    lat = latent_cache.build(ds, frozen, p1.data.cache_dir)
    assert os.stat(path).st_mtime_ns == mtime and len(lat) == len(ds)  # reused, not rebuilt
    cached = latent_cache.LatentBatches(ds, lat).batch_at(5)
    direct = ds.batch_at(5)
    for k in ("state_goal", "speed_cmd", "prev_ctrl", "prev_valid", "label_free"):
        np.testing.assert_array_equal(cached[k], direct[k])
    want = common.encode_clip(frozen.params, frozen.cfg, frozen.stats, direct["depth"])
    np.testing.assert_allclose(cached[latent_cache.LATENT_KEY], np.asarray(want), atol=2e-5, rtol=1e-5)
    # The model's inputs agree whichever path made them.
    a = wam.model_batch(frozen, frozen.params, cached)
    b = wam.model_batch(frozen, frozen.params, direct)
    for k in ("cond_latent", "future_latent"):
        np.testing.assert_allclose(np.asarray(a[k]), np.asarray(b[k]), atol=2e-5, rtol=1e-5)
    # A different VAE checkpoint gets a different file; how the convolutions run does not.
    later = copy.copy(frozen)
    later.step = frozen.step + 1
    assert latent_cache.cache_files(ds, later, p1.data.cache_dir) != [path]
    native = copy.copy(frozen)
    native.cfg = dataclasses.replace(frozen.cfg, conv3d="native")
    assert latent_cache.cache_files(ds, native, p1.data.cache_dir) == [path]
    # A dataset that grows by a file (an aggregation round's shards) encodes only that file.
    extra = tmp_path / "agg"
    extra.mkdir()
    _write_shards(extra, n=6, seed=3)
    grown_cfg = dataclasses.replace(p1.data, sim=(str(root / "data"), str(extra)))
    grown = common.build_dataset(grown_cfg, 4, 0)
    paths = latent_cache.cache_files(grown, frozen, p1.data.cache_dir)
    assert paths[0] == path and not os.path.exists(paths[1])
    table = latent_cache.build(grown, frozen, p1.data.cache_dir)
    assert os.stat(path).st_mtime_ns == mtime and os.path.isfile(paths[1])
    assert len(table) == len(ds) + 6 == len(grown)
    rows = np.array([len(grown) - 1, 0, len(ds), 3])  # both files, out of order
    want = common.encode_clip(frozen.params, frozen.cfg, frozen.stats, grown.gather(rows)["depth"])
    np.testing.assert_allclose(table[rows], np.asarray(want), atol=2e-5, rtol=1e-5)


@pytest.mark.slow  # compiles the policy, the expert and the branches in one chunk: ~1 min on 2 cores
def test_dagger_round_writes_shards_training_reads_and_resumes(runs, tmp_path):
    from envs import env as envlib
    from envs import generate
    from train import dagger, data

    root = runs[0]
    world = forest.WorldConfig(sparsity=12.0, length=24.0, width=10.0, route_length=20.0)
    cfg = dagger.DaggerConfig(
        policy_run=str(root / "p2"), out_dir=str(tmp_path / "agg"), round=3, beta=0.5, worlds=2,
        samples_per_segment=3, chunk_samples=2, sample_every=2,
        env=envlib.EnvConfig(world=world, auto_reset=True, speed_range=(3.0, 5.0)),
    )  # fmt: skip
    summary = dagger.main(cfg)
    assert summary["samples"] + summary["dropped_infeasible"] == 2 * 3
    assert summary["flight_hours"] == pytest.approx(2 * 3 * 2 * 0.1 / 3600)
    assert 0.0 <= summary["expert_fraction"] <= 1.0
    (shard,) = mcap_shards.list_complete_shards(cfg.out_dir)
    pcfg = data.PyramidConfig(sources=(data.Source((cfg.out_dir,), 0),), level_weights=(1, 0, 0),
                              cache_dir=str(tmp_path / "cache"))  # fmt: skip
    ds = data.PyramidDataset(pcfg, batch_size=2)
    rows = ds.gather(np.arange(len(ds)))
    assert len(ds) == summary["samples"] > 0
    ids = rows["world_id"]
    assert np.all(ids >> 62 == 1) and np.all((ids >> 54) & 0xFF == 3)  # apart from envs.generate's ids
    np.testing.assert_array_equal(rows["episode_id"], ids)
    assert np.all(np.isfinite(rows["depth"])) and rows["depth"].shape[1:] == (9, 96, 160)
    assert (rows["depth"][:, 1:] != rows["depth"][:, :1]).any()  # the future is not the present
    again = dagger.main(cfg)  # a rerun finds its segment written and adds nothing
    assert again["samples"] == 0 and mcap_shards.list_complete_shards(cfg.out_dir) == [shard]
    with pytest.raises(generate.OutDirMismatch, match="beta"):
        dagger.main(dataclasses.replace(cfg, beta=0.25))
    # Two writer processes: the same flights (same seed) in two shards, world slot b's in shard b % 2.
    two = dataclasses.replace(cfg, out_dir=str(tmp_path / "agg2"), write_procs=2)
    assert dagger.main(two)["samples"] == summary["samples"]
    shards = mcap_shards.list_complete_shards(two.out_dir)
    assert [mcap_shards.shard_index_of(p) for p in shards] == [0, 1]
    pcfg2 = dataclasses.replace(pcfg, sources=(data.Source((two.out_dir,), 0),))
    ds2 = data.PyramidDataset(pcfg2, batch_size=2)
    rows2 = ds2.gather(np.arange(len(ds2)))
    order, order2 = (
        np.lexsort((rows["state_goal"][:, 0], ids)),
        np.lexsort((rows2["state_goal"][:, 0], rows2["world_id"])),
    )
    for k in ("world_id", "depth", "state_goal", "speed_cmd", "label_free"):
        np.testing.assert_array_equal(rows2[k][order2], rows[k][order], err_msg=k)
    assert dagger.main(two)["samples"] == 0  # both shards complete: the segment is done


@pytest.mark.slow
def test_success_by_mode_flies_each_run_through_one_compiled_loop_per_mode(runs, monkeypatch):
    from train import evaluate

    root = runs[0]
    flyers = []

    class Spy(evaluate.Flyer):
        def __init__(self, c, p=None):
            super().__init__(c, p)
            flyers.append(self)

    monkeypatch.setattr(evaluate, "Flyer", Spy)
    cfg = evaluate.EvalConfig(scene_set="val", speeds=(5.0,), sparsities=(15.0,), generalisation=(), trials=2,
                              max_time_s=0.5, indoor=False)  # fmt: skip
    p2 = str(root / "p2")
    twin = root / "p2_twin"  # a second run of the same model: the same weights under another name
    if not twin.exists():
        import shutil

        shutil.copytree(root / "p2", twin, ignore=shutil.ignore_patterns(".lock"))
    by_mode = evaluate.success_by_mode([p2, str(twin)], cfg, ("full", "frozen"))
    for rates in by_mode.values():
        assert set(rates) == {p2, str(twin)} and rates[p2] == rates[str(twin)]  # same weights, same scenes
    (fly,) = flyers
    assert len(fly._fns) == 2 and not fly._pending  # one compile per sampler served both runs
    assert by_mode["full"] == evaluate.success_of_runs([p2, str(twin)], cfg)  # the one-mode form


def test_plan_error_from_another_rows_depth_changes_with_the_image_only(runs):
    """plan_error_other_depth_m plans each row from the previous row's depth: equal to full when every
    row holds the same image (same states, same noise), different when the images differ."""
    root, _, p2_summary, p1 = runs
    assert np.isfinite(p2_summary["plan_error_other_depth_m"])
    cfg = dataclasses.replace(p1, phase=2, run_dir=str(root / "p2"))
    params, _ = common.latest_params(cfg.run_dir, M.init(jax.random.key(0), cfg.model))
    # Three steps from AdaLN-zero gates leave the action nearly blind to the image: open the gates.
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.key(1), len(leaves))
    params = jax.tree.unflatten(tree, [x + 0.1 * jax.random.normal(k, x.shape, x.dtype)
                                       for x, k in zip(leaves, keys, strict=True)])  # fmt: skip
    frozen = common.FrozenVAE(cfg.vae_run)
    ds = common.build_dataset(cfg.data, cfg.loop.batch_size, cfg.loop.seed)
    batches = [ds.batch_at(0)]
    same = [dict(b, depth=np.broadcast_to(b["depth"][:1], b["depth"].shape).copy()) for b in batches]
    key = jax.random.key(3)
    err_same = wam.plan_error(params, cfg, frozen, same, key)
    assert err_same["plan_error_other_depth_m"] == pytest.approx(err_same["plan_error_full_m"], rel=1e-5)
    err = wam.plan_error(params, cfg, frozen, batches, key)
    assert abs(err["plan_error_other_depth_m"] - err["plan_error_full_m"]) > 1e-3


def test_evaluate_flies_the_learned_planners_with_the_sampler_it_is_given(runs, monkeypatch):
    """--sample_steps / --sample_shift override every learned planner's Euler grid; 0 keeps the run's."""
    from train import evaluate
    from train import policy as policy_mod

    run = str(runs[0] / "p2")
    own = Policy(run)
    names = ("flowpilot", "depth_frozen", "flowpilot_bc")
    base = dict(flowpilot_run=run, bc_run=run, planners=names, indoor=False, figures=False)
    kept = evaluate.make_planners(evaluate.EvalConfig(**base))
    assert {n: (p.steps, p.shift) for n, (_, p) in kept.items()} == dict.fromkeys(
        names, (own.steps, own.shift)
    )
    swept = evaluate.make_planners(evaluate.EvalConfig(**base, sample_steps=own.steps + 3, sample_shift=2.5))
    assert {n: (p.steps, p.shift) for n, (_, p) in swept.items()} == dict.fromkeys(
        names, (own.steps + 3, 2.5)
    )
    with pytest.raises(ValueError, match="sample_steps=-1"):
        evaluate.EvalConfig(**base, sample_steps=-1)
    blind = evaluate.make_planners(evaluate.EvalConfig(**base, prev_plan=False))
    assert {n: p.prev_plan for n, (_, p) in blind.items()} == dict.fromkeys(names, False)
    # Without its previous plan a policy hands the sampler no valid previous plan, whatever the
    # observation holds, and so plans as a policy told none is valid.
    rng = np.random.default_rng(2)
    B = 2
    sg = np.zeros((B, 25), np.float32)
    sg[:, geo.V0], sg[:, geo.Q] = rng.normal(size=(B, 3)), [1, 0, 0, 0]
    depth = rng.uniform(0, 6, (B, 96, 160)).astype(np.float32)
    speed, prev = np.full(B, 5.0, np.float32), rng.normal(size=(B, 8, 3)).astype(np.float32) * 3
    key = jax.random.key(3)
    seen = []
    real = policy_mod.flow.sample
    monkeypatch.setattr(
        policy_mod.flow, "sample", lambda *a, **kw: seen.append(kw["prev_valid"]) or real(*a, **kw)
    )
    got = blind["flowpilot"][1].plan(key, depth, sg, speed, prev, np.ones(B, bool))["ctrl"]
    none = own.plan(key, depth, sg, speed, prev, np.zeros(B, bool))["ctrl"]
    own.plan(key, depth, sg, speed, prev, np.ones(B, bool))
    assert [np.asarray(v).tolist() for v in seen] == [[False, False], [False, False], [True, True]]
    np.testing.assert_allclose(np.asarray(got), np.asarray(none), rtol=1e-5, atol=1e-5)


def test_rounds_fly_the_configured_sampler():
    from train import dagger, pipeline

    cfg = dataclasses.replace(pipeline.PRESETS["quick"], dagger_sample_mode="frozen", root="/nonexistent")
    (collect,) = [s.cfg for s in pipeline.plan(cfg) if s.name == "dagger1"]
    assert collect.sample_mode == "frozen"
    with pytest.raises(ValueError, match="sample_mode='joint'"):
        dagger.DaggerConfig(sample_mode="joint")
