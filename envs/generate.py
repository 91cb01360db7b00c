"""`python -m envs.generate`: roll the privileged expert out in many worlds and write MCAP shards.

Work is cut into segments: segment j resets every world slot from key fold_in(root, process, j), root
the training scene set's generator stream (envs.scenes: no evaluation scene comes from it),
flies `segment_steps` replans with auto-reset, and becomes exactly one shard (fpjax.base.mcap_shards,
written atomically), or with `write_procs` = n > 1 n shards, world slot b's samples in shard
j * n + b % n, each written by a process of its own (fpjax.base.shard_procs: one Python process
writes far slower than the simulator flies on a GPU; envs.bench_writer measures it). A rerun counts
this process's complete shards and resumes at the next segment whose shards are not all there, so
nothing written is lost, and the data are identical to an uninterrupted run and, up to their split
into files, for every n.

A sample at replan step i (DESIGN.md table) is the observation at i, the expert's plan at i (its
free points b3..b7 in the ego frame are the label), and the depth frames at i + 2k, k = 1..8 (0.2 s
apart over the 1.6 s horizon). It is kept only when those steps belong to the same episode; one in
every `sample_every` steps is kept. Its ROS time in the shard is its step's simulation time since the
segment's reset, i * replan_dt, shared by all worlds (fpjax.base.mcap_shards explains the clock).
With `perturb` on (envs.perturb), bursts push some slots' executed plans off course; the labels stay
the expert's, and a sample is kept only when no step of its window was perturbed.

An out_dir holds one dataset: a rerun whose config differs from its shards' in a field that changes
the data (anything outside RESUMABLE_FIELDS) is refused rather than appended.

Worlds are sharded over all local devices with the training mesh (fpjax.mesh.data_mesh); across hosts
each process writes its own shards (process index in the seed and the file names).

Level 1 (`--level=1 --stereo=true`): the depth image of every frame is the D455 stereo model's
(envs.stereo: left and right infrared images rendered in the jitted rollout, matched on the host by
OpenCV's semi-global matcher, resized as real bags are), and the true depth of the same pixels goes
alongside on /flowpilot/depth_true (through float16 on the way: 5e-4 relative). Only the frames a
sample can use are matched (steps that are multiples of gcd(sample_every, frame stride)).

Shapes: B worlds, S steps in a chunk, H x W depth, Hn x Wn the stereo camera's native image.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from envs import camera, closed_loop, quadrotor, scenes
from envs import env as envlib
from envs import expert as expertlib
from envs import perturb as perturblib
from envs import stereo as d455lib
from fpjax import bernstein as bz
from fpjax.base import mcap_shards

FUTURE = 8
GENERATOR_STREAM = 0  # the expert's flights; train.dagger's rounds use streams 1, 2, ...
PERTURB_STREAM = 0x5EED  # fold_in of a segment's key that gives its burst schedule (envs.perturb)
COUNTS = ("episodes", "success", "collision", "steps", "samples", "perturbed_steps")


@dataclasses.dataclass(frozen=True)
class GenerateConfig:
    out_dir: str = "data/sim"
    worlds: int = 8  # parallel world slots (over all local devices)
    segments: int = 1  # shards per process
    segment_steps: int = 150  # replans per world per segment (0.1 s each)
    chunk_steps: int = 50  # replans per jitted scan
    sample_every: int = 1
    seed: int = 0
    scene_set: str = "train"  # envs.scenes: training data fly only the "train" set's worlds
    level: int = 0  # pyramid level of the output: 0 sim, 1 stereo (with --stereo=true)
    stereo: bool = False  # level-1 data: envs.stereo's D455 depth as the image, the truth alongside
    d455: d455lib.StereoConfig = d455lib.StereoConfig()  # the stereo model, with --stereo=true
    write: bool = True  # False: roll out and count only (benchmark)
    write_threads: int = 4  # segments' shards written side by side while the next segments fly
    # >1: each segment becomes write_procs shards, world slot b's samples in shard b % write_procs,
    # each written by a process of its own (fpjax.base.shard_procs; envs.bench_writer times them)
    write_procs: int = 1
    env: envlib.EnvConfig = envlib.EnvConfig(auto_reset=True)
    expert: expertlib.ExpertConfig = expertlib.ExpertConfig()
    # Recovery data (envs.perturb): bursts that push the executed plan off course in a share of the
    # world slots; samples whose window holds a burst step are dropped. Off by default.
    perturb: perturblib.PerturbConfig = perturblib.PerturbConfig()

    def __post_init__(self):
        names = ("worlds", "segments", "segment_steps", "chunk_steps", "sample_every", "write_threads",
                 "write_procs")  # fmt: skip
        for name in names:
            if getattr(self, name) < 1:
                raise ValueError(f"GenerateConfig.{name}={getattr(self, name)!r} must be >= 1")
        if not self.env.auto_reset:
            raise ValueError("GenerateConfig.env.auto_reset must be True for data generation")
        scenes.check(self.scene_set, "GenerateConfig.scene_set")
        if self.level not in (0, 1, 2):
            raise ValueError(f"GenerateConfig.level={self.level!r} must be 0, 1 or 2")
        if self.stereo != (self.level == 1):
            raise ValueError(
                f"GenerateConfig.level={self.level}, stereo={self.stereo}: level-1 data are the stereo "
                "model's (--level=1 --stereo=true), and only they are"
            )
        cam, out = self.env.camera, self.d455.out_camera() if self.stereo else None
        if out is not None and not (
            (out.width, out.height) == (cam.width, cam.height)
            and math.isclose(out.focal, cam.focal, rel_tol=1e-6)
            and math.isclose(out.focal_y, cam.focal_y, rel_tol=1e-6)
        ):
            d = self.d455
            raise ValueError(
                f"GenerateConfig.d455 (native {d.width}x{d.height}, hfov {d.hfov_deg}, out "
                f"{out.width}x{out.height}) and env.camera ({cam.width}x{cam.height}, hfov {cam.hfov_deg}, "
                f"resized_from_hw {cam.resized_from_hw}) must describe one camera: level-1 frames would "
                "not match level 0's"
            )

    @property
    def frame_stride(self) -> int:
        return round(mcap_shards.FRAME_DT_S / self.env.replan_dt)

    @property
    def window(self) -> int:
        return FUTURE * self.frame_stride

    @property
    def step_ns(self) -> int:
        """One replan step in integer nanoseconds: stamps are whole multiples, so a frame shared by
        two samples gets the same stamp from both."""
        return round(self.env.replan_dt * 1e9)

    @property
    def frame_dt_ns(self) -> int:
        return self.frame_stride * self.step_ns


# Fields a rerun may change against the shards already in out_dir, because they do not change what
# any shard holds: `segments` is how many shards to make (more extends the dataset), `out_dir` where
# they live (moved, or spelled relative vs absolute), `write` bookkeeping (False writes nothing),
# `write_threads` and `d455.threads` how many shards are written and frames matched at once.
# Everything else changes the data, `chunk_steps` included (it sets the expert's per-chunk keys).
RESUMABLE_FIELDS = frozenset({"segments", "out_dir", "write", "write_threads", "d455.threads"})


PRESETS = {
    "quick": GenerateConfig(),
    "small": GenerateConfig(worlds=64, segments=4, segment_steps=300, chunk_steps=100, sample_every=2),
    "base": GenerateConfig(worlds=4096, segments=8, segment_steps=300, chunk_steps=100, sample_every=4),
}


def _ir_record(state: envlib.State, key, d455: d455lib.StereoConfig) -> dict:
    """The stereo camera's left and right IR images (uint8) and true native depth (float16) at the
    pose of each world's depth camera."""
    qs = jax.vmap(quadrotor.read_state)(state.data)
    pos, rot = jax.vmap(lambda p, q: camera.camera_pose(p, q, state.cfg.camera))(qs.pos_x3, qs.quat_x4)
    left, right, z = d455lib.ir_pair_batch(state.world, pos, rot, d455, key)
    u8 = lambda x: jax.numpy.clip(jax.numpy.rint(x * 255), 0, 255).astype(np.uint8)  # noqa: E731 (= to_u8)
    return {"ir_left": u8(left), "ir_right": u8(right), "true_z": z.astype(np.float16)}


