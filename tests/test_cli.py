"""fpjax.base.cli: presets, typed nested overrides, joint validation, clear errors, round trip."""

import dataclasses

import pytest

from export import spec
from fpjax import optim
from fpjax.base import cli
from train import loop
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
    assert cli.apply_overrides(PRESETS["base"].wam, [("model", "small")]).model == M.PRESETS["small"]


def test_fields_checked_together_change_together():
    # Each of the two alone leaves a grid the patch does not divide; together they fit.
    both = ["--wam.model.latent_hw=9,15", "--wam.model.patch=3,3"]
    cfg = cli.parse(Phase2Config, PRESETS, both)
    assert (cfg.wam.model.latent_hw, cfg.wam.model.patch) == ((9, 15), (3, 3))
    with pytest.raises(cli.ConfigError, match="not divisible by patch"):
        cli.parse(Phase2Config, PRESETS, both[:1])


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


@dataclasses.dataclass(frozen=True)
class _Toy:
    n: int = 1  # how many
    names: tuple[str, ...] = ("a", "b")  # which ones
    bare: float = 0.5
    long: tuple[int, ...] = (
        1,
        2,
    )  # a default over several lines: the comment of its last line
    skipped: int = 2  # fmt: skip


_TOYS = {"one": _Toy(), "none": _Toy(names=())}


def test_field_comments_are_the_trailing_comments_of_each_field():
    assert cli.field_comments(_Toy) == {
        "n": "how many",
        "names": "which ones",
        "long": "a default over several lines: the comment of its last line",
    }


def test_help_describes_fields_and_shows_tuples_as_the_parser_reads_them(capsys):
    with pytest.raises(SystemExit):
        cli.parse(Phase2Config, PRESETS, ["--help"], prog="train.phase2")
    out = capsys.readouterr().out
    assert "  --wam.loop.batch_size=8  (int)  global batch over all devices and processes\n" in out
    assert "  --wam.data.sim=  (comma-separated str)  level 0: our simulation shards" in out
    assert "  --wam.model.latent_hw=6,10  (comma-separated int)\n" in out
    assert "(" not in out.split("--wam.model.latent_hw=")[1].split()[0]
    with pytest.raises(SystemExit):  # the chosen preset's defaults, wherever --help stands
        cli.parse(_Toy, _TOYS, ["--help", "--preset=none"], prog="toy")
    out = capsys.readouterr().out
    assert "  --names=  (comma-separated str)  which ones\n" in out and "(default one)" in out
    assert "  --bare=0.5  (float)\n" in out


@pytest.mark.parametrize("text", ['("a","b")', "(a,b)", "[a, b]", "'a','b'", '"a"'])
def test_tuples_in_python_syntax_are_refused_with_the_right_syntax(text):
    with pytest.raises(cli.ConfigError, match=r"--names=.*without brackets or quotes: --names=a,b"):
        cli.parse(_Toy, _TOYS, [f"--names={text}"])


def test_tuples_take_comma_separated_values_and_globs():
    cfg = cli.parse(Phase2Config, PRESETS, ["--wam.data.sim=d/shard_[0-3].mcap,e", "--wam.model.patch=1,1"])
    assert cfg.wam.data.sim == ("d/shard_[0-3].mcap", "e") and cfg.wam.model.patch == (1, 1)
    assert cli.parse(_Toy, _TOYS, ["--names="]).names == ()


def _run(main, argv, cls=_Toy):
    with pytest.raises(SystemExit) as e:
        cli.run_main(main, cls, _TOYS, prog="toy", argv=argv)
    return e.value.code


def _raise(err):
    def main(cfg):
        raise err

    return main


def test_run_main_parses_runs_and_returns():
    assert cli.run_main(lambda cfg: cfg.n * 10, _Toy, _TOYS, prog="toy", argv=["--n=4"]) == 40
    # Without a config class, main parses (argparse) the arguments, --debug taken out.
    assert cli.run_main(lambda argv: argv, prog="toy", argv=["--x", "--debug", "1"]) == ["--x", "1"]


