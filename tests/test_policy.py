"""train.policy.Policy and train.evaluate plan with the run's own sampler settings (config.json), and an
older run directory (optim.total_steps, no sample_shift) still loads."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from fpjax import checkpoint, flow, optim, vae
from fpjax import model as M
from train import evaluate, loop
from train.policy import Policy
from train.vae import VAETrainConfig
from train.wam import WAMTrainConfig


def _state(params):
    """train.loop's TrainState from numpy, its EMA (what Policy loads) the given weights."""
    z = np.int32(0)
    opt = optim.OptState(step=z, mu=params, nu=params, ema=params)
    return loop.TrainState(z, params, opt, np.zeros(2, np.uint32), z, z)


def _numpy(tree):
    return jax.tree.map(np.asarray, tree)


@pytest.fixture(scope="module")
def vae_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("vae")
    vcfg = VAETrainConfig(vae=vae.PRESETS["tiny"])
    params = _numpy(vae.init(jax.random.key(0), vcfg.vae))
    checkpoint.save(root, 1, _state(params), config=dataclasses.asdict(vcfg))
    c = vcfg.vae.latent_channels
    (root / "latent_stats.json").write_text(json.dumps({"mean": [0.0] * c, "std": [1.0] * c, "count": 1}))
    return root


@pytest.fixture(scope="module")
def model_params():
    # Off the init: AdaLN-Zero's zero linears would make every step's modulations alike.
    rng = np.random.default_rng(0)
    params = M.init(jax.random.key(0), M.PRESETS["tiny"])
    return jax.tree.map(lambda x: np.asarray(x + 0.1 * rng.standard_normal(x.shape), np.float32), params)


def _wam_run(root, vae_run, params, edit=None, **fields):
    cfg = dataclasses.asdict(WAMTrainConfig(model=M.PRESETS["tiny"], vae_run=str(vae_run), **fields))
    if edit:
        edit(cfg)
    checkpoint.save(root, 5, _state(params), config=cfg)
    return str(root)


def test_policy_and_evaluate_use_the_runs_sampler(tmp_path, vae_run, model_params):
    run = _wam_run(tmp_path / "p2", vae_run, model_params, sample_steps=2, sample_shift=2.0)
    pol = Policy(run)
    assert (pol.steps, pol.shift) == (2, 2.0)
    # The folded AdaLN schedule is that of the 2-step grid shifted by 2 (flow.sample checks the count).
    folded = pol.consts()["folded"].unpack()
    assert len(folded) == 2
    got = jax.tree.leaves(folded)
    want = jax.tree.leaves(flow.fold_schedule(model_params, pol.cfg, 2, "full", 2.0).unpack())
    uniform = jax.tree.leaves(flow.fold_schedule(model_params, pol.cfg, 2, "full", 1.0).unpack())
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-6, atol=1e-6)
    assert any(not np.allclose(g, u) for g, u in zip(got, uniform, strict=True))
    assert Policy(run, steps=4).steps == 4 and Policy(run, shift=1.0).shift == 1.0  # overrides stay
    cfg = evaluate.EvalConfig(planners=("flowpilot", "depth_frozen"), flowpilot_run=run)
    planners = evaluate.make_planners(cfg)
    assert {n: (p.steps, p.shift, p.mode) for n, (_, p) in planners.items()} == {
        "flowpilot": (2, 2.0, "full"),
        "depth_frozen": (2, 2.0, "frozen"),
    }
    # The pipeline's frozen choice: flowpilot flies frozen, flowpilot_joint keeps the joint sampler.
    # depth_frozen then equals flowpilot: flown once, reported under both names.
    chosen = dataclasses.replace(
        cfg, sample_mode="frozen", planners=("flowpilot", "flowpilot_joint", "depth_frozen")
    )
    assert {n: p.mode for n, (_, p) in evaluate.make_planners(chosen).items()} == {
        "flowpilot": "frozen",
        "flowpilot_joint": "full",
    }
    assert evaluate.aliases_of(chosen) == {"depth_frozen": "flowpilot"}
    assert evaluate.aliases_of(cfg) == {}


