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


def test_an_older_run_directory_still_loads(tmp_path, vae_run, model_params):
    def old(cfg):  # saved before the schedule length moved to loop.steps and before sample_shift
        cfg["optim"]["total_steps"] = cfg["loop"]["steps"]
        del cfg["sample_shift"]

    pol = Policy(_wam_run(tmp_path / "old", vae_run, model_params, edit=old))
    assert (pol.steps, pol.shift) == (flow.SAMPLE_STEPS, flow.SAMPLE_SHIFT)
    assert pol.train_cfg.optim == WAMTrainConfig().optim