def test_run_main_bad_option_is_one_line_and_status_2(capsys, monkeypatch):
    monkeypatch.delenv("FLOWPILOT_DEBUG", raising=False)
    assert _run(lambda cfg: None, ["--n=ten"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == [
        "toy: error: --n: expected int, got 'ten'",
        "(run with --debug or FLOWPILOT_DEBUG=1 for the traceback)",
    ]


@pytest.mark.parametrize(
    "err",
    [
        FileNotFoundError("no checkpoint in runs/x"),
        FileExistsError("runs/x exists"),
        spec.ConfigMismatchError("the encoder differs"),  # one of our own ValueError classes
    ],
)
def test_run_main_expected_failures_are_one_line_and_status_1(err, capsys, monkeypatch):
    monkeypatch.delenv("FLOWPILOT_DEBUG", raising=False)
    assert _run(_raise(err), []) == 1
    assert capsys.readouterr().err.splitlines()[0] == f"toy: error: {err}"


def test_run_main_value_errors_of_our_code_are_expected_and_others_show_the_traceback(capsys, monkeypatch):
    monkeypatch.delenv("FLOWPILOT_DEBUG", raising=False)
    assert _run(lambda cfg: loop.LoopConfig(batch_size=0), []) == 1  # raised in train/loop.py
    assert "toy: error: LoopConfig needs steps >= 0 and batch_size > 0" in capsys.readouterr().err
    with pytest.raises(ValueError, match="a library's"):  # not ours: a bug, so the traceback
        cli.run_main(_raise(ValueError("a library's")), _Toy, _TOYS, prog="toy", argv=[])
    with pytest.raises(KeyError):
        cli.run_main(_raise(KeyError("k")), _Toy, _TOYS, prog="toy", argv=[])


def test_run_main_missing_extra_names_it(capsys, monkeypatch):
    monkeypatch.delenv("FLOWPILOT_DEBUG", raising=False)
    assert _run(_raise(ModuleNotFoundError("No module named 'torch'", name="torch")), []) == 1
    assert capsys.readouterr().err.splitlines() == [
        "toy: error: needs the 'export' extra (torch, onnx, onnxruntime): pip install -e '.[export]'"
    ]
    with pytest.raises(ModuleNotFoundError):  # a module of no extra: a real bug
        cli.run_main(_raise(ModuleNotFoundError("x", name="nope")), _Toy, _TOYS, prog="toy", argv=[])


def test_debug_flag_or_env_shows_the_traceback(monkeypatch):
    monkeypatch.delenv("FLOWPILOT_DEBUG", raising=False)
    with pytest.raises(FileNotFoundError):
        cli.run_main(_raise(FileNotFoundError("x")), _Toy, _TOYS, prog="toy", argv=["--debug", "--n=2"])
    monkeypatch.setenv("FLOWPILOT_DEBUG", "1")
    with pytest.raises(cli.ConfigError):
        cli.run_main(lambda cfg: None, _Toy, _TOYS, prog="toy", argv=["--n=ten"])


def test_require_extra_and_import_guard(capsys, monkeypatch):
    monkeypatch.delenv("FLOWPILOT_DEBUG", raising=False)
    monkeypatch.setitem(cli._EXTRAS, "fake", (("no_such_module_xyz",), "no-such-pkg"))
    with pytest.raises(cli.MissingExtraError, match=r"--opt needs the 'fake' extra \(no-such-pkg\): pip"):
        cli.require_extra("fake", "--opt")
    err = ModuleNotFoundError("No module named 'no_such_module_xyz'", name="no_such_module_xyz")
    with pytest.raises(cli.MissingExtraError, match="mod.x needs the 'fake' extra") as e:
        cli.on_import_error(err, "mod.x", "mod.x")  # imported: a clear ModuleNotFoundError
    assert isinstance(e.value, ModuleNotFoundError) and e.value.name == "no_such_module_xyz"
    with pytest.raises(SystemExit) as e:
        cli.on_import_error(err, "mod.x", "__main__")  # run as python -m: one line
    assert e.value.code == 1
    assert (
        capsys.readouterr().err
        == "mod.x: error: needs the 'fake' extra (no-such-pkg): pip install -e '.[fake]'\n"
    )


def test_bad_loop_values_fail_at_parse_time():
    with pytest.raises(cli.ConfigError, match="batch_size > 0, got steps=150, batch_size=-4"):
        cli.parse(Phase2Config, PRESETS, ["--wam.loop.batch_size=-4"])
    for bad in ("log_every=0", "compute_dtype=float64", "max_minutes=-1"):
        with pytest.raises(cli.ConfigError, match=bad.split("=")[0]):
            cli.parse(Phase2Config, PRESETS, [f"--wam.loop.{bad}"])


def test_phase2_checks_every_stage_before_the_first_runs(tmp_path, monkeypatch):
    import jax

    from train import phase2

    cfg = dataclasses.replace(PRESETS["quick"], upstream_root=str(tmp_path / "q"))
    monkeypatch.setattr(jax, "device_count", lambda: 3)  # no stage's batch divides over 3 devices
    with pytest.raises(cli.ConfigError, match="vae: batch_size=4 is not divisible by the 3 devices"):
        phase2.main(cfg)
    assert not (tmp_path / "q").exists()  # nothing was generated or trained
    monkeypatch.undo()
    missing = dataclasses.replace(cfg, wam=dataclasses.replace(cfg.wam, vae_run=str(tmp_path / "nope")))
    with pytest.raises(cli.ConfigError, match="--wam.vae_run=.*nope: no such run directory"):
        phase2.main(missing)
    assert not (tmp_path / "q").exists()


def test_phase2_prints_next_commands_that_parse(capsys):
    from train import evaluate, phase2

    quick = PRESETS["quick"]
    lines = phase2.next_steps(quick.wam, quick=True, distill_run=phase2.distill_dir(quick))
    assert lines == [
        "python -m train.evaluate --flowpilot_run=runs/quick/phase2 --distill_run=runs/quick/distill"
        " --out_dir=runs/quick/eval --preset=quick",
        "python -m export.torch --ckpt=runs/quick/phase2 --distill=runs/quick/distill"
        " --out=runs/quick/flowpilot.pt",
        "python -m export.onnx --model=runs/quick/flowpilot.pt --out=runs/quick/flowpilot.onnx",
    ]
    ecfg = cli.parse(evaluate.EvalConfig, evaluate.PRESETS, lines[0].split()[3:])
    assert ecfg.flowpilot_run == "runs/quick/phase2" and ecfg.out_dir == "runs/quick/eval"
    assert ecfg.distill_run == "runs/quick/distill"
    assert "DISTILL_RUN" in phase2.next_steps(quick.wam, quick=True)[1]  # none: the flag is still shown
    assert ecfg.trials == evaluate.PRESETS["quick"].trials


def test_phase2_says_when_it_resumes(tmp_path, capsys):
    from train import phase2

    wam = dataclasses.replace(PRESETS["quick"].wam, run_dir=str(tmp_path))
    phase2._say_resuming(wam)
    assert f"phase2: {tmp_path} exists; resuming (the quick preset resumes" in capsys.readouterr().err
    phase2._say_resuming(dataclasses.replace(wam, run_dir=str(tmp_path / "new")))
    phase2._say_resuming(dataclasses.replace(wam, loop=dataclasses.replace(wam.loop, resume=False)))
    assert capsys.readouterr().err == ""
