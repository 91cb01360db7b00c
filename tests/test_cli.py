"""train.cli: presets, typed nested overrides, joint validation, clear errors, round trip."""

import dataclasses

import pytest

from fpjax import optim
from train import cli, loop
from train.phase2 import PRESETS, Phase2Config


def test_preset_and_nested_typed_overrides():
    cfg = cli.parse(
        Phase2Config,
        PRESETS,
        ["--preset=small", "--wam.loop.steps=7", "--wam.loop.compute_dtype=bfloat16", "--wam.lam=0.5",
         "--wam.model.video=false", "--wam.data.sim=a,b", "--upstream_root=r"],
    )  # fmt: skip
    assert cfg.wam.loop.steps == 7 and isinstance(cfg.wam.loop.steps, int)
    assert cfg.wam.loop.compute_dtype == "bfloat16" and cfg.wam.lam == 0.5
    assert cfg.wam.model.video is False and cfg.wam.data.sim == ("a", "b") and cfg.upstream_root == "r"
    # Everything else is the preset's.
    assert cfg.wam.model.d_video == PRESETS["small"].wam.model.d_video


def test_section_preset_then_fields_on_top_in_any_order():
    from fpjax import model as M

    both = ["--wam.model=tiny", "--wam.model.video=false"]
    for argv in (both, both[::-1]):
        cfg = cli.parse(Phase2Config, PRESETS, ["--preset=base", *argv])
        assert cfg.wam.model == dataclasses.replace(M.PRESETS["tiny"], video=False)
        assert cfg.wam.loop == PRESETS["base"].wam.loop  # the rest stays the base preset's
    assert cli.override(PRESETS["base"].wam, "model", "small").model == M.PRESETS["small"]


def test_fields_checked_together_change_together():
    cfg = cli.parse(Phase2Config, PRESETS, ["--wam.optim.total_steps=10", "--wam.optim.warmup_steps=2"])
    assert (cfg.wam.optim.total_steps, cfg.wam.optim.warmup_steps) == (10, 2)
    with pytest.raises(cli.ConfigError, match="total_steps must be >= warmup_steps"):
        cli.parse(Phase2Config, PRESETS, ["--wam.optim.total_steps=1", "--wam.optim.warmup_steps=2"])


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--wam.nope=1"], "unknown option --wam.nope"),
        (["--wam.loop.steps=ten"], "--wam.loop.steps: expected int, got 'ten'"),
        (["--wam.model.video=maybe"], "expected a boolean"),
        (["--wam=1"], "WAMTrainConfig has no such preset"),
        (["--wam.model=huge"], r"ModelConfig has no such preset; choose one of \['tiny', 'small', 'base'\]"),
        (["--preset=huge"], "unknown preset"),
        (["steps=3"], "expected --key=value"),
    ],
)
def test_bad_options_name_the_key_and_value(argv, message):
    with pytest.raises(cli.ConfigError, match=message):
        cli.parse(Phase2Config, PRESETS, argv)


def test_help_lists_fields_and_exits(capsys):
    with pytest.raises(SystemExit) as e:
        cli.parse(Phase2Config, PRESETS, ["--help"], prog="train.phase2")
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "--wam.loop.steps=" in out and "presets: quick, small, base" in out


def test_dict_round_trip_rebuilds_nested_frozen_configs():
    cfg = PRESETS["base"]
    back = cli.from_dict(Phase2Config, dataclasses.asdict(cfg))
    assert (
        back == cfg
        and isinstance(back.wam.loop, loop.LoopConfig)
        and isinstance(back.wam.optim, optim.OptimConfig)
    )
