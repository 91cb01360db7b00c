"""Throughput benchmark: ``python -m envs.bench [--worlds=1,64,1024,8192] [--quick=true]``.

For each world count B it times, on the device JAX has:
- depth frames/s of envs.depth (B different forests, one camera each, random poses along the route);
- physics steps/s: mjx.step under the 100 Hz controller, 50 steps (one replan interval) per call;
- env steps/s: a full envs.env step (control, physics, collision, render, state vector);
- depth frames/s of the renderer ``--backend`` picks (CameraConfig.backend, default auto: the Pallas
  one on a GPU) and, with ``--compare=on`` (default on a GPU), the other backend's on the same scenes,
  their ratio, largest difference and hit/miss agreement;
- optionally (``--profile_dir``) a kernel table of the render (fpjax.trace_summary);
- optionally (``--warp=true``) the second backend, MJX's Warp renderer (envs.depth_warp), on the same scenes;
- the brute-force baseline: every pixel ray-cast with `mjx.ray` against every geom of an MjModel of the
  same scene with capsule trunks (mjx.ray has no cylinders), and our renderer on that identical
  scene, giving the speed-up ratio. The baseline's world count is capped (``--baseline_max``): its
  memory grows as B x pixels x geoms.

``--quick=true`` runs 1 and 8 worlds with one timed repetition: seconds on a CPU.

Shape legend: B worlds, P pixels, G geoms.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from envs import camera, controller, depth, env, forest, quadrotor, scenery
from fpjax import bernstein as bz
from fpjax import statevec as sv
from fpjax import trace_summary
from fpjax.base import cli


def _time(fn, *args, reps: int):
    """Seconds per call after one warm-up (compile) call."""
    jax.block_until_ready(fn(*args))
    t0 = time.perf_counter()
    for _ in range(reps):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / reps


def _poses(key, worlds: forest.World, cfg: forest.WorldConfig):
    """Random camera poses along each route: x along it, y, z, yaw, small roll and pitch."""
    b = worlds.start_x3.shape[0]
    k = jax.random.split(key, 4)
    x = worlds.start_x3[:, 0] + jax.random.uniform(k[0], (b,), maxval=cfg.route_length)
    y = jax.random.uniform(k[1], (b,), minval=-3.0, maxval=3.0)
    z = jax.random.uniform(k[2], (b,), minval=1.0, maxval=2.5)
    yaw, roll, pitch = jax.random.uniform(k[3], (3, b), minval=-0.4, maxval=0.4)
    half = 0.5 * jnp.stack([roll, pitch, yaw], 0)
    qx = jnp.stack([jnp.cos(half[0]), jnp.sin(half[0]), 0 * x, 0 * x], -1)
    qy = jnp.stack([jnp.cos(half[1]), 0 * x, jnp.sin(half[1]), 0 * x], -1)
    qz = jnp.stack([jnp.cos(half[2]), 0 * x, 0 * x, jnp.sin(half[2])], -1)
    return jnp.stack([x, y, z], -1), sv.quat_mul(qz, sv.quat_mul(qy, qx))


def baseline_renderer(world0: forest.World, cam: camera.CameraConfig):
    """Brute-force depth of one fixed scene: mjx.ray per pixel against every capsule and the ground."""
    model = mujoco.MjModel.from_xml_string(forest.to_mjcf(world0, trunk="capsule", material=True))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)  # static scene: MJX cannot scan a model without dofs
    mx, dx = mjx.put_model(model), mjx.put_data(model, data)
    dirs_cam = jnp.asarray(camera.pixel_dirs(cam).reshape(-1, 3))

    def one(geom_size, geom_xpos, geom_xmat, pos_x3, quat_x4):
        cam_pos, cam_r = camera.camera_pose(pos_x3, quat_x4, cam)
        d = dx.replace(geom_xpos=geom_xpos, geom_xmat=geom_xmat)
        m = mx.replace(geom_size=geom_size)
        dist_P, _ = jax.vmap(lambda v: mjx.ray(m, d, cam_pos, v))(dirs_cam @ cam_r.T)
        hit = (dist_P >= 0) & (dist_P <= cam.max_range)
        return jnp.where(hit, dist_P, 0.0).reshape(cam.height, cam.width)

    # Geom poses and sizes are arguments, not constants: XLA would otherwise constant-fold the scene
    # for ages (the infinite ground plane's size test alone dominated each compile).
    fn = jax.jit(jax.vmap(one, in_axes=(None, None, None, 0, 0)))
    size = jnp.asarray(model.geom_size)
    return (lambda pos_Bx3, quat_Bx4: fn(size, dx.geom_xpos, dx.geom_xmat, pos_Bx3, quat_Bx4)), model.ngeom


def _warp_fps(wcfg, cam, worlds, pos_Bx3, quat_Bx4, reps: int) -> float:
    """Frames/s of the second backend (envs.depth_warp, MJX's Warp renderer) on the same scenes."""
    from envs import depth_warp

    renderer = depth_warp.WarpDepthRenderer(wcfg, cam, pos_Bx3.shape[0])
    pose = jax.jit(jax.vmap(lambda p, q: camera.camera_pose(p, q, cam)))
    cam_pos, cam_r = pose(pos_Bx3, quat_Bx4)
    return pos_Bx3.shape[0] / _time(jax.jit(renderer), worlds, cam_pos, cam_r, reps=reps)


def _backends(cam) -> tuple[str, str]:
    """(the renderer `cam` runs here, the other one), each "xla" or "pallas"."""
    return ("pallas", "xla") if depth.use_pallas(cam) else ("xla", "pallas")


def _profile(fn, args, profile_dir: str, name: str, title: str) -> None:
    prof = trace_summary.profile(functools.partial(fn, *args), 5, f"{profile_dir}/{name}")
    print(trace_summary.format_table(prof, title), flush=True)


def _other_backend(cam, worlds, pos_Bx3, quat_Bx4, render_b, reps: int, profile_dir: str) -> dict:
    """Frames/s of the other depth backend (xla <-> pallas) on the same scenes, and its agreement with
    the main one's images there."""
    other = dataclasses.replace(cam, backend=_backends(cam)[1])
    fn = jax.jit(jax.vmap(lambda w, p, q: depth.render_body(w, p, q, other)))
    args = (worlds, pos_Bx3, quat_Bx4)
    t = _time(fn, *args, reps=reps)
    if profile_dir:
        b = pos_Bx3.shape[0]
        _profile(fn, args, profile_dir, f"{other.backend}_{b}", f"{other.backend} depth render, {b} worlds")
    ours, ref = render_b(*args), fn(*args)
    both = (ours > 0) & (ref > 0)
    err = jnp.max(jnp.where(both, jnp.abs(ours - ref), 0.0))
    return {
        "other_fps": pos_Bx3.shape[0] / t,
        "other_err": float(err),
        "other_agree": float(jnp.mean((ours > 0) == (ref > 0))),
    }


def run(world_counts, reps: int, baseline_max: int, sparsity: float, progress=None, depth_only=False,
        warp=False, profile_dir="", compare=False, backend="auto", scene="plain"):  # fmt: skip
    wcfg = forest.WorldConfig(sparsity=sparsity, **scenery.scene(scene))
    cam = camera.CameraConfig(backend=backend)
    ecfg = env.EnvConfig(world=wcfg, camera=cam)
    qcfg, ccfg = ecfg.quad, ecfg.control
    mx = quadrotor.put_model(qcfg)
    render_b = jax.jit(jax.vmap(lambda w, p, q: depth.render_body(w, p, q, cam)))
    gen_b = jax.jit(jax.vmap(lambda k: forest.generate(k, wcfg)))
    hold = jnp.zeros((bz.NUM_POINTS, 3))

    def physics(d_b, pos_b):
        def one(d, p):
            return controller.track(mx, d, hold + p, 0.0, 0.0, ecfg.ticks, qcfg, ccfg)[0]

        return jax.vmap(one)(d_b, pos_b)

    physics_b = jax.jit(physics)
    rows = []
    for b in world_counts:
        keys = jax.random.split(jax.random.PRNGKey(b), b)
        worlds = gen_b(keys)
        pos, quat = _poses(jax.random.PRNGKey(b + 1), worlds, wcfg)
        t_render = _time(render_b, worlds, pos, quat, reps=reps)
        if profile_dir:
            _profile(render_b, (worlds, pos, quat), profile_dir, f"depth_{b}", f"depth render, {b} worlds")
        row = {"worlds": b, "depth_fps": b / t_render, "phys_sps": float("nan"), "env_sps": float("nan")}
        row["other_fps"] = row["other_err"] = row["other_agree"] = float("nan")
        if compare:
            row.update(_other_backend(cam, worlds, pos, quat, render_b, reps, profile_dir))
        row["warp_fps"] = _warp_fps(wcfg, cam, worlds, pos, quat, reps) if warp else float("nan")
        if not depth_only:
            d_b = jax.vmap(lambda p: quadrotor.init_data(mx, p))(pos)
            t_phys = _time(physics_b, d_b, pos, reps=reps)
            st = env.reset_batch(keys, ecfg)
            t_env = _time(env.step_batch, st, jnp.zeros((b, bz.NUM_POINTS, 3)), reps=reps)
            row["phys_sps"] = b * ecfg.ticks * round(ccfg.ctrl_dt / qcfg.dt) / t_phys
            row["env_sps"] = b / t_env
        base_fn, n_geom = baseline_renderer(jax.tree.map(lambda x: x[0], worlds), cam)
        nb = min(b, baseline_max)
        while True:  # the baseline's memory grows as worlds x pixels x geoms: halve until it fits
            try:
                t_base = _time(base_fn, pos[:nb], quat[:nb], reps=reps)
                break
            except jax.errors.JaxRuntimeError as err:
                if "RESOURCE_EXHAUSTED" not in str(err) or nb == 1:
                    raise
                nb //= 2
        same = jax.tree.map(lambda x, n=nb: jnp.broadcast_to(x[:1], (n,) + x.shape[1:]), worlds)
        t_ours_same = _time(render_b, same, pos[:nb], quat[:nb], reps=reps)
        row.update(base_worlds=nb, base_fps=nb / t_base, ratio=t_base / t_ours_same, geoms=n_geom)
        rows.append(row)
        if progress:
            progress(row)
    return rows


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    worlds: tuple[int, ...] = (1, 64, 1024, 8192)  # world counts B, one row each
    quick: bool = False  # 1 and 8 worlds, one repetition (seconds on a CPU)
    reps: int = 5  # timed repetitions per measurement
    baseline_max: int = 1024  # world cap of the brute-force baseline (its memory is B x pixels x geoms)
    sparsity: float = 10.0  # the forests' WorldConfig.sparsity
    scene: str = "plain"  # envs.scenery.SCENES: "rich" times the rich forests (capsules, rocks, mounds)
    depth_only: bool = False  # skip the physics and env columns
    warp: bool = False  # also time envs.depth_warp (needs the warp extra)
    backend: str = "auto"  # the renderer, CameraConfig.backend: auto, xla or pallas
    compare: str = "auto"  # also time the other depth backend: auto (on a GPU), on or off
    profile_dir: str = ""  # trace each render there and print its kernel table (empty: none)

    def __post_init__(self):
        if self.backend not in ("auto", "xla", "pallas"):
            raise ValueError(f"backend must be auto, xla or pallas, got {self.backend!r}")
        if self.compare not in ("auto", "on", "off"):
            raise ValueError(f"compare must be auto, on or off, got {self.compare!r}")
        scenery.scene(self.scene, "BenchConfig.scene")
        if not self.worlds or min(self.worlds) < 1 or self.reps < 1 or self.baseline_max < 1:
            raise ValueError("worlds, reps and baseline_max must be >= 1")


PRESETS = {"default": BenchConfig()}


def main(cfg: BenchConfig):
    if cfg.warp:  # now, not after the first rows' timings
        cli.require_extra("warp", "--warp=true")
    worlds, reps, base_max = list(cfg.worlds), cfg.reps, cfg.baseline_max
    if cfg.quick:
        worlds, reps, base_max = [1, 8], 1, min(base_max, 8)
    cam = camera.CameraConfig(backend=cfg.backend)
    main_be, other_be = _backends(cam)
    print(
        f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}); depth {cam.width}x"
        f"{cam.height}, sparsity {cfg.sparsity} ({cfg.scene}), renderer {main_be} (backend={cfg.backend}); "
        "baseline: mjx.ray per pixel over every geom (capsule trunks, boxes, capsules, spheres + ground) "
        "of the batch's first world"
    )
    head = f"{'worlds':>7} {'depth fr/s':>12} {'physics st/s':>13} {'env st/s':>10} "
    head += f"{'base worlds':>11} {'base fr/s':>10} {'speed-up':>9} {'warp fr/s':>10} "
    head += f"{other_be + ' fr/s':>11} {main_be + '/' + other_be:>10} {'max diff m':>10} {'hit agree':>9}"
    print(head, flush=True)

    def show(r):
        print(
            f"{r['worlds']:>7} {r['depth_fps']:>12.4g} {r['phys_sps']:>13.4g} {r['env_sps']:>10.4g} "
            f"{r['base_worlds']:>11} {r['base_fps']:>10.4g} {r['ratio']:>8.1f}x {r['warp_fps']:>10.4g} "
            f"{r['other_fps']:>11.4g} {r['depth_fps'] / r['other_fps']:>9.2f}x {r['other_err']:>10.3g} "
            f"{r['other_agree']:>9.6f}",
            flush=True,
        )

    rows = run(
        worlds,
        reps,
        base_max,
        cfg.sparsity,
        progress=show,
        depth_only=cfg.depth_only,
        warp=cfg.warp,
        profile_dir=cfg.profile_dir,
        compare=cfg.compare == "on" or (cfg.compare == "auto" and jax.default_backend() == "gpu"),
        backend=cfg.backend,
        scene=cfg.scene,
    )
    return rows


if __name__ == "__main__":
    cli.run_main(main, BenchConfig, PRESETS, prog="envs.bench")