def test_aliased_planners_are_reported_under_each_name():
    results = {
        "config": {"planners": ["flowpilot", "depth_frozen"], "flowpilot": {"x": 1}},
        "grid": {"flowpilot": {"10": {"pooled": {"success_rate": 0.9}}}, "yopo": {"10": {}}},
        "episodes": {"grid": {"10": {"success": {"flowpilot": "1101", "yopo": "1111"}}}},
        "realistic": {"grid": {"flowpilot": {"10": 0.8}}, "latency_ms": {"flowpilot": 16.3}},
    }
    out = evaluate.copy_aliases(results, {"depth_frozen": "flowpilot"})
    assert out["grid"]["depth_frozen"] == out["grid"]["flowpilot"]
    assert out["grid"]["depth_frozen"] is not out["grid"]["flowpilot"]  # a copy, not a shared dict
    assert out["episodes"]["grid"]["10"]["success"]["depth_frozen"] == "1101"
    assert out["realistic"]["grid"]["depth_frozen"] == {"10": 0.8}
    assert out["realistic"]["latency_ms"]["depth_frozen"] == 16.3
    assert "depth_frozen" not in out["config"] and "depth_frozen" not in out["grid"]["yopo"]
    assert out["aliases"] == {"depth_frozen": "flowpilot"}
    assert evaluate.copy_aliases({"grid": {}}, {}) == {"grid": {}}


def test_an_older_run_directory_still_loads(tmp_path, vae_run, model_params):
    def old(cfg):  # saved before the schedule length moved to loop.steps and before sample_shift
        cfg["optim"]["total_steps"] = cfg["loop"]["steps"]
        del cfg["sample_shift"]

    pol = Policy(_wam_run(tmp_path / "old", vae_run, model_params, edit=old))
    assert (pol.steps, pol.shift) == (flow.SAMPLE_STEPS, flow.SAMPLE_SHIFT)
    assert pol.train_cfg.optim == WAMTrainConfig().optim


def test_ranked_policy_draws_k_plans_per_world_from_that_worlds_state(tmp_path, vae_run, model_params):
    from envs import camera
    from envs import env as envlib
    from fpjax import bernstein as bz
    from fpjax.base import geometry as geo
    from train import rank

    run = _wam_run(tmp_path / "p2", vae_run, model_params)
    K, cam = 3, camera.CameraConfig()
    pol = Policy(run, samples=K)
    rng = np.random.default_rng(4)
    # Distinct ego states per world, so a sample conditioned on the other world's state would show.
    s = np.zeros((2, 25), np.float32)
    s[:, geo.Q], s[:, geo.PG] = [1.0, 0.0, 0.0, 0.0], [[20.0, 1.0, 0.0], [15.0, -2.0, 0.5]]
    s[0, geo.V0], s[1, geo.V0] = [3.0, 0.5, 0.0], [6.0, -1.0, 0.2]
    s[0, geo.A0], s[1, geo.A0] = [0.5, 0.0, 0.0], [-1.0, 2.0, 0.0]
    obs = envlib.Obs(
        depth_HxW=jax.numpy.asarray(rng.uniform(0.5, 6.0, (2, cam.height, cam.width)), jax.numpy.float32),
        state_goal_25=jax.numpy.asarray(s),
        speed_cmd=jax.numpy.array([4.0, 7.0]),
        prev_ctrl_8x3=jax.numpy.zeros((2, 8, 3)),
        prev_valid=jax.numpy.zeros((2,), bool),
    )

    def both(key, o):  # the ranked plan, and the costs of the worlds' samples scored in reverse order
        out = pol.plan_ranked(key, o, cam)
        flip = jax.tree.map(lambda x: x[::-1], o)
        return out, rank.costs(out[3][::-1], *flip, cam)[::-1]

    (ctrl, best, cost, all_ctrl), want = jax.jit(both)(jax.random.key(1), obs)
    all_ctrl, best, cost = np.asarray(all_ctrl, np.float64), np.asarray(best), np.asarray(cost)
    assert all_ctrl.shape == (2, K, 8, 3) and cost.shape == (2, K)
    # The first three control points are fixed by each world's own p0, v0, a0 (closed form, degree 7).
    T = bz.HORIZON_S
    for b in range(2):
        v0, a0 = s[b, geo.V0].astype(np.float64), s[b, geo.A0].astype(np.float64)
        c1 = v0 * T / 7
        c2 = a0 * T**2 / 42 + 2 * c1
        for k in range(K):
            np.testing.assert_allclose(all_ctrl[b, k, :3], [np.zeros(3), c1, c2], atol=1e-4)
    assert not np.allclose(all_ctrl[:, 0], all_ctrl[:, 1])  # independent noise per sample
    np.testing.assert_array_equal(best, cost.argmin(-1))
    np.testing.assert_allclose(np.asarray(ctrl), all_ctrl[np.arange(2), best], rtol=1e-6)
    np.testing.assert_allclose(cost, np.asarray(want), rtol=1e-4, atol=1e-4)  # each world's own scores
    planners = evaluate.make_planners(evaluate.EvalConfig(planners=("flowpilot_ranked",), flowpilot_run=run))
    assert planners["flowpilot_ranked"][1].samples == rank.RANK_SAMPLES
