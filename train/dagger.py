"""`python -m train.dagger`: one round of on-policy data aggregation for a train.phase2 run.

The run's policy (its own steps, in `sample_mode`; V_c from the distilled encoder when given, as
onboard) flies mixed with the privileged expert (`beta`: the chance that a replan executes the
expert's plan); the states it visits are labelled with the expert's plan and the labelled plan's own
future depth (envs.aggregate). The samples are written as level-0 shards in the format of
envs.generate, so a later train.phase2 run trains on the base data and every round's
together (`--data.sim=BASE,ROUND1,...`).

Worlds come from the training scene set's stream `round` (envs.scenes; envs.generate's expert flights
are stream 0), so a round never repeats the base data's worlds or another round's, and the episode
and world ids carry the round, so the validation split (train.data) holds out whole worlds here too.
Work is cut into segments, segment j written atomically as shard j (shards j * n .. j * n + n - 1 with
`write_procs` = n > 1); a rerun does the missing segments and refuses an out_dir written with another
config, as envs.generate does.

Shapes: B worlds, M sampled states in a chunk.
"""

from __future__ import annotations

import dataclasses
import json
import time

import jax
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from envs import aggregate, generate, scenes
from envs import env as envlib
from envs import expert as expertlib
from fpjax import flow
from fpjax.base import cli, mcap_shards


@dataclasses.dataclass(frozen=True)
class DaggerConfig:
    policy_run: str = "runs/phase2"  # the train.phase2 run that flies
    distill_run: str = ""  # its V_c from this train.distill encoder (as onboard); empty: the VAE's
    out_dir: str = "data/dagger1"
    round: int = 1  # aggregation round, 1..255: its worlds are the train scene set's stream `round`
    beta: float = 0.5  # P(a replan executes the expert's plan), per world and replan
    worlds: int = 8  # parallel world slots (over all local devices)
    segments: int = 1  # shards per process
    samples_per_segment: int = 40  # labelled states per world per segment
    chunk_samples: int = 10  # labelled states per world per jitted call
    sample_every: int = 4  # replans between labelled states (0.1 s each)
    seed: int = 0
    # The sampler the policy flies (fpjax.flow.SAMPLE_MODES): the one the evaluation will fly, so the
    # states a round labels are those its errors lead to.
    sample_mode: str = "full"
    # >1: each segment becomes write_procs shards written by processes of their own (world slot b's
    # samples in shard segment * write_procs + b % write_procs), so writing, and the later decode
    # into the data cache, scale with cores: every labelled sample carries 9 frames of its own.
    write_procs: int = 1
    env: envlib.EnvConfig = envlib.EnvConfig(auto_reset=True)
    # m/s, the commanded speeds this round's episodes fly (uniform per episode); None: env.speed_range.
    # State data, not the env's static config, so rounds of different ranges run one compiled chunk
    # program (JAX's persistent cache serves the later rounds).
    speed_range: tuple[float, float] | None = None
    expert: expertlib.ExpertConfig = expertlib.ExpertConfig()

    def __post_init__(self):
        for name in ("worlds", "segments", "samples_per_segment", "chunk_samples", "sample_every",
                     "write_procs"):  # fmt: skip
            if getattr(self, name) < 1:
                raise ValueError(f"DaggerConfig.{name}={getattr(self, name)!r} must be >= 1")
        if self.write_procs > self.worlds:
            raise ValueError(
                f"DaggerConfig.write_procs={self.write_procs} exceeds worlds={self.worlds}: "
                "each writer process writes the samples of its own world slots"
            )
        if not 1 <= self.round <= 255:
            raise ValueError(f"DaggerConfig.round={self.round!r} must be in 1..255 (0 is envs.generate's)")
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError(f"DaggerConfig.beta={self.beta!r} must be in [0, 1]")
        if self.sample_mode not in flow.SAMPLE_MODES:
            raise ValueError(f"DaggerConfig.sample_mode={self.sample_mode!r}: one of {flow.SAMPLE_MODES}")
        lo, hi = self.speed_range or self.env.speed_range
        if not 0 < lo <= hi:
            raise ValueError(f"DaggerConfig.speed_range={self.speed_range!r} must satisfy 0 < lo <= hi")
        if not self.env.auto_reset:
            raise ValueError("DaggerConfig.env.auto_reset must be True: finished episodes restart")

    @property
    def frame_stride(self) -> int:
        return round(mcap_shards.FRAME_DT_S / self.env.replan_dt)


