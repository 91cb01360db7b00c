"""The exporter's checks on a config, without JAX or torch: strict reading and compatibility.

The model itself (configs, constants, token layout, parameter shapes) is fpjax.base.model_spec, the
JAX-free module that fpjax builds from too, so the onboard side never mirrors it by hand.
``from_dict`` reads a config saved in a checkpoint or an exported file and refuses one with fields
this code does not know (written by a newer model, which this exporter would silently get wrong) or
lacks; ``check_compatible`` refuses an encoder, latent statistics and model that do not fit.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Mapping

import numpy as np

from fpjax.base import model_spec as ms


class ConfigMismatchError(ValueError):
    """A checkpoint or exported file whose config does not fit this exporter or its arrays."""


def from_dict(cls, data: Mapping, what: str):
    """``cls`` from a JSON dict with exactly its fields (JSON lists become tuples)."""
    if not isinstance(data, Mapping):
        raise ConfigMismatchError(
            f"{what}: expected a dict of {cls.__name__} fields, got {type(data).__name__}"
        )
    names = {f.name for f in dataclasses.fields(cls)}
    unknown, missing = sorted(set(data) - names), sorted(names - set(data))
    if unknown or missing:
        parts = [f"unknown fields {unknown} (written by a newer model than this code)"] if unknown else []
        parts += [f"missing fields {missing}"] if missing else []
        raise ConfigMismatchError(f"{what} does not match this code's {cls.__name__}: " + "; ".join(parts))
    hints = typing.get_type_hints(cls)
    kw = {}
    for name, value in data.items():
        if typing.get_origin(hints[name]) is tuple:
            value = tuple(value)
        elif hints[name] is float and isinstance(value, int):
            value = float(value)
        kw[name] = value
    try:
        return cls(**kw)
    except ValueError as err:  # the config's own validation (fpjax.base.model_spec)
        raise ConfigMismatchError(f"{what}: {err}") from None


def check_compatible(model: ms.ModelConfig, enc: ms.DistillConfig, latent_mean, latent_std) -> None:
    """The encoder must produce the model's V_c latent, and the statistics must fit its channels."""
    problems = []
    if enc.latent_channels != model.latent_channels:
        problems.append(f"encoder latent_channels={enc.latent_channels}, model {model.latent_channels}")
    if enc.latent_hw() != tuple(model.latent_hw):
        problems.append(f"encoder latent grid {enc.latent_hw()} from {ms.DEPTH_HW}, model {model.latent_hw}")
    for name, x in (("mean", latent_mean), ("std", latent_std)):
        if np.shape(x) != (model.latent_channels,):
            problems.append(f"latent {name} has shape {np.shape(x)}, want ({model.latent_channels},)")
    if np.shape(latent_std) == (model.latent_channels,) and not np.all(np.asarray(latent_std) > 0):
        problems.append("latent std must be > 0")
    if problems:
        raise ConfigMismatchError("encoder, latent statistics and model do not fit: " + "; ".join(problems))
