"""Typed `--key=value` command lines over frozen dataclass configs with named presets.

Every entry point is `main(cfg)`; `parse(ConfigClass, PRESETS, argv)` builds the config:
`--preset=NAME` picks a registry entry (default: the first), then each `--field=value` (or
`--section.field=value` for nested dataclasses) overrides one field, converted to the field's
declared type. `--section=NAME` replaces a whole nested config by the preset NAME of the module
that defines its class (`--model=tiny` takes fpjax.base.model_spec.MODEL_PRESETS["tiny"]); field
overrides of that section apply on top, whatever their order. Unknown keys and bad values raise a
clear error naming the key and value. Tuple fields take comma-separated values: `--data.sim=a,b`.

`run_main(main, ConfigClass, PRESETS, prog)` is every `__main__` block: expected failures (bad
options, bad data, missing files, a missing optional extra) print one line and exit with status 2
(configuration) or 1 (other); `--debug` or FLOWPILOT_DEBUG=1 shows the traceback instead.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import importlib.util
import inspect
import io
import os
import sys
import textwrap
import tokenize
import types
import typing
from collections.abc import Callable, Mapping, Sequence

_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off"}


class ConfigError(ValueError):
    pass


class MissingExtraError(ModuleNotFoundError):
    """An optional dependency group of pyproject.toml is not installed."""


# extra -> (its top-level import names, its packages as pip names them), as in pyproject.toml.
_EXTRAS = {
    "export": (("torch", "onnx", "onnxruntime"), "torch, onnx, onnxruntime"),
    "warp": (("warp",), "warp-lang"),
    "plots": (("matplotlib",), "matplotlib"),
}
_TUPLE_SYNTAX = set("()\"'")  # a Python literal, not the comma-separated form the parser reads


def _convert(text: str, tp, key: str):
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if text.lower() in ("none", "null", ""):
            return None
        return _convert(text, args[0], key)
    if origin is tuple:
        if _TUPLE_SYNTAX & set(text) or text.startswith("["):
            raise ConfigError(
                f"--{key}={text}: give a tuple comma-separated, without brackets or quotes: --{key}=a,b"
            )
        args = typing.get_args(tp)
        parts = [p for p in text.split(",") if p != ""]
        elem = args[0] if args else str
        return tuple(_convert(p, elem, key) for p in parts)
    if tp is bool:
        low = text.lower()
        if low in _TRUE:
            return True
        if low in _FALSE:
            return False
        raise ConfigError(f"--{key}: expected a boolean, got {text!r}")
    if tp in (int, float, str):
        try:
            return tp(text)
        except ValueError:
            raise ConfigError(f"--{key}: expected {tp.__name__}, got {text!r}") from None
    raise ConfigError(f"--{key}: unsupported field type {tp!r}")


def _field_types(cls) -> dict:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


_PRESET_KEY = "\0preset"  # a section's own value inside the override tree (no field has this name)


def _section_preset(cls, name: str, key: str):
    """The preset `name` of a nested config class, from its module's registries: PRESETS, or
    NAME_PRESETS where one module defines several configs (fpjax.base.model_spec)."""
    module = vars(sys.modules.get(cls.__module__, types.ModuleType("_")))
    registry = {
        k: v
        for reg_name, reg in module.items()
        if (reg_name == "PRESETS" or reg_name.endswith("_PRESETS")) and isinstance(reg, Mapping)
        for k, v in reg.items()
        if isinstance(v, cls)
    }
    choices = list(registry)
    if name not in choices:
        raise ConfigError(
            f"--{key}={name!r}: {cls.__name__} has no such preset; choose one of {choices} "
            f"or set its fields as --{key}.FIELD=VALUE"
        )
    return registry[name]


@functools.cache
def field_comments(cls) -> dict[str, str]:
    """Field name -> the trailing `# comment` of its line in the class source (and its bases')."""
    out: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if dataclasses.is_dataclass(klass):
            out.update(_own_comments(klass))
    return out


def _own_comments(cls) -> dict[str, str]:
    try:
        src = textwrap.dedent(inspect.getsource(cls))
        comments = {
            tok.start[0]: tok.string.lstrip("#").strip()
            for tok in tokenize.generate_tokens(io.StringIO(src).readline)
            if tok.type == tokenize.COMMENT
        }
        body = ast.parse(src).body[0].body
    except (OSError, TypeError, SyntaxError, IndexError, tokenize.TokenError):
        return {}  # no source (a REPL class): help goes without descriptions
    out = {}
    for node in body:
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            text = comments.get(node.end_lineno, "")
            if text and not text.startswith(("fmt:", "noqa", "type:")):
                out[node.target.id] = text
    return out


def _show(value) -> str:
    """A value as the command line takes it: tuples comma-separated (empty: nothing)."""
    if isinstance(value, tuple):
        return ",".join(str(v) for v in value)
    return repr(value)


def _type_name(tp) -> str:
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = [a for a in typing.get_args(tp) if a is not Ellipsis]
        return f"comma-separated {getattr(args[0], '__name__', 'str') if args else 'str'}"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp)).replace("NoneType", "none")
    return getattr(tp, "__name__", str(tp))