PRESETS = {
    "quick": DaggerConfig(
        policy_run="runs/quick/phase2",
        out_dir="runs/quick/dagger1",
        worlds=4,
        samples_per_segment=8,
        chunk_samples=4,
    ),  # fmt: skip
    "base": DaggerConfig(worlds=2048, segments=2, samples_per_segment=40, chunk_samples=4),
}


def ids(round_: int, process: int, segment: int, episode_N: np.ndarray, slot_N: np.ndarray, worlds: int):
    """Episode (= world) ids, disjoint from envs.generate's (bit 62 set) and between rounds, processes
    and segments: every auto-reset episode flies a freshly generated world."""
    base = (1 << 62) + (round_ << 54) + (process << 44) + (segment << 32)
    return base + episode_N.astype(np.int64) * worlds + slot_N.astype(np.int64)


def rows_of(rec: dict, keep_MxB: np.ndarray, cfg: DaggerConfig, process: int, segment: int) -> dict:
    """The kept samples of one chunk's records as DESIGN.md rows, sample-major then world."""
    m, b = np.nonzero(keep_MxB)
    world = ids(cfg.round, process, segment, rec["episode"][m, b], b, cfg.worlds)
    keys = ("depth", "state_goal", "speed_cmd", "prev_ctrl", "prev_valid", "label_free")
    fields = {k: rec[k][m, b] for k in keys}  # the shard writer casts to the DESIGN dtypes
    return {**fields, "episode_id": world, "world_id": world, "level": np.zeros(len(m), np.int8)}


def _open_sink(cfg: DaggerConfig, segment: int, pid: int, meta: dict, step_ns: int, procs):
    """-> (add(rows, stamp_ns, keys), close(), abort()) writing one segment: its one shard through a
    background thread, or its write_procs shards through the writer processes."""
    seg_meta = {**meta, "segment": segment}
    frame_ns = cfg.frame_stride * step_ns
    if procs is None:
        writer = mcap_shards.ShardWriter(cfg.out_dir, 1 << 40, seg_meta, pid, frame_dt_ns=frame_ns,
                                         shard_index=segment)  # fmt: skip
        background = generate.Background(writer.add)

        def close():
            background.join()
            writer.close()

        def abort():
            background.join(raise_errors=False)
            writer.abort()

        return background, close, abort
    n = cfg.write_procs
    for p in range(n):
        procs.open(p, out_dir=cfg.out_dir, shard_size=1 << 40, metadata=seg_meta, process_index=pid,
                   frame_dt_ns=frame_ns, shard_index=segment * n + p)  # fmt: skip

    def add(rows, stamp_ns, keys, slot_N):
        for p in range(n):
            sel = np.flatnonzero(slot_N % n == p)
            if not len(sel):
                continue
            depth = rows["depth"]
            frames = procs.frames_buffer(len(sel) * 9)
            np.take(depth.reshape(len(depth), -1), sel, axis=0, out=frames.reshape(len(sel), -1))
            fields = {k: v[sel] for k, v in rows.items() if k != "depth"}
            index = np.arange(len(sel) * 9).reshape(-1, 9)
            procs.add(p, fields, frames, index, stamp_ns[sel], keys[sel].reshape(-1))

    def close():
        for p in range(n):
            procs.close(p)  # the shards appear as each process finishes; the next segment flies

    return add, close, lambda: None  # an error aborts every process's shard (main)


