"""Typed `--key=value` command lines over frozen dataclass configs with named presets.

Every entry point is `main(cfg)`; `parse(ConfigClass, PRESETS, argv)` builds the config:
`--preset=NAME` picks a registry entry (default: the first), then each `--field=value` (or
`--section.field=value` for nested dataclasses) overrides one field, converted to the field's
declared type. `--section=NAME` replaces a whole nested config by the preset NAME of the module
that defines its class (`--model=tiny` takes fpjax.model.PRESETS["tiny"]); field overrides of that
section apply on top, whatever their order. Unknown keys and bad values raise a clear error naming
the key and value.
"""

from __future__ import annotations

import dataclasses
import sys
import types
import typing
from collections.abc import Mapping, Sequence

_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off"}


class ConfigError(ValueError):
    pass


def _convert(text: str, tp, key: str):
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if text.lower() in ("none", "null", ""):
            return None
        return _convert(text, args[0], key)
    if origin is tuple:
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


def override(cfg, key: str, text: str):
    """Return a copy of `cfg` with the dotted field `key` set from its string form."""
    head, _, rest = key.partition(".")
    types_ = _field_types(type(cfg))
    if head not in types_:
        raise ConfigError(f"unknown option --{key} for {type(cfg).__name__}; see --help")
    value = getattr(cfg, head)
    if rest:
        if not dataclasses.is_dataclass(value):
            raise ConfigError(f"--{key}: {head} is not a section")
        return dataclasses.replace(cfg, **{head: override(value, rest, text)})
    if dataclasses.is_dataclass(value):
        return dataclasses.replace(cfg, **{head: _section_preset(type(value), text, key)})
    return dataclasses.replace(cfg, **{head: _convert(text, types_[head], key)})


_PRESET_KEY = "\0preset"  # a section's own value inside the override tree (no field has this name)


def _section_preset(cls, name: str, key: str):
    """The preset `name` of a nested config class, from its module's PRESETS registry."""
    registry = getattr(sys.modules.get(cls.__module__), "PRESETS", {})
    choices = [k for k, v in registry.items() if isinstance(v, cls)]
    if name not in choices:
        raise ConfigError(
            f"--{key}={name!r}: {cls.__name__} has no such preset; choose one of {choices} "
            f"or set its fields as --{key}.FIELD=VALUE"
        )
    return registry[name]


def _help_lines(cfg, prefix: str = "") -> list[str]:
    lines = []
    for name, tp in _field_types(type(cfg)).items():
        value = getattr(cfg, name)
        if dataclasses.is_dataclass(value):
            lines += _help_lines(value, f"{prefix}{name}.")
        else:
            tname = getattr(tp, "__name__", str(tp))
            lines.append(f"  --{prefix}{name}={value!r}  ({tname})")
    return lines


def parse(cls, presets: Mapping[str, object], argv: Sequence[str] | None = None, prog: str = ""):
    """Preset plus overrides -> a frozen config of type `cls`. `--help` prints the fields and exits."""
    argv = list(sys.argv[1:] if argv is None else argv)
    names = list(presets)
    preset = names[0]
    pairs = []
    for arg in argv:
        if arg in ("-h", "--help"):
            base = presets[preset]
            print(f"usage: python -m {prog} [--preset=NAME] [--key=value ...]")
            print(f"presets: {', '.join(names)} (default {preset})")
            print("options (defaults of the default preset):")
            print("\n".join(_help_lines(base)))
            raise SystemExit(0)
        if not arg.startswith("--") or "=" not in arg:
            raise ConfigError(f"expected --key=value, got {arg!r}")
        key, _, text = arg[2:].partition("=")
        if key == "preset":
            if text not in presets:
                raise ConfigError(f"--preset={text!r}: unknown preset; choose one of {names}")
            preset = text
        else:
            pairs.append((key, text))
    cfg = presets[preset]
    if not isinstance(cfg, cls):
        raise ConfigError(f"preset {preset!r} is not a {cls.__name__}")
    return apply_overrides(cfg, pairs)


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
        raise ConfigError(
            f"{type(cfg).__name__} {', '.join('--' + prefix + k for k in tree)}: {err}"
        ) from None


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