def _help_lines(cfg, prefix: str = "") -> list[str]:
    lines = []
    comments = field_comments(type(cfg))
    for name, tp in _field_types(type(cfg)).items():
        value = getattr(cfg, name)
        if dataclasses.is_dataclass(value):
            lines += _help_lines(value, f"{prefix}{name}.")
        else:
            line = f"  --{prefix}{name}={_show(value)}  ({_type_name(tp)})"
            lines.append(f"{line}  {comments[name]}" if name in comments else line)
    return lines


def parse(cls, presets: Mapping[str, object], argv: Sequence[str] | None = None, prog: str = ""):
    """Preset plus overrides -> a frozen config of type `cls`. `--help` prints the fields and exits."""
    argv = list(sys.argv[1:] if argv is None else argv)
    names = list(presets)
    preset = names[0]
    pairs, want_help = [], False
    for arg in argv:
        if arg in ("-h", "--help"):
            want_help = True
            continue
        if not arg.startswith("--") or "=" not in arg:
            raise ConfigError(f"expected --key=value, got {arg!r}")
        key, _, text = arg[2:].partition("=")
        if key == "preset":
            if text not in presets:
                raise ConfigError(f"--preset={text!r}: unknown preset; choose one of {names}")
            preset = text
        else:
            pairs.append((key, text))
    if want_help:
        _print_help(prog, names, preset, presets[preset])
        raise SystemExit(0)
    cfg = presets[preset]
    if not isinstance(cfg, cls):
        raise ConfigError(f"preset {preset!r} is not a {cls.__name__}")
    return apply_overrides(cfg, pairs)


def _print_help(prog: str, names: list[str], preset: str, cfg) -> None:
    print(f"usage: python -m {prog} [--preset=NAME] [--key=value ...] [--debug]")
    print(f"presets: {', '.join(names)} (default {names[0]})")
    print(f"options (defaults of the {preset} preset; a tuple is given as --key=a,b):")
    print("\n".join(_help_lines(cfg)))


def apply_overrides(cfg, pairs):
    """All `(dotted key, text)` overrides at once: each dataclass is rebuilt a single time, so fields
    checked against each other (warmup <= total steps, say) may change together."""
    tree: dict = {}
    for key, text in pairs:
        node = tree
        *heads, last = key.split(".")
        for h in heads:
            if isinstance(node.get(h), str):  # a section preset given first: fields go on top
                node[h] = {_PRESET_KEY: node[h]}
            node = node.setdefault(h, {})
        if isinstance(node.get(last), dict):
            node[last][_PRESET_KEY] = text
        else:
            node[last] = text
    return _apply(cfg, tree, "")


def _apply(cfg, tree: dict, prefix: str):
    types_ = _field_types(type(cfg))
    changes = {}
    for name, sub in tree.items():
        key = prefix + name
        if name not in types_:
            raise ConfigError(f"unknown option --{key} for {type(cfg).__name__}; see --help")
        value = getattr(cfg, name)
        if isinstance(sub, dict):
            if not dataclasses.is_dataclass(value):
                raise ConfigError(f"--{key}: {name} is not a section")
            sub = dict(sub)
            if _PRESET_KEY in sub:
                value = _section_preset(type(value), sub.pop(_PRESET_KEY), key)
            changes[name] = _apply(value, sub, key + ".")
        elif dataclasses.is_dataclass(value):
            changes[name] = _section_preset(type(value), sub, key)
        else:
            changes[name] = _convert(sub, types_[name], key)
    try:
        return dataclasses.replace(cfg, **changes)
    except ValueError as err:
        name = type(cfg).__name__
        where = (
            f"{'' if str(err).startswith(name) else name + ' '}{', '.join('--' + prefix + k for k in tree)}"
        )
        raise ConfigError(f"{where}: {err}") from None


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def from_dict(cls, data: Mapping):
    """Rebuild a (nested) frozen dataclass from `to_dict` output, e.g. a checkpoint's config.json."""
    kwargs = {}
    types_ = _field_types(cls)
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        value = data[f.name]
        tp = types_[f.name]
        if dataclasses.is_dataclass(tp) and isinstance(value, Mapping):
            value = from_dict(tp, value)
        elif typing.get_origin(tp) is tuple and isinstance(value, list):
            value = tuple(value)
        kwargs[f.name] = value
    return cls(**kwargs)


