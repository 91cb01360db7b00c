"""`python -m export.torch`: fpjax checkpoints -> one PyTorch file holding the deployment path.

    python -m export.torch --ckpt=runs/phase2 --distill=runs/distill --out=flowpilot.pt \\
        [--vae=runs/vae] [--weights=ema|raw] [--mode=full|frozen] [--steps=N] [--shift=S] [--preset=base]

``--ckpt`` is a train.phase2 (or phase1) run directory or one of its step directories, ``--distill``
a train.distill run (or step) directory, ``--vae`` the train.vae run whose latent_stats.json
standardises the latents (default: the run's own ``vae_run``). The EMA weights are exported unless
``--weights=raw``. The sampler is the run's own (``sample_steps``, ``sample_shift`` of its config,
as train.evaluate's Policy reads them) unless ``--steps`` / ``--shift`` override it. A checkpoint
is refused, with the reason, when its config has fields this exporter does not know or lacks some,
its arrays do not fit its config, the encoder does not produce the model's latent, the two runs
name different VAEs, or ``--preset`` differs.

The file (torch.save of plain containers, ``torch.load(weights_only=True)`` safe) holds the two
configs, the sampler settings and the Planner state dict; ``load(path)`` rebuilds the Planner
with ``load_state_dict(strict=True)``.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import zipfile

import numpy as np

from export import names, spec
from fpjax.base import cli
from fpjax.base import model_spec as ms

try:
    import torch

    from export.torch_model import Planner
except ModuleNotFoundError as err:  # `python -m export.torch` without the extra: one line, no traceback
    cli.on_import_error(err, "export.torch", __name__)

FORMAT, VERSION = "flowpilot-torch", 1


def _vae_run(run_cfg: dict):
    return run_cfg.get("vae_run") or run_cfg.get("wam", {}).get("vae_run") or None


# Runs saved before WAMTrainConfig.sample_shift existed sampled on the uniform grid (fpjax.flow.SAMPLE_SHIFT).
_SHIFT_BEFORE_FIELD = 1.0


def _sampler(run_cfg: dict, steps, shift, what: str) -> tuple[int, float]:
    """The run's sampler settings (an argument that is not None overrides), as its planner was evaluated."""
    sec = run_cfg["wam"] if isinstance(run_cfg.get("wam"), dict) else run_cfg  # a Phase2Config nests it
    if steps is None:
        if "sample_steps" not in sec:
            raise spec.ConfigMismatchError(f"{what} records no sample_steps: pass --steps=N")
        steps = sec["sample_steps"]
    if shift is None:
        shift = sec.get("sample_shift", _SHIFT_BEFORE_FIELD)
    if int(steps) < 1 or float(shift) <= 0:
        raise spec.ConfigMismatchError(
            f"{what}: the sampler needs steps >= 1 and shift > 0, got {steps}, {shift}"
        )
    return int(steps), float(shift)


def _check_preset(model_cfg: ms.ModelConfig, preset: str, what: str) -> None:
    if preset not in ms.MODEL_PRESETS:
        raise spec.ConfigMismatchError(f"unknown preset {preset!r}; known: {sorted(ms.MODEL_PRESETS)}")
    want, got = dataclasses.asdict(ms.MODEL_PRESETS[preset]), dataclasses.asdict(model_cfg)
    diff = {k: (got[k], want[k]) for k in want if got.get(k) != want[k]}
    if diff:
        shown = ", ".join(f"{k}={g!r} (preset {w!r})" for k, (g, w) in diff.items())
        raise spec.ConfigMismatchError(f"{what} is not the {preset!r} preset: {shown}")


def _read(read, step_dir, *args):
    """names.read_config / read_arrays, a damaged checkpoint refused by path: the zipfile and json
    errors of a truncated file name none."""
    try:
        return read(step_dir, *args)
    except spec.ConfigMismatchError:
        raise
    except (zipfile.BadZipFile, EOFError, KeyError, ValueError) as err:
        raise spec.ConfigMismatchError(
            f"checkpoint {step_dir} is corrupt ({type(err).__name__}: {err}); export an earlier step "
            "directory of the run instead"
        ) from None


def convert(ckpt, distill, *, vae=None, weights="ema", preset=None, steps=None, shift=None, mode="full"):
    """Reads, checks and maps both checkpoints -> the export bundle (a dict, see the module docstring).
    ``steps`` / ``shift``: None takes the run's ``sample_steps`` / ``sample_shift``."""
    if weights not in names.WEIGHTS:
        raise ValueError(f"weights must be one of {sorted(names.WEIGHTS)}, got {weights!r}")
    mot_dir, enc_dir = names.resolve_step_dir(ckpt), names.resolve_step_dir(distill)
    mot_run, enc_run = _read(names.read_config, mot_dir), _read(names.read_config, enc_dir)
    model_cfg = names.model_config(mot_run, f"checkpoint {mot_dir}")
    enc_cfg = names.encoder_config(enc_run, f"encoder checkpoint {enc_dir}")
    if preset:
        _check_preset(model_cfg, preset, f"checkpoint {mot_dir}")
    mot = _read(names.read_arrays, mot_dir, names.WEIGHTS[weights])
    names.check_shapes(mot, ms.model_shapes(model_cfg), f"checkpoint {mot_dir}", model_cfg)
    enc = _read(names.read_arrays, enc_dir, names.WEIGHTS[weights])
    names.check_shapes(enc, ms.encoder_shapes(enc_cfg), f"encoder checkpoint {enc_dir}", enc_cfg)
    vae = vae or _vae_run(mot_run)
    if not vae:
        raise spec.ConfigMismatchError(
            f"{mot_dir} names no vae_run: pass --vae=DIR for the latent statistics"
        )
    teacher = _vae_run(enc_run)
    if teacher and os.path.realpath(teacher) != os.path.realpath(vae):
        raise spec.ConfigMismatchError(
            f"the encoder in {enc_dir} was distilled from the VAE {teacher}, "
            f"but the model's latents come from {vae}"
        )
    mean, std = names.read_latent_stats(vae)
    spec.check_compatible(model_cfg, enc_cfg, mean, std)
    arrays = {"model": mot, "encoder": enc}
    state = {e.torch_key: torch.from_numpy(np.array(arrays[e.source][e.jax_key])) for e in
             names.name_map(model_cfg, enc_cfg)}  # fmt: skip
    state |= {"latent_mean": torch.from_numpy(mean), "latent_std": torch.from_numpy(std)}
    steps, shift = _sampler(mot_run, steps, shift, f"checkpoint {mot_dir}")
    bundle = {
        "format": FORMAT,
        "version": VERSION,
        "model_config": dataclasses.asdict(model_cfg),
        "encoder_config": dataclasses.asdict(enc_cfg),
        "sampler": {"steps": steps, "shift": shift, "mode": mode},
        "source": {"ckpt": str(mot_dir), "distill": str(enc_dir), "vae": str(vae), "weights": weights},
        "state_dict": state,
    }
    build(bundle)  # the strict load, so a bad bundle is never written
    return bundle


