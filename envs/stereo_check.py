"""`python -m envs.stereo_check`: envs.stereo's depth against the truth, as the D455 data sheet states it.

`statistics` (envs.depth_stats) compares stereo with the true depth of the same pixels
(envs.stereo.truth_from_z): fill rate, relative error by distance, at 4 m (the data sheet: RMS < 2 %),
and at depth discontinuities.
The command renders frames from random poses in training-set forests (envs.scenes stream
STEREO_STREAM, far from the streams envs.generate and train.dagger fly), writes the statistics as JSON
(command, date, device, commit) and a figure: true depth, stereo depth, error map, error by distance.
With ``--fit_noise=true`` (default) it also fits the realistic profile's noise model to these frames
(envs.sensing_fit) and records the fitted parameters and both models' statistics side by side.

Shape legend: B frames, h x w output depth (96 x 160).
"""

from __future__ import annotations

import dataclasses
import datetime
import sys

import jax
import jax.numpy as jnp
import numpy as np

from envs import camera, forest, scenes, sensing_fit
from envs.depth_stats import edge_mask, statistics  # noqa: F401  (edge_mask: this module's API too)
from envs.stereo import StereoConfig, ir_pair_batch, stereo_from_ir_batch, truth_from_z
from fpjax.base import results_io

STEREO_STREAM = 0x57E0  # scenes.stream_key path of this module's poses: far from generate/dagger streams


