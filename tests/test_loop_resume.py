"""train.loop.run against misuse: a second run on a locked directory, a resume whose config changed,
a corrupt newest checkpoint, and refusals that name the flag to type."""

import dataclasses
import json

import jax
import numpy as np
import pytest

import tests.test_loop as t
from fpjax import checkpoint
from train import loop

CFG = loop.LoopConfig(steps=2, batch_size=8, log_every=1, ckpt_every=1)


def _run(run_dir, cfg=CFG, **kw):
    config = {"run_dir": str(run_dir), "loop": dataclasses.asdict(cfg), "optim": dataclasses.asdict(t.OPT)}
    return loop.run(str(run_dir), cfg, t.OPT, t._loss, t._init, t._batch_at, config, **kw)


def test_resume_with_a_changed_batch_size_is_refused_naming_the_field(tmp_path):
    _run(tmp_path)
    changed = dataclasses.replace(CFG, steps=4, batch_size=16, seed=3, resume=True)
    with pytest.raises(ValueError, match=r"loop\.batch_size: 8 -> 16, loop\.seed: 0 -> 3\. Resume with"):
        _run(tmp_path, changed)
    assert checkpoint.latest_step(tmp_path) == 2
    # Extending the run and changing its bookkeeping is a resume.
    extended = dataclasses.replace(CFG, steps=4, log_every=2, keep_ckpts=1, max_minutes=60.0, resume=True)
    assert int(_run(tmp_path, extended).step) == 4


def test_a_run_saved_with_optim_total_steps_resumes_quietly(tmp_path, capsys):
    # Older runs wrote the schedule's length twice (optim.total_steps = loop.steps); it is loop.steps now.
    config = {"run_dir": str(tmp_path), "loop": dataclasses.asdict(CFG),
              "optim": {**dataclasses.asdict(t.OPT), "total_steps": CFG.steps}}  # fmt: skip
    loop.run(str(tmp_path), CFG, t.OPT, t._loss, t._init, t._batch_at, config)
    capsys.readouterr()
    assert int(_run(tmp_path, dataclasses.replace(CFG, steps=4, resume=True)).step) == 4
    assert "not in both" not in capsys.readouterr().err


def test_a_second_run_on_a_locked_directory_is_refused(tmp_path):
    with checkpoint.RunLock(tmp_path):
        with pytest.raises(checkpoint.RunDirLockedError, match=r"in use by pid \d+@"):
            _run(tmp_path)
    assert not (tmp_path / "metrics.jsonl").exists()
    assert int(_run(tmp_path).step) == 2  # released: the next run goes ahead
    assert not (tmp_path / ".lock").exists()


def test_existing_directory_refusal_names_the_callers_flags(tmp_path):
    _run(tmp_path)
    with pytest.raises(FileExistsError, match=r"--wam\.loop\.resume=true .*--wam\.loop\.overwrite=true"):
        _run(tmp_path, flag_prefix="wam.loop.")


def test_resume_skips_a_corrupt_newest_checkpoint(tmp_path, capsys):
    full = _run(tmp_path / "full", dataclasses.replace(CFG, steps=3))
    _run(tmp_path / "a")
    (checkpoint.step_dir(tmp_path / "a", 2) / "arrays.npz").write_bytes(b"PK\x03\x04 cut short")
    resumed = _run(tmp_path / "a", dataclasses.replace(CFG, steps=3, resume=True))
    assert "step 2 in" in capsys.readouterr().err
    for a, b in zip(jax.tree.leaves(full.params), jax.tree.leaves(resumed.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    lines = [json.loads(x) for x in open(tmp_path / "a" / "metrics.jsonl")]
    assert [r["step"] for r in lines] == [1, 2, 3]  # the lost step's line went with it


def test_evaluate_and_export_refuse_a_corrupt_checkpoint_by_path(tmp_path):
    from train import common

    arrays = checkpoint.save(tmp_path / "a", 2, {"w": np.zeros(1)}) / "arrays.npz"
    arrays.write_bytes(arrays.read_bytes()[:-30])
    with pytest.raises(checkpoint.CheckpointCorruptError, match=f"{arrays} is corrupt"):
        common.latest_params(str(tmp_path / "a"), t._init())
    pytest.importorskip("torch")
    from export import torch as et
    from fpjax import distill
    from fpjax import model as M
    from train.distill import DistillTrainConfig
    from train.wam import WAMTrainConfig

    # The configs must be sound for export to get as far as the arrays; the arrays are cut anyway.
    wam = WAMTrainConfig(model=M.PRESETS["tiny"], vae_run=str(tmp_path))
    step = checkpoint.save(tmp_path / "phase2", 7, {"opt": {"ema": {"w": np.zeros(1)}}}, config=wam)
    checkpoint.save(
        tmp_path / "distill",
        3,
        {"w": np.zeros(1)},
        config=DistillTrainConfig(encoder=distill.PRESETS["tiny"]),
    )
    (step / "arrays.npz").write_bytes((step / "arrays.npz").read_bytes()[:100])
    cfg = et.TorchExportConfig(ckpt=str(tmp_path / "phase2"), distill=str(tmp_path / "distill"), out="x.pt")
    with pytest.raises(SystemExit, match=f"refused: checkpoint {step} is corrupt"):
        et.main(cfg)