def _segment(cfg, segment, pid, mesh, planner, consts, fns, chunks, meta, step_ns, total, procs, t0):
    """Fly and write one segment (its labelled states), adding its counts to `total`."""
    key = scenes.stream_key(cfg.seed, "train", cfg.round, pid, segment)
    k_reset, k_run = jax.random.split(key)
    state = envlib.reset_batch(jax.random.split(k_reset, cfg.worlds), cfg.env, cfg.speed_range)
    state = jax.device_put(state, NamedSharding(mesh, P("data")))
    memory = planner.init(state)
    add, close, abort = _open_sink(cfg, segment, pid, meta, step_ns, procs)
    try:
        done = n_frames = 0
        if not total["compile_s"]:
            # Compiled ahead of the first flight (jit's cache keeps the executable), so the summary
            # can tell the compile from the flight.
            t = time.perf_counter()
            k0 = jax.random.fold_in(k_run, 0)
            for f in fns.values():
                f.lower(consts, memory, state, k0, cfg.beta).compile()
            total["compile_s"] = time.perf_counter() - t
        # The next chunk is dispatched before this one's records are fetched and written.
        nxt = fns[chunks[0]](consts, memory, state, jax.random.fold_in(k_run, 0), cfg.beta)
        for c, n in enumerate(chunks):
            (memory, state), rec_dev = nxt
            if c + 1 < len(chunks):
                nxt = fns[chunks[c + 1]](consts, memory, state, jax.random.fold_in(k_run, c + 1), cfg.beta)
            rec = jax.device_get(rec_dev)
            keep = np.asarray(rec["keep"])
            rows = rows_of(rec, keep, cfg, pid, segment)
            m, b = np.nonzero(keep)
            # Every branch renders its own frames: no two samples share one, so each gets a new key.
            keys = n_frames + np.arange(len(m) * 9).reshape(-1, 9)
            n_frames += len(m) * 9
            stamp_ns = (done + m) * cfg.sample_every * step_ns  # m is non-decreasing
            if procs is None:
                add(rows, stamp_ns, keys)
            else:
                add(rows, stamp_ns, keys, b)
            total["samples"] += int(keep.sum())
            total["dropped"] += int((~keep).sum())
            total["replans"] += n * cfg.sample_every * cfg.worlds
            total["expert_replans"] += int(rec["expert_replans"].sum())
            total["episodes"] += int(rec["episodes_ended"].sum())
            total["success"] += int(rec["successes"].sum())
            total["collision"] += int(rec["collisions"].sum())
            done += n
            secs = time.perf_counter() - t0
            cli.progress_print(f"dagger round {cfg.round}: segment {segment + 1}/{cfg.segments}, "
                               f"{total['samples']} samples, {secs:.0f} s")  # fmt: skip
    except BaseException:
        abort()
        raise
    close()


def main(cfg: DaggerConfig) -> dict:
    from fpjax.mesh import local_world_mesh
    from train.policy import Policy

    t_start = time.perf_counter()
    mesh = local_world_mesh(cfg.worlds, "DaggerConfig.worlds")
    pid = jax.process_index()
    generate.check_out_dir(cfg)
    written = set(generate.segments_written(cfg.out_dir, pid, cfg.write_procs))
    policy = Policy(cfg.policy_run, mode=cfg.sample_mode, distill_run=cfg.distill_run)
    planner = policy.planner()
    consts = jax.device_put(planner.consts)
    chunks = [min(cfg.chunk_samples, cfg.samples_per_segment - s)
              for s in range(0, cfg.samples_per_segment, cfg.chunk_samples)]  # fmt: skip
    fns = {n: aggregate.make_chunk_fn(planner, cfg.expert, cfg.sample_every, cfg.frame_stride, n)
           for n in set(chunks)}  # fmt: skip
    step_ns = round(cfg.env.replan_dt * 1e9)
    meta = {"config": generate.config_json(cfg), "seed": cfg.seed, "level": 0, "round": cfg.round}
    total = dict.fromkeys(("samples", "dropped", "replans", "expert_replans", "episodes", "success",
                           "collision", "compile_s"), 0)  # fmt: skip
    todo = [j for j in range(cfg.segments) if j not in written]
    procs = None
    if cfg.write_procs > 1 and todo:
        from fpjax.base.shard_procs import WriterProcesses

        procs = WriterProcesses(cfg.write_procs)
    t0 = time.perf_counter()
    setup_s = t0 - t_start  # the policy's checkpoints and the writers' start
    try:
        for segment in todo:
            _segment(cfg, segment, pid, mesh, planner, consts, fns, chunks, meta, step_ns, total, procs, t0)
        if procs is not None:
            procs.join()
            procs.shutdown()
    except BaseException:
        if procs is not None:
            procs.abort()  # open shards stay invisible; a rerun redoes their segment
        raise
    cli.progress_close()
    wall = time.perf_counter() - t0
    episodes = max(total["episodes"], 1)
    summary = {
        "round": cfg.round,
        "beta": cfg.beta,
        "samples": total["samples"],
        "dropped_infeasible": total["dropped"],
        "flight_hours": total["replans"] * cfg.env.replan_dt / 3600,
        "expert_fraction": total["expert_replans"] / max(total["replans"], 1),
        "episodes_finished": total["episodes"],
        "mixture_success_rate": total["success"] / episodes,
        "mixture_collision_rate": total["collision"] / episodes,
        "wall_s": wall,
        # Where the wall goes: loading before the flight, XLA's compile of the chunk program, and the
        # flight itself (resets, chunks and writing; the last shards' wait included).
        "setup_s": setup_s,
        "compile_s": total["compile_s"],
        "fly_s": wall - total["compile_s"],
        "out_dir": cfg.out_dir,
    }
    print("dagger: " + json.dumps(summary))
    return summary


if __name__ == "__main__":
    cli.run_main(main, DaggerConfig, PRESETS, prog="train.dagger")