# --- Command line ----------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class RunConfig:
    frames: int = 64
    batch: int = 8  # frames per jitted render call
    seed: int = 0
    scene_set: str = "train"  # the forests training data fly (envs.scenes), stream STEREO_STREAM
    world: forest.WorldConfig = forest.WorldConfig()
    stereo: StereoConfig = StereoConfig()
    out: str = "results/stereo.json"
    figure: str = "results/stereo.png"  # "" for none
    fit_noise: bool = True  # also fit envs.sensing's noise model to these frames (envs.sensing_fit)

    def __post_init__(self):
        for name in ("frames", "batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"RunConfig.{name}={getattr(self, name)!r} must be >= 1")
        scenes.check(self.scene_set, "RunConfig.scene_set")


PRESETS = {"default": RunConfig(), "quick": RunConfig(frames=8, figure="")}


def random_poses(key, cfg: RunConfig):
    """One world per frame and a camera pose in it with >= 0.5 m clearance: (worlds_B, pos_Bx3, R_Bx3x3).
    Drone along the route, 0.8-2.5 m up, heading within 0.6 rad of the route, roll and pitch within 0.15."""
    from fpjax.statevec import quat_mul, yaw_quat

    n, cand = cfg.frames, 16
    k_w, k_p = jax.random.split(key)
    worlds = jax.vmap(lambda k: forest.generate(k, cfg.world))(jax.random.split(k_w, n))
    x0 = 0.5 * (cfg.world.length - cfg.world.route_length)
    lo = jnp.array([x0, -0.4 * cfg.world.width, 0.8, -0.6, -0.15, -0.15])
    hi = jnp.array([x0 + cfg.world.route_length, 0.4 * cfg.world.width, 2.5, 0.6, 0.15, 0.15])
    u = jax.random.uniform(k_p, (n, cand, 6), minval=lo, maxval=hi)
    clear = jax.vmap(lambda w, p: jax.vmap(lambda q: forest.clearance(w, q))(p))(worlds, u[..., :3])
    pick = jnp.argmax(clear >= 0.5, axis=1)  # the first candidate clear of every trunk
    s = u[jnp.arange(n), pick]

    def pose(s6):
        half = 0.5 * s6[4:6]
        roll = jnp.array([jnp.cos(half[0]), jnp.sin(half[0]), 0.0, 0.0])
        pitch = jnp.array([jnp.cos(half[1]), 0.0, jnp.sin(half[1]), 0.0])
        q = quat_mul(quat_mul(yaw_quat(s6[3]), pitch), roll)
        return camera.camera_pose(s6[:3], q, camera.CameraConfig())

    pos, rot = jax.vmap(pose)(s)
    return worlds, pos, rot


def _figure(path: str, stereo_hxw, truth_hxw, stats: dict, max_range: float) -> str:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return "matplotlib not installed: no figure"
    fig, ax = plt.subplots(1, 4, figsize=(17, 3.4))
    for a, img, title in ((ax[0], truth_hxw, "true depth (m)"), (ax[1], stereo_hxw, "stereo depth (m)")):
        fig.colorbar(a.imshow(img, vmin=0, vmax=max_range, cmap="turbo"), ax=a, shrink=0.8)
        a.set_title(title)
    both = (truth_hxw > 0) & (stereo_hxw > 0)
    err = np.where(both, stereo_hxw - truth_hxw, np.nan)
    fig.colorbar(ax[2].imshow(err, vmin=-0.3, vmax=0.3, cmap="coolwarm"), ax=ax[2], shrink=0.8)
    ax[2].set_title("stereo - true (m), grey: no stereo")
    ax[2].set_facecolor("0.6")
    rows = [r for r in stats["by_distance"] if r.get("rms_rel") is not None]
    mid = [0.5 * (r["lo_m"] + r["hi_m"]) for r in rows]
    ax[3].plot(mid, [100 * r["rms_rel"] for r in rows], "o-", label="RMS relative error")
    ax[3].plot(mid, [100 * r["median_abs_rel"] for r in rows], "s--", label="median |relative error|")
    ax[3].plot([4.0], [2.0], "r*", ms=12, label="D455 data sheet: < 2 % at 4 m")
    ax[3].set(xlabel="true depth (m)", ylabel="%", yscale="log", title="error against distance")
    ax[3].legend(fontsize=8)
    for a in ax[:3]:
        a.set_xticks([])
        a.set_yticks([])
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return f"figure written to {path}"


def noise_model_record(stereo_b, truth_b, stats: dict, max_range: float) -> dict:
    """envs.sensing_fit on these frames: the fitted parameters, the search, and the stereo statistics
    beside the fitted model's and the current default's."""
    from envs import sensing

    fitted, search = sensing_fit.fit(stereo_b, truth_b)
    out = {"fitted": {**dataclasses.asdict(fitted.depth), "edge_fatten_px": fitted.edge_fatten_px},
           "search": search}  # fmt: skip
    for name, cfg in (("fitted", fitted), ("default", sensing.SensingConfig())):
        model = statistics(sensing_fit.model_depth(truth_b, cfg), truth_b, max_range)
        out[f"stereo_vs_{name}"] = sensing_fit.compare(stats, model)
    return out


def main(cfg: RunConfig) -> dict:
    import time

    sc = cfg.stereo
    key = scenes.stream_key(cfg.seed, cfg.scene_set, STEREO_STREAM)
    k_pose, k_noise = jax.random.split(key)
    worlds, pos, rot = random_poses(k_pose, cfg)
    stereo_l, truth_l, t_render, t_match = [], [], 0.0, 0.0
    for i, lo in enumerate(range(0, cfg.frames, cfg.batch)):
        sl = slice(lo, min(lo + cfg.batch, cfg.frames))
        w = jax.tree.map(lambda a, sl=sl: a[sl], worlds)
        if i == 0:  # compile outside the timing
            jax.block_until_ready(ir_pair_batch(w, pos[sl], rot[sl], sc, k_noise))
        t0 = time.perf_counter()
        left, right, truth = jax.block_until_ready(
            ir_pair_batch(w, pos[sl], rot[sl], sc, jax.random.fold_in(k_noise, i))
        )
        t1 = time.perf_counter()
        stereo_l.append(stereo_from_ir_batch(left, right, sc))
        t_match += time.perf_counter() - t1
        t_render += t1 - t0
        truth_l.append(truth_from_z(truth, sc))
    stereo_b, truth_b = np.concatenate(stereo_l), np.concatenate(truth_l)
    stats = statistics(stereo_b, truth_b, sc.max_range)
    dev = jax.devices()[0]
    result = {
        "command": " ".join(["python -m envs.stereo_check"] + sys.argv[1:]),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "device": "CPU" if dev.platform == "cpu" else dev.device_kind,
        "commit": results_io.git_commit(),
        "frames": cfg.frames,
        "scene_set": cfg.scene_set,
        "config": dataclasses.asdict(cfg),
        "min_range_m": sc.min_range,
        "focal_px": sc.focal,
        "timing": {
            "render_s_per_frame": t_render / cfg.frames,
            "match_s_per_frame": t_match / cfg.frames,
            "threads": sc.threads,
        },
        "statistics": stats,
    }
    if cfg.fit_noise:
        result["noise_model"] = noise_model_record(stereo_b, truth_b, stats, sc.max_range)
    results_io.write_json_atomic(cfg.out, result)
    if cfg.figure:
        result["figure"] = _figure(cfg.figure, stereo_b[0], truth_b[0], stats, sc.max_range)
        print(f"stereo_check: {result['figure']}")
    if cfg.fit_noise:
        nm = result["noise_model"]
        print(
            "stereo_check: noise model fitted: " + ", ".join(f"{k} {v:.4g}" for k, v in nm["fitted"].items())
        )
        for k, (st, md) in nm["stereo_vs_fitted"].items():
            print(f"stereo_check:   {k:24s} stereo {st if st is None else round(st, 4)}  "
                  f"model {md if md is None else round(md, 4)}")  # fmt: skip
    a, f4, nan = stats["all"], stats["at_4m"], float("nan")
    per = 1e3 / cfg.frames
    print(
        f"stereo_check: {cfg.frames} frames, fill {a['fill_rate']:.3f}, RMS rel {a.get('rms_rel', nan):.4f}, "
        f"at 4 m {f4.get('rms_rel', nan):.4f} ({f4['true_px']} px); render {t_render * per:.0f} ms/frame, "
        f"match {t_match * per:.0f} ms/frame; {cfg.out}"
    )
    return result


if __name__ == "__main__":
    from fpjax.base import cli

    cli.run_main(main, RunConfig, PRESETS, prog="envs.stereo_check")