def build(bundle: dict, *, mode=None, return_future=False, dtype=torch.float32) -> Planner:
    """The Planner of a bundle, loaded with strict=True; ``mode`` overrides the sampler's."""
    if bundle.get("format") != FORMAT or bundle.get("version") != VERSION:
        raise spec.ConfigMismatchError(f"not a {FORMAT} v{VERSION} file (format {bundle.get('format')!r})")
    model_cfg = spec.from_dict(ms.ModelConfig, bundle["model_config"], "exported model config")
    enc_cfg = spec.from_dict(ms.DistillConfig, bundle["encoder_config"], "exported encoder config")
    s = bundle["sampler"]
    planner = Planner(
        model_cfg,
        enc_cfg,
        steps=s["steps"],
        shift=s["shift"],
        mode=mode or s["mode"],
        return_future=return_future,
    )
    planner.load_state_dict(bundle["state_dict"], strict=True)
    return planner.set_compute_dtype(dtype).fold().eval()


def save(bundle: dict, path) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    torch.save(bundle, tmp)
    os.replace(tmp, path)  # never a half-written model file under the real name


def load(path, **kw) -> Planner:
    return build(torch.load(path, map_location="cpu", weights_only=True), **kw)


def random_bundle(model_cfg: ms.ModelConfig, enc_cfg: ms.DistillConfig, *, steps: int, shift: float, seed=0):
    """A bundle with torch's random init, for latency measurements where weights do not matter."""
    torch.manual_seed(seed)
    planner = Planner(model_cfg, enc_cfg, steps=steps, shift=shift)
    return {
        "format": FORMAT,
        "version": VERSION,
        "model_config": dataclasses.asdict(model_cfg),
        "encoder_config": dataclasses.asdict(enc_cfg),
        "sampler": {"steps": steps, "shift": float(shift), "mode": "full"},
        "source": {"random_init_seed": seed},
        "state_dict": planner.state_dict(),
    }


@dataclasses.dataclass(frozen=True)
class TorchExportConfig:
    ckpt: str = ""  # train.phase2 (or phase1) run or step directory (required)
    distill: str = ""  # train.distill run or step directory (required)
    out: str = ""  # output file, .pt (required)
    vae: str = ""  # train.vae run with latent_stats.json (empty: the run's vae_run)
    weights: str = "ema"  # ema or raw
    mode: str = "full"  # the sampler: full or frozen
    steps: int | None = None  # Euler steps (none: the run's sample_steps)
    shift: float | None = None  # sampler grid shift (none: the run's sample_shift)
    preset: str = ""  # set by --preset=NAME: refuse unless the model config equals that preset

    def __post_init__(self):
        if self.weights not in names.WEIGHTS:
            raise ValueError(f"weights must be one of {sorted(names.WEIGHTS)}, got {self.weights!r}")
        if self.mode not in ("full", "frozen"):
            raise ValueError(f"mode must be full or frozen, got {self.mode!r}")


# --preset=NAME also checks the checkpoint against fpjax.base.model_spec's preset NAME; "any" checks none.
PRESETS = {"any": TorchExportConfig()} | {k: TorchExportConfig(preset=k) for k in ms.MODEL_PRESETS}


def main(cfg: TorchExportConfig) -> str:
    cli.require(cfg, "ckpt", "distill", "out")
    try:
        bundle = convert(
            cfg.ckpt,
            cfg.distill,
            vae=cfg.vae or None,
            weights=cfg.weights,
            preset=cfg.preset or None,
            steps=cfg.steps,
            shift=cfg.shift,
            mode=cfg.mode,
        )
    except (spec.ConfigMismatchError, FileNotFoundError) as err:
        sys.exit(f"export.torch: refused: {err}")
    save(bundle, cfg.out)
    n = {
        k: sum(v.numel() for key, v in bundle["state_dict"].items() if key.startswith(k))
        for k in ("model", "encoder")
    }
    print(
        f"export.torch: wrote {cfg.out} (MoT {n['model']:,} + encoder {n['encoder']:,} parameters, "
        f"{bundle['sampler']['steps']}-step {cfg.mode} sampler, {cfg.weights} weights of "
        f"{bundle['source']['ckpt']})"
    )
    return cfg.out


if __name__ == "__main__":
    cli.run_main(main, TorchExportConfig, PRESETS, prog="export.torch")