def expert_step(state: envlib.State, key, ecfg: expertlib.ExpertConfig, d455=None, perturb=None):
    """Plan with the expert for every world and advance; -> (new_state, record of the pre-step obs);
    with `d455` (a StereoConfig) the record holds the stereo camera's images too; with `perturb`
    (PerturbConfig, Schedule, segment step) the executed plan is the burst's where one is active, the
    label the expert's own, and the record says which slots were perturbed."""
    if d455 is not None:
        key, k_ir = jax.random.split(key)
    ctrl_ego, info = closed_loop.expert_plan_batch(state, key, ecfg)
    obs = state.obs
    rec = {
        "depth": obs.depth_HxW,
        "state_goal": obs.state_goal_25,
        "speed_cmd": obs.speed_cmd,
        "prev_ctrl": obs.prev_ctrl_8x3,
        "prev_valid": obs.prev_valid,
        "label_free": ctrl_ego[:, bz.NUM_FIXED :],
        "episode": state.episode,
        "expert_feasible": info["feasible"],
    }
    if d455 is not None:
        rec.update(_ir_record(state, k_ir, d455))
    executed = ctrl_ego
    if perturb is not None:
        pcfg, sched, step = perturb
        active = perturblib.active_B(sched, step, pcfg)
        executed = perturblib.apply(ctrl_ego, perturblib.offsets_Bx3(sched, step, pcfg), active)
        rec["perturbed"] = active
    new = envlib.step_batch(state, executed)
    rec.update(done=new.status.done, success=new.status.success, collision=new.status.collision)
    return new, rec


