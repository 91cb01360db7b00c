"""The explicit JAX -> torch name map, and a checkpoint reader that needs numpy alone.

``name_map(model_cfg, enc_cfg)`` lists every parameter of the deployment graph: where it lives in
the fpjax trees (fpjax.model.init, fpjax.distill.init), its torch state-dict key in
export.torch_model.Planner, and the shape the config implies. Both libraries store linear weights
(out, in) and conv weights OIHW, so no array is transposed; the map is written out rather than
derived from either side so that a renamed or reshaped parameter on one side fails loudly here
(tests/test_export.py checks it against both trees).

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

WEIGHTS = {"ema": "opt/ema/", "raw": "params/"}
_STEP_RE = re.compile(r"^step_(\d{8,})$")


class Entry(NamedTuple):
    source: str  # "model" (the MoT checkpoint) or "encoder" (the distilled-encoder checkpoint)
    jax_key: str  # '/'-joined key in the fpjax parameter tree
    torch_key: str  # key in Planner.state_dict()
    shape: tuple[int, ...]


def _linear(prefix: str, d_in: int, d_out: int, bias: bool = True) -> dict:
    out = {f"{prefix}/weight": (d_out, d_in)}
    if bias:
        out[f"{prefix}/bias"] = (d_out,)
    return out


def _conv(prefix: str, c_in: int, c_out: int, k: int) -> dict:
    return {f"{prefix}/weight": (c_out, c_in, k, k), f"{prefix}/bias": (c_out,)}


def _block(prefix: str, cfg: spec.MoTConfig, d: int) -> dict:
    a, f = cfg.n_heads * cfg.head_dim, cfg.hidden(d)
    out = _linear(f"{prefix}/adaln/linear", d, 6 * d)
    out |= _linear(f"{prefix}/attn/qkv", d, 3 * a) | _linear(f"{prefix}/attn/proj", a, d)
    if cfg.qk_norm:
        out |= {
            f"{prefix}/attn/q_norm/weight": (cfg.head_dim,),
            f"{prefix}/attn/k_norm/weight": (cfg.head_dim,),
        }
    if cfg.ffn == "swiglu":
        for name, (i, o) in {"w1": (d, f), "w2": (f, d), "w3": (d, f)}.items():
            out |= _linear(f"{prefix}/mlp/{name}", i, o, bias=False)
    else:
        out |= _linear(f"{prefix}/mlp/fc1", d, f) | _linear(f"{prefix}/mlp/fc2", f, d)
    return out


def _head(prefix: str, d: int, d_out: int) -> dict:
    return _linear(f"{prefix}/adaln/linear", d, 2 * d) | _linear(f"{prefix}/linear", d, d_out)


def _time_embed(prefix: str, d: int, freq_dim: int) -> dict:
    return _linear(f"{prefix}/fc1", freq_dim, d) | _linear(f"{prefix}/fc2", d, d)


def mot_shapes(cfg: spec.MoTConfig) -> dict[str, tuple[int, ...]]:
    """Every leaf of fpjax.model.init(key, cfg) and its shape."""
    da, P = cfg.d_action, cfg.patch_dim
    out = _time_embed("t_embed_action", da, cfg.time_freq_dim)
    out |= _linear("state_in", spec.STATE_DIM, da) | _linear("speed_in", 1, da)
    out |= _linear("prev_in", 3 * spec.N_PREV, da) | {"prev_null": (da,)} | _linear("action_in", 3, da)
    out |= {"action_pos": (spec.N_FREE, da), "registers": (cfg.n_registers, da)}
    out |= _head("action_out", da, 3)
    if cfg.video:
        dv = cfg.d_video
        out |= _linear("video_in", P, dv) | {"video_type": (2, dv)}
        out |= _time_embed("t_embed_video", dv, cfg.time_freq_dim) | _head("video_out", dv, P)
    else:
        out |= _linear("cond_in", P, da)
    dims = {"video": cfg.d_video, "action": da}
    for i in range(cfg.n_layers):
        for s in cfg.streams:
            out |= _block(f"blocks/{i}/{s}", cfg, dims[s])
    return out


def encoder_shapes(cfg: spec.EncoderConfig) -> dict[str, tuple[int, ...]]:
    """Every leaf of fpjax.distill.init(key, cfg) and its shape."""
    out, c = {}, 2
    for i, w in enumerate(cfg.widths):
        out |= _conv(f"stages/{i}/down", c, w, 3)
        res = f"stages/{i}/res"
        out |= {f"{res}/norm1/weight": (w,), f"{res}/norm2/weight": (w,)}
        out |= _conv(f"{res}/conv1", w, w, 3) | _conv(f"{res}/conv2", w, w, 3)
        c = w
    return out | {"norm_out/weight": (c,)} | _conv("conv_out", c, cfg.latent_channels, 1)


def name_map(model_cfg: spec.MoTConfig, enc_cfg: spec.EncoderConfig) -> list[Entry]:
    """All parameters of Planner: model ``k`` -> ``model.k``, encoder ``k`` -> ``encoder.k`` ('/' -> '.')."""
    entries = []
    for source, shapes in (("model", mot_shapes(model_cfg)), ("encoder", encoder_shapes(enc_cfg))):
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


def model_config(run_cfg: dict, what: str) -> spec.MoTConfig:
    """The MoT config of a train.wam run (WAMTrainConfig: "model"; Phase2Config: "wam" -> "model")."""
    section = run_cfg.get("model", run_cfg.get("wam", {}).get("model"))
    if section is None:
        raise spec.ConfigMismatchError(f"{what}: config.json has no 'model' section (not a train.wam run?)")
    return spec.from_dict(spec.MoTConfig, section, f"{what} model config")


def encoder_config(run_cfg: dict, what: str) -> spec.EncoderConfig:
    """The distilled-encoder config of a train.distill run (DistillTrainConfig: "encoder")."""
    if "encoder" not in run_cfg:
        raise spec.ConfigMismatchError(
            f"{what}: config.json has no 'encoder' section (not a train.distill run?)"
        )
    return spec.from_dict(spec.EncoderConfig, run_cfg["encoder"], f"{what} encoder config")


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