def progress_print(line: str, stream=None) -> None:
    """A progress line: redrawn in place on a terminal; where the stream is a log file, one plain
    line each (a carriage return would glue every update into one line there)."""
    stream = stream or sys.stderr
    tty = stream.isatty()
    print("\r" + line if tty else line, end="" if tty else "\n", file=stream, flush=True)


def progress_close(stream=None) -> None:
    """Ends a run of `progress_print` lines (on a terminal the last one still lacks its newline)."""
    stream = stream or sys.stderr
    if stream.isatty():
        print(file=stream, flush=True)


def _extra_message(extra: str, what: str = "") -> str:
    pip_names = _EXTRAS[extra][1]
    return f"{what + ' ' if what else ''}needs the {extra!r} extra ({pip_names}): pip install -e '.[{extra}]'"


def extra_of(err: ImportError) -> str | None:
    """The optional extra whose package `err` failed to import (None: not an extra's)."""
    top = (getattr(err, "name", None) or "").partition(".")[0]
    return next((extra for extra, (mods, _) in _EXTRAS.items() if top in mods), None)


def require_extra(extra: str, what: str) -> None:
    """Raise MissingExtraError now if a package of `extra` is not installed (before hours of work
    that would end in its import)."""
    for mod in _EXTRAS[extra][0]:
        if importlib.util.find_spec(mod) is None:
            raise MissingExtraError(_extra_message(extra, what), name=mod)


def on_import_error(err: ImportError, prog: str, module_name: str) -> typing.NoReturn:
    """For a module's top-level import of an extra's package: run as `python -m` it exits with one
    line naming the extra; imported, it raises MissingExtraError (still a ModuleNotFoundError)."""
    extra = extra_of(err)
    if extra is None:
        raise err
    if module_name == "__main__" and not debug_requested(sys.argv):
        print(f"{prog}: error: {_extra_message(extra)}", file=sys.stderr)
        raise SystemExit(1)
    raise MissingExtraError(_extra_message(extra, prog), name=err.name) from err


def debug_requested(argv: Sequence[str]) -> bool:
    return "--debug" in argv or os.environ.get("FLOWPILOT_DEBUG", "").lower() in _TRUE


_REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # fpjax/base/cli.py
_OWN_PACKAGES = ("fpjax", "envs", "train", "export")


def _raised_by_us(err: BaseException) -> bool:
    """Whether the project's own code raised `err` (so its message was written for the user), rather
    than a library (there a traceback is what explains it)."""
    tb = err.__traceback__
    while tb is not None and tb.tb_next is not None:
        tb = tb.tb_next
    if tb is None:
        return False
    rel = os.path.relpath(os.path.abspath(tb.tb_frame.f_code.co_filename), _REPO)
    return rel.split(os.sep)[0] in _OWN_PACKAGES


def _failure(err: Exception) -> tuple[int, str, bool] | None:
    """(exit status, message, whether to offer the traceback) of an expected failure, else None."""
    if isinstance(err, ConfigError):
        return 2, str(err), True
    if isinstance(err, MissingExtraError):
        return 1, str(err), False
    if isinstance(err, ModuleNotFoundError) and extra_of(err):
        return 1, _extra_message(extra_of(err)), False
    if isinstance(err, (FileNotFoundError, FileExistsError)):
        return 1, str(err), True
    # Our own error classes (CheckpointMismatchError, ShardError, DataError, ...) and the ValueErrors and
    # non-finite stops that our code raises with a message for the user.
    ours = type(err).__module__.partition(".")[0] in _OWN_PACKAGES
    if isinstance(err, (ValueError, FloatingPointError)) and (ours or _raised_by_us(err)):
        return 1, str(err), True
    return None


def require(cfg, *fields: str) -> None:
    """Refuse a config whose required (empty by default) fields are empty, naming their flags."""
    missing = [f"--{k}" for k in fields if not getattr(cfg, k)]
    if missing:
        raise ConfigError(f"{', '.join(missing)} required (see --help)")


def run_main(main: Callable, cls=None, presets: Mapping | None = None, prog: str = "", argv=None):
    """An entry point's `__main__`: parse `argv` into `cls` (a preset plus overrides) and run
    `main(cfg)`; with no `cls`, `main(argv)` parses itself (argparse). An expected failure prints
    `prog: error: MESSAGE` and exits 2 (bad configuration) or 1; `--debug` anywhere on the command
    line, or FLOWPILOT_DEBUG=1, re-raises it with its traceback instead."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = debug_requested(argv)
    argv = [a for a in argv if a != "--debug"]
    try:
        return main(parse(cls, presets or {}, argv, prog)) if cls is not None else main(argv)
    except Exception as err:
        failure = None if debug else _failure(err)
        if failure is None:
            raise
        code, message, hint = failure
        print(f"{prog}: error: {message}", file=sys.stderr)
        if hint:
            print("(run with --debug or FLOWPILOT_DEBUG=1 for the traceback)", file=sys.stderr)
        raise SystemExit(code) from None
