"""envs.scenes: the train, validation and test scene sets never share a world key, and the generator
and the evaluation draw from the sets they name."""

import jax
import numpy as np
import pytest

from envs import forest, scenes
from envs import generate as gen
from train import evaluate


def _key_bytes(keys) -> set[bytes]:
    return {np.asarray(k).tobytes() for k in np.asarray(jax.random.key_data(keys)).reshape(-1, 2)}


def test_scene_sets_are_disjoint_key_trees():
    roots = {s: scenes.root_key(0, s) for s in scenes.SCENE_SETS}
    assert len(_key_bytes(jax.numpy.stack(list(roots.values())))) == 3
    # The evaluation's episode keys of every forest, on test and on val, against the generator's
    # segment keys of many processes and segments: no key in common.
    cfg = evaluate.EvalConfig(trials=8, speeds=(3.0,))
    test = set().union(*(_key_bytes(evaluate.scenes_of(cfg, f)[0]) for f in evaluate.forests(cfg)))
    vcfg = evaluate.EvalConfig(trials=8, speeds=(3.0,), scene_set="val")
    val = set().union(*(_key_bytes(evaluate.scenes_of(vcfg, f)[0]) for f in evaluate.forests(vcfg)))
    train = _key_bytes(jax.numpy.stack([
        scenes.stream_key(0, "train", gen.GENERATOR_STREAM, p, s) for p in range(4) for s in range(16)
    ]))  # fmt: skip
    assert len(test) == len(val) == 8 * len(evaluate.forests(cfg))
    assert not test & val and not test & train and not val & train
    with pytest.raises(ValueError, match="scene_set"):
        evaluate.EvalConfig(scene_set="holdout")
    with pytest.raises(ValueError, match="scene_set"):
        gen.GenerateConfig(scene_set="dev")


def test_generalisation_forests_differ_from_every_training_world():
    train = gen.GenerateConfig().env.world
    for name, kw in evaluate.GENERALISATION.items():
        w = forest.WorldConfig(**kw)
        denser = w.sparsity < train.sparsity
        thinner = w.radius_max < train.radius_min
        thicker = w.radius_min > train.radius_max
        assert denser or thinner or thicker, name
    fs = evaluate.forests(evaluate.EvalConfig())
    assert {f.world.max_trees for f in fs} == {max(f.world.n_target for f in fs)}  # one array shape
    assert [f.group for f in fs] == ["grid", "grid"] + ["generalisation"] * len(evaluate.GENERALISATION)