def make_chunk_fn(ecfg: expertlib.ExpertConfig, n_steps: int, d455=None, perturb=None):
    """A jitted chunk of n_steps expert replans: chunk(state, key, first_step=0, schedule=None) ->
    (state, records). With `perturb` (a PerturbConfig that is on) `schedule` is its burst schedule
    (envs.perturb.schedule) and first_step the chunk's first replan in the segment (the bursts' clock);
    without, both stay unset."""
    on = perturb is not None and perturb.on

    def chunk(state, key, first_step=0, schedule=None):
        if on != (schedule is not None):
            raise ValueError(f"make_chunk_fn: perturb {'on' if on else 'off'} but schedule is "
                             f"{'missing' if on else 'given'}")  # fmt: skip

        def step(s, xs):
            k, i = xs
            return expert_step(s, k, ecfg, d455, (perturb, schedule, i) if on else None)

        steps = first_step + jnp.arange(n_steps, dtype=jnp.int32)
        return jax.lax.scan(step, state, (jax.random.split(key, n_steps), steps))

    return jax.jit(chunk)


def stereo_frames(rec: dict, first_step: int, cfg: GenerateConfig) -> dict:
    """A chunk's record with its IR images turned into depth: "depth" becomes the stereo depth and
    "depth_true" the truth at the steps samples can use (others: zeros)."""
    g = math.gcd(cfg.sample_every, cfg.frame_stride)
    rows = np.flatnonzero((first_step + np.arange(rec["ir_left"].shape[0])) % g == 0)
    left, right, z = (rec.pop(k)[rows] for k in ("ir_left", "ir_right", "true_z"))
    flat = lambda a: a.reshape(-1, *a.shape[2:])  # noqa: E731  (rows x worlds -> frames)
    depth, true = np.zeros_like(rec["depth"]), np.zeros_like(rec["depth"])
    shape = depth[rows].shape
    depth[rows] = d455lib.stereo_from_ir_batch(flat(left), flat(right), cfg.d455).reshape(shape)
    true[rows] = d455lib.truth_from_z(flat(z).astype(np.float32), cfg.d455).reshape(shape)
    return {**rec, "depth": depth, "depth_true": true}


