"""The JAX -> torch name map, and a checkpoint reader that needs numpy alone.

``name_map(model_cfg, enc_cfg)`` lists every parameter of the deployment graph: where it lives in
the fpjax trees (fpjax.model.init, fpjax.distill.init), its torch state-dict key in
export.torch_model.Planner, and the shape the config implies (fpjax.base.model_spec's table). Both
libraries store linear weights (out, in) and conv weights OIHW, so no array is transposed; the
table is written out rather than derived from either side so that a renamed or reshaped parameter
on one side fails loudly (tests/test_export.py checks it against both trees).

Checkpoints are fpjax.checkpoint step directories of a train.loop run: TrainState arrays under
'/'-joined keys in arrays.npz, parameters under 'params/', their EMA under 'opt/ema/'
(bfloat16 leaves stored as uint16 bits, widened here exactly), the run config in config.json.
"""

from __future__ import annotations

import json
import os
import re
import zipfile
from pathlib import Path
from typing import NamedTuple

import numpy as np

from export import spec
from fpjax.base import model_spec as ms

WEIGHTS = {"ema": "opt/ema/", "raw": "params/"}
_STEP_RE = re.compile(r"^step_(\d{8,})$")


class Entry(NamedTuple):
    source: str  # "model" (the MoT checkpoint) or "encoder" (the distilled-encoder checkpoint)
    jax_key: str  # '/'-joined key in the fpjax parameter tree
    torch_key: str  # key in Planner.state_dict()
    shape: tuple[int, ...]


def name_map(model_cfg: ms.ModelConfig, enc_cfg: ms.DistillConfig) -> list[Entry]:
    """All parameters of Planner: model ``k`` -> ``model.k``, encoder ``k`` -> ``encoder.k`` ('/' -> '.')."""
    entries = []
    shapes_of = (("model", ms.model_shapes(model_cfg)), ("encoder", ms.encoder_shapes(enc_cfg)))
    for source, shapes in shapes_of:
        entries += [Entry(source, k, f"{source}.{k.replace('/', '.')}", s) for k, s in shapes.items()]
    return entries


# ------------------------------------------------------------------ checkpoints, numpy only
def resolve_step_dir(path) -> Path:
    """A step directory as given, or the newest complete step of a run directory."""
    path = Path(path)
    if (path / "manifest.json").is_file():
        return path
    root = path / "ckpt"
    steps = sorted(
        int(m.group(1)) for d in (root.iterdir() if root.is_dir() else []) if (m := _STEP_RE.match(d.name))
        if (d / "manifest.json").is_file()
    )  # fmt: skip
    if not steps:
        raise FileNotFoundError(f"{path} is neither a checkpoint step directory nor a run with checkpoints")
    return root / f"step_{steps[-1]:08d}"


def _leaves(node: dict):
    if node["type"] == "array":
        yield node
    elif node["type"] in ("dict", "namedtuple", "list", "tuple"):
        children = node["children"]
        for child in children.values() if isinstance(children, dict) else children:
            yield from _leaves(child)


def read_arrays(step_dir: Path, prefix: str) -> dict[str, np.ndarray]:
    """Arrays whose key starts with ``prefix``, keyed without it, as float32 where floating."""
    with open(step_dir / "manifest.json") as f:
        manifest = json.load(f)
    if manifest.get("format") != "fpjax-ckpt":
        raise spec.ConfigMismatchError(f"{step_dir} is not an fpjax checkpoint")
    nodes = {n["key"]: n for n in _leaves(manifest["tree"]) if n["key"].startswith(prefix)}
    if not nodes:
        raise spec.ConfigMismatchError(f"{step_dir} holds no arrays under {prefix!r}")
    out = {}
    with zipfile.ZipFile(step_dir / "arrays.npz") as zf:
        for key, node in nodes.items():
            with zf.open(key + ".npy") as member:
                arr = np.lib.format.read_array(member, allow_pickle=False)
            if node["dtype"] == "bfloat16":  # the upper half of a float32: widening is exact
                arr = (arr.astype(np.uint32) << 16).view(np.float32)
            out[key[len(prefix) :]] = arr.astype(np.float32) if arr.dtype.kind == "f" else arr
    return out


def read_config(step_dir: Path) -> dict:
    with open(step_dir / "config.json") as f:
        return json.load(f)


def model_config(run_cfg: dict, what: str) -> ms.ModelConfig:
    """The MoT config of a train.wam run (WAMTrainConfig: "model"; Phase2Config: "wam" -> "model")."""
    section = run_cfg.get("model", run_cfg.get("wam", {}).get("model"))
    if section is None:
        raise spec.ConfigMismatchError(f"{what}: config.json has no 'model' section (not a train.wam run?)")
    return spec.from_dict(ms.ModelConfig, section, f"{what} model config")


def encoder_config(run_cfg: dict, what: str) -> ms.DistillConfig:
    """The distilled-encoder config of a train.distill run (DistillTrainConfig: "encoder")."""
    if "encoder" not in run_cfg:
        raise spec.ConfigMismatchError(
            f"{what}: config.json has no 'encoder' section (not a train.distill run?)"
        )
    return spec.from_dict(ms.DistillConfig, run_cfg["encoder"], f"{what} encoder config")


def check_shapes(arrays: dict, shapes: dict, what: str, cfg) -> None:
    """Refuses arrays that do not match the config: missing, unexpected or differently shaped keys."""
    missing = sorted(set(shapes) - set(arrays))
    extra = sorted(set(arrays) - set(shapes))
    wrong = [f"{k} {arrays[k].shape} != {shapes[k]}" for k in sorted(shapes) if k in arrays and
             tuple(arrays[k].shape) != tuple(shapes[k])]  # fmt: skip
    if missing or extra or wrong:
        parts = [f"missing {missing[:4]}"] * bool(missing) + [f"unexpected {extra[:4]}"] * bool(extra)
        parts += [f"shapes {wrong[:4]}"] * bool(wrong)
        raise spec.ConfigMismatchError(
            f"{what}: the arrays do not match the config in its config.json ({cfg}): " + "; ".join(parts)
        )


def read_latent_stats(vae_dir) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel (mean, std) of the VAE latents, from a train.vae run's latent_stats.json."""
    path = os.path.join(vae_dir, "latent_stats.json")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path} missing: pass --vae=DIR, the train.vae run the model was trained on")
    with open(path) as f:
        stats = json.load(f)
    return np.asarray(stats["mean"], np.float32), np.asarray(stats["std"], np.float32)