def select_samples(episode_SxB: np.ndarray, first_step: int, cfg: GenerateConfig,
                   perturbed_SxB: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """(row, world) pairs whose 8 future frames lie in the same episode (and, given `perturbed_SxB`,
    whose window holds no perturbed step); row r is step first_step + r."""
    n = episode_SxB.shape[0] - cfg.window
    if n <= 0:
        return np.zeros((0, 2), np.int64)
    rows = np.arange(n)
    rows = rows[(first_step + rows) % cfg.sample_every == 0]
    same_RxB = episode_SxB[rows + cfg.window] == episode_SxB[rows]
    if perturbed_SxB is not None:
        same_RxB &= perturblib.clean_windows(perturbed_SxB, rows, cfg.window)
    r, b = np.nonzero(same_RxB)
    return np.stack([rows[r], b], -1).astype(np.int64)


def shard_id_base(cfg: GenerateConfig, process: int, segment: int) -> int:
    """The episode-id base of one process's segment: a 30-bit digest of (seed, scene set, level,
    process, segment) in bits 32-61, so datasets made with other seeds or levels never share world ids
    (the validation split holds out whole ids); bits 0-31 count episodes x worlds, and bit 62 stays
    clear for train.dagger's ids."""
    what = f"{cfg.seed}/{cfg.scene_set}/{cfg.level}/{process}/{segment}".encode()
    digest = int.from_bytes(hashlib.blake2b(what, digest_size=8).digest(), "little")
    return (digest & ((1 << 30) - 1)) << 32


def assemble(recs: dict, pairs_Nx2: np.ndarray, cfg: GenerateConfig, id_base: int, n_worlds: int,
             depth: bool = True) -> dict:  # fmt: skip
    """DESIGN.md sample rows from buffered step records (numpy fancy indexing, no per-sample loop);
    depth=False leaves the (N, 9, 96, 160) clips out (the writer processes take distinct frames)."""
    i, b = pairs_Nx2[:, 0], pairs_Nx2[:, 1]
    frames = i[:, None] + cfg.frame_stride * np.arange(FUTURE + 1)
    episode = recs["episode"][i, b].astype(np.int64)
    ids = id_base + episode * n_worlds + b
    clips = {"depth": recs["depth"][frames, b[:, None]].astype(np.float32)} if depth else {}
    return {
        **clips,
        "state_goal": recs["state_goal"][i, b].astype(np.float32),
        "speed_cmd": recs["speed_cmd"][i, b].astype(np.float32),
        "prev_ctrl": recs["prev_ctrl"][i, b].astype(np.float32),
        "prev_valid": recs["prev_valid"][i, b].astype(bool),
        "label_free": recs["label_free"][i, b].astype(np.float32),
        "episode_id": ids,
        "world_id": ids,  # every episode flies a freshly generated world
        "level": np.full(len(i), cfg.level, np.int8),
    }


def _shard_worlds(tree, mesh):
    sharding = NamedSharding(mesh, P("data"))
    return jax.device_put(tree, sharding)


def run_segment(cfg: GenerateConfig, segment: int, chunk_fn, mesh, on_samples, on_progress):
    """Fly one segment; `on_samples(buf, buf_start, pairs, id_base)` receives each chunk's buffered
    step records (row r is step buf_start + r) with the (row, world) pairs that make samples
    (`select_samples`) and the segment's episode-id base: `ProcessSink` writes them, `RowsSink`
    assembles them into DESIGN rows; None: only count them. Returns episode counts."""
    key = scenes.stream_key(cfg.seed, cfg.scene_set, GENERATOR_STREAM, jax.process_index(), segment)
    k_reset, k_run = jax.random.split(key)
    state = envlib.reset_batch(jax.random.split(k_reset, cfg.worlds), cfg.env)
    state = _shard_worlds(state, mesh)
    sched = None  # bursts' schedule: its own key, so the expert's keys are those of clean data
    if cfg.perturb.on:
        sched = perturblib.schedule(jax.random.fold_in(key, PERTURB_STREAM), cfg.worlds, cfg.perturb)
    buf, buf_start = None, 0  # buffered step records; row 0 is step buf_start of the segment
    counts = dict.fromkeys(COUNTS, 0)
    id_base = shard_id_base(cfg, jax.process_index(), segment)
    starts = range(0, cfg.segment_steps, cfg.chunk_steps)
    sizes = [min(cfg.chunk_steps, cfg.segment_steps - s) for s in starts]

    def launch(state, first_step, n):  # asynchronous: returns device futures at once
        k = jax.random.fold_in(k_run, first_step)
        return chunk_fn(n)(state, k, first_step, sched)

    # The next chunk is dispatched before this one's records are fetched and written, so the host's
    # copy, sample assembly and shard writing overlap the device's simulation of the next chunk.
    state, rec_dev = launch(state, 0, sizes[0])
    done_steps = 0
    for c, n in enumerate(sizes):
        nxt = launch(state, done_steps + n, sizes[c + 1]) if c + 1 < len(sizes) else None
        rec = jax.device_get(rec_dev)
        if cfg.stereo:
            rec = stereo_frames(rec, done_steps, cfg)
        counts["episodes"] += int(rec["done"].sum())
        counts["success"] += int(rec["success"].sum())
        counts["collision"] += int((rec["collision"] & rec["done"]).sum())
        counts["steps"] += n * cfg.worlds
        counts["perturbed_steps"] += int(rec["perturbed"].sum()) if "perturbed" in rec else 0
        buf = rec if buf is None else {k: np.concatenate([buf[k], rec[k]]) for k in rec}
        pairs = select_samples(buf["episode"], buf_start, cfg, buf.get("perturbed"))
        if len(pairs):
            counts["samples"] += len(pairs)
            if on_samples is not None:  # None: count only (write=False); assembly is the writer's cost
                on_samples(buf, buf_start, pairs, id_base)
        # Steps whose future window is not complete yet carry over to the next chunk.
        cut = max(buf["episode"].shape[0] - cfg.window, 0)
        buf = {k: v[cut:] for k, v in buf.items()}
        buf_start += cut
        done_steps += n
        if nxt is not None:
            state, rec_dev = nxt
        on_progress(counts)
    return counts


class Background:
    """Calls fn(*args) in order on one worker thread, at most `depth` batches queued, so shard writing
    (zstd and SHA-1, which release the GIL) overlaps the next chunk's fetch and assembly. The first
    error is raised in the caller's thread at the next call or at join()."""

    def __init__(self, fn, depth: int = 2):
        self._pool = ThreadPoolExecutor(max_workers=1)
        self._fn, self._depth, self._pending = fn, depth, []

    def _reap(self, keep: int):
        while len(self._pending) > keep:
            self._pending.pop(0).result()

    def __call__(self, *args):
        self._reap(self._depth - 1)
        self._pending.append(self._pool.submit(self._fn, *args))

    def join(self, raise_errors: bool = True):
        try:
            if raise_errors:
                self._reap(0)
            else:
                for f in self._pending:
                    f.exception()
        finally:
            self._pending = []
            self._pool.shutdown(wait=True)


def segments_written(out_dir: str, process_index: int, per_segment: int = 1) -> list[int]:
    """Segments of this process whose shards are all complete (shards j * per_segment + p, p <
    per_segment, hold segment j): a rerun does the rest, also where a later segment finished before an
    earlier one was interrupted."""
    done = {
        int(mcap_shards.shard_index_of(p)) for p in mcap_shards.list_complete_shards(out_dir, process_index)
    }
    segments = sorted({i // per_segment for i in done})
    return [j for j in segments if all(j * per_segment + p in done for p in range(per_segment))]


def stamps_and_keys(cfg: GenerateConfig, buf_start: int, pairs_Nx2: np.ndarray):
    """-> (each sample's simulation time in ns, its 9 frames' steps in the segment (N, 9), their keys
    (N, 9): step and world slot, equal keys the same render)."""
    stamp_ns = (buf_start + pairs_Nx2[:, 0]) * cfg.step_ns  # pairs are sorted by step
    steps = buf_start + pairs_Nx2[:, :1] + cfg.frame_stride * np.arange(FUTURE + 1)
    return stamp_ns, steps, steps * cfg.worlds + pairs_Nx2[:, 1:]


class RowsSink:
    """run_segment's on_samples as whole DESIGN rows: fn(rows, stamp_ns, frame_keys, true_depth), the
    rows with each sample's 9-frame clip, its frames' keys and (level 1) their true depth, else None."""

    def __init__(self, cfg: GenerateConfig, fn):
        self.cfg, self.fn = cfg, fn

    def __call__(self, buf: dict, buf_start: int, pairs_Nx2: np.ndarray, id_base: int):
        cfg = self.cfg
        stamp_ns, steps, keys = stamps_and_keys(cfg, buf_start, pairs_Nx2)
        true = buf["depth_true"][steps - buf_start, pairs_Nx2[:, 1:]] if cfg.stereo else None
        self.fn(assemble(buf, pairs_Nx2, cfg, id_base, cfg.worlds), stamp_ns, keys, true)


class InProcessWriter:
    """ProcessSink's writer set for write_procs=1: one ShardWriter.add_frames behind a Background."""

    def __init__(self, background):
        self.background = background

    def __len__(self) -> int:
        return 1

    def frames_buffer(self, n_frames: int) -> np.ndarray:
        return np.empty((n_frames, 96, 160), np.float32)

    def add(self, p: int, *args):
        self.background(*args)


class ProcessSink:
    """run_segment's on_samples when writing: world slot b's samples go to writer b % n (n =
    write_procs processes, or this process's one writer), each distinct frame once, gathered straight
    into the buffer it travels in (not the 9 frames of every sample: most are shared)."""

    def __init__(self, cfg: GenerateConfig, writers):
        self.cfg, self.writers = cfg, writers

    def __call__(self, buf: dict, buf_start: int, pairs_Nx2: np.ndarray, id_base: int):
        cfg, n = self.cfg, len(self.writers)
        rows = assemble(buf, pairs_Nx2, cfg, id_base, cfg.worlds, depth=False)
        stamp_ns, _, keys = stamps_and_keys(cfg, buf_start, pairs_Nx2)
        flat = {k: buf[k].reshape(-1, *buf[k].shape[2:]) for k in ("depth", "depth_true") if k in buf}
        for p in range(n):
            sel = np.flatnonzero(pairs_Nx2[:, 1] % n == p)
            if not len(sel):
                continue
            uniq, inv = np.unique(keys[sel], return_inverse=True)
            at = (uniq // cfg.worlds - buf_start) * cfg.worlds + uniq % cfg.worlds  # rows of `flat`
            frames = {}
            for k, a in flat.items():
                frames[k] = self.writers.frames_buffer(len(uniq))
                if a.dtype == np.float32:
                    np.take(a, at, axis=0, out=frames[k])  # straight into the buffer: one copy
                else:
                    frames[k][...] = a[at]
            fields = {k: v[sel] for k, v in rows.items()}
            self.writers.add(p, fields, frames["depth"], inv.reshape(-1, FUTURE + 1), stamp_ns[sel], uniq,
                             frames.get("depth_true"))  # fmt: skip


def _steady(marks: dict, steps: int, dt: float) -> float:
    """Flight hours per wall minute after the first chunk (excludes compilation)."""
    if "first" not in marks or steps <= marks["first"][1]:
        return float("nan")
    t1, s1 = marks["first"]
    return (steps - s1) * dt / 3600 / max((time.perf_counter() - t1) / 60, 1e-9)


class OutDirMismatch(ValueError):
    """out_dir already holds shards generated with a different config."""


def _flatten(tree: dict, prefix: str = "") -> dict:
    """Nested config dict -> {dotted field name (as on the command line): value}."""
    flat = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def config_json(cfg) -> str:
    """The config as the shards' metadata records it."""
    return json.dumps(dataclasses.asdict(cfg), sort_keys=True)


_ABSENT = object()  # a field only one side has (another code version): counts as a change
# Fields added to the config after data were first written, each with the value that writes what
# shards from before it hold: a shard's config without the field reads as that value.
ADDED_FIELDS = {
    "write_procs": 1,
    "expert.sensing_limited": False,
    "expert.near_m": 1.0,
    **{f"perturb.{k}": v for k, v in dataclasses.asdict(perturblib.PerturbConfig()).items()},
}


def with_added_fields(old: dict, new: dict) -> dict:
    """A shard's recorded config (nested) with the ADDED_FIELDS that `new` has and it lacks, flattened."""
    flat, now = _flatten(old), _flatten(new)
    for key, value in ADDED_FIELDS.items():
        if key in now and key not in flat:
            flat[key] = value
    return flat


def _shown(value) -> str:
    return "(absent)" if value is _ABSENT else json.dumps(value)


def config_changes(old: dict, new: dict) -> list[str]:
    """'field: old -> new' for each field outside RESUMABLE_FIELDS that differs (JSON values)."""
    a, b = _flatten(old), _flatten(new)
    return [
        f"{k}: {_shown(a.get(k, _ABSENT))} -> {_shown(b.get(k, _ABSENT))}"
        for k in sorted(a.keys() | b.keys())
        if k not in RESUMABLE_FIELDS and a.get(k, _ABSENT) != b.get(k, _ABSENT)
    ]


def check_out_dir(cfg):
    """Raise OutDirMismatch if cfg.out_dir holds shards written with a config that differs from cfg
    (a config dataclass with out_dir, as its shards record it) in a field that changes the data. One
    shard stands for all: each run checks before it writes."""
    shards = mcap_shards.list_complete_shards(cfg.out_dir)
    if not shards:
        return
    old, new = json.loads(mcap_shards.read_shard_metadata(shards[0])["config"]), json.loads(config_json(cfg))
    changes = config_changes(with_added_fields(old, new), new)
    if changes:
        raise OutDirMismatch(
            f"{cfg.out_dir} holds shards generated with another config (e.g. {shards[0]}); "
            f"changed: {'; '.join(changes)}. Choose another --out_dir or delete {cfg.out_dir}."
        )


def main(cfg: GenerateConfig) -> dict:
    from fpjax.base import cli
    from fpjax.mesh import local_world_mesh

    mesh = local_world_mesh(cfg.worlds, "GenerateConfig.worlds")
    pid = jax.process_index()
    if cfg.write:
        check_out_dir(cfg)
    written = set(segments_written(cfg.out_dir, pid, cfg.write_procs)) if cfg.write else set()
    todo = [j for j in range(cfg.segments) if j not in written]
    if not todo:
        print(f"generate: {cfg.out_dir} already holds all {cfg.segments} shards of process {pid}; done")
    fns: dict[int, object] = {}

    def chunk_fn(n):
        if n not in fns:
            fns[n] = make_chunk_fn(cfg.expert, n, cfg.d455 if cfg.stereo else None, cfg.perturb)
        return fns[n]

    total = dict.fromkeys(COUNTS, 0)
    t0 = time.perf_counter()
    marks: dict = {}
    meta = {
        "config": config_json(cfg),
        "seed": cfg.seed,
        "level": cfg.level,
    }
    # Segment j is shard j. Its writer (one thread: message encoding, then zstd, which releases the
    # GIL) keeps writing while the next segments fly; up to write_threads shards are open at once.
    open_writers: list[tuple[object, Background]] = []

    def finish(writer, background, ok=True):
        try:
            if ok:
                background.join()  # every batch written (or its error raised) before the shard closes
                writer.close()
        finally:
            if not ok:
                background.join(raise_errors=False)
                writer.abort()

    procs = None
    if cfg.write and cfg.write_procs > 1 and todo:
        from fpjax.base.shard_procs import WriterProcesses

        procs = WriterProcesses(cfg.write_procs)
    try:
        for n_done, segment in enumerate(todo):
            writer = background = None
            seg_meta = {**meta, "segment": segment}
            if procs is not None:  # write_procs shards per segment, one per writer process
                for p in range(cfg.write_procs):
                    index = segment * cfg.write_procs + p
                    procs.open(p, out_dir=cfg.out_dir, shard_size=1 << 40, metadata=seg_meta,
                               process_index=pid, frame_dt_ns=cfg.frame_dt_ns, shard_index=index,
                               with_true_depth=cfg.stereo)  # fmt: skip
            elif cfg.write:
                writer = mcap_shards.ShardWriter(
                    cfg.out_dir,
                    1 << 40,
                    seg_meta,
                    pid,
                    frame_dt_ns=cfg.frame_dt_ns,
                    shard_index=segment,
                    with_true_depth=cfg.stereo,
                )
                background = Background(writer.add_frames)

            def progress(c, n_done=n_done, segment=segment):
                steps = total["steps"] + c["steps"]
                if "first" not in marks:  # after the first chunk: compilation is behind us
                    marks["first"] = (time.perf_counter(), steps)
                rate = steps / max(time.perf_counter() - t0, 1e-9)
                frac = (n_done + c["steps"] / (cfg.worlds * cfg.segment_steps)) / len(todo)
                bar = "#" * int(24 * frac) + "." * (24 - int(24 * frac))
                cli.progress_print(
                    f"generate [{bar}] segment {segment + 1}/{cfg.segments} {rate:,.0f} frames/s "
                    f"{rate * cfg.env.replan_dt * 60 / 3600:.2f} flight-h/min"
                )

            sink = None  # write=False: count only
            if cfg.write:  # distinct frames once, to the processes or to this process's writer
                sink = ProcessSink(cfg, procs if procs is not None else InProcessWriter(background))
            try:
                counts = run_segment(cfg, segment, chunk_fn, mesh, sink, progress)
            except BaseException:
                if writer:
                    finish(writer, background, ok=False)
                raise
            for k in total:
                total[k] += counts[k]
            if procs is not None:
                for p in range(cfg.write_procs):
                    procs.close(p)  # the shards appear as each process finishes; the next segment flies
            if writer:
                open_writers.append((writer, background))
                while len(open_writers) >= cfg.write_threads:
                    finish(*open_writers.pop(0))
        while open_writers:
            finish(*open_writers.pop(0))
        if procs is not None:
            procs.join()
            procs.shutdown()
    except BaseException:
        for w, b in open_writers:  # shards still being written stay invisible; a rerun redoes them
            finish(w, b, ok=False)
        if procs is not None:
            procs.abort()
        raise
    cli.progress_close()
    wall = time.perf_counter() - t0
    hours = total["steps"] * cfg.env.replan_dt / 3600
    summary = {
        "flight_hours": hours,
        "frames": total["steps"],
        "samples": total["samples"],
        "episodes_finished": total["episodes"],
        "expert_success_rate": total["success"] / max(total["episodes"], 1),
        "expert_collision_rate": total["collision"] / max(total["episodes"], 1),
        "perturbed_step_share": total["perturbed_steps"] / max(total["steps"], 1),
        "wall_s": wall,
        "flight_hours_per_minute": hours / max(wall / 60, 1e-9),
        "steady_flight_hours_per_minute": _steady(marks, total["steps"], cfg.env.replan_dt),
        "out_dir": cfg.out_dir,
    }
    print("generate: " + json.dumps(summary))
    return summary


if __name__ == "__main__":
    from fpjax.base import cli

    cli.run_main(main, GenerateConfig, PRESETS, prog="envs.generate")
