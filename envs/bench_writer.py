"""Shard-writing throughput: ``python -m envs.bench_writer [--procs=1,2,4] [--worlds=64] [--steps=120]``.

Flies the privileged expert for `steps` replans in `worlds` worlds (envs.generate's rollout, the
frames it really renders: their compressibility sets zstd's cost), keeps the step records, then
writes the same samples to MCAP shards, timed:
- baseline: one ShardWriter in this process fed whole rows (each sample's 9 frames, as envs.generate
  wrote them before it handed over distinct frames);
- one ShardWriter in this process fed distinct frames (envs.generate --write_procs=1);
- for each N of `procs`: N writer processes (fpjax.base.shard_procs) fed by envs.generate.ProcessSink.
Rates are flight-hours per wall minute of writing alone (the simulator excluded), with each row's
ratio to the baseline; the work per flight-hour is the same on every row (the same frames and rows
are written). The issue target is 16 written flight-hours per minute on one H100 host.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import shutil
import sys
import tempfile
import time

import jax

from envs import generate
from fpjax.base import cli, mcap_shards, results_io
from fpjax.base.shard_procs import WriterProcesses
from fpjax.mesh import local_world_mesh


@dataclasses.dataclass(frozen=True)
class BenchWriterConfig:
    procs: tuple[int, ...] = (1, 2, 4)  # writer-process counts, one row each
    worlds: int = 64
    steps: int = 120  # replans flown (0.1 s each); samples every `sample_every`
    sample_every: int = 3
    chunk_steps: int = 40  # replans per jitted scan of the rollout
    out_dir: str = ""  # where the shards go (empty: a temp directory, removed after)
    json: str = ""  # also write the rows there, with commit, device, date and command

    def __post_init__(self):
        if not self.procs or min(self.procs) < 1 or self.worlds < 1 or self.steps < 20:
            raise ValueError("procs must be >= 1, worlds >= 1, steps >= 20 (one sample window is 17)")


PRESETS = {"default": BenchWriterConfig(), "quick": BenchWriterConfig(procs=(1, 2), worlds=8, steps=60)}


def record(cfg: generate.GenerateConfig) -> list[tuple]:
    """One segment's (buf, buf_start, pairs, id_base) batches as run_segment hands them out."""
    batches = []
    mesh = local_world_mesh(cfg.worlds, "BenchWriterConfig.worlds")
    fn = generate.make_chunk_fn(cfg.expert, cfg.chunk_steps)

    def keep(buf, buf_start, pairs, id_base):
        batches.append(({k: v.copy() for k, v in buf.items()}, buf_start, pairs.copy(), id_base))

    generate.run_segment(cfg, 0, lambda n: fn, mesh, keep, lambda c: None)
    return batches


def _in_process(cfg, batches, out_dir, distinct: bool) -> float:
    """One in-process writer fed 9-frame rows (RowsSink) or distinct frames (ProcessSink)."""
    t = time.perf_counter()
    with mcap_shards.ShardWriter(
        out_dir, 1 << 40, _meta(cfg), shard_index=0, frame_dt_ns=cfg.frame_dt_ns
    ) as w:
        if distinct:
            sink = generate.ProcessSink(cfg, generate.InProcessWriter(w.add_frames))
        else:
            sink = generate.RowsSink(cfg, w.add)
        for batch in batches:
            sink(*batch)
    return time.perf_counter() - t


def _processes(cfg, batches, out_dir, n) -> float:
    with WriterProcesses(n) as procs:
        for p in range(n):  # started and opened before the clock: generate starts them once
            procs.open(p, out_dir=out_dir, shard_size=1 << 40, metadata=_meta(cfg), shard_index=p,
                       frame_dt_ns=cfg.frame_dt_ns)  # fmt: skip
        procs.sync()
        t = time.perf_counter()
        sink = generate.ProcessSink(cfg, procs)
        for batch in batches:
            sink(*batch)
        for p in range(n):
            procs.close(p)
        procs.join()
        return time.perf_counter() - t


def _meta(cfg):
    return {"config": generate.config_json(cfg), "seed": cfg.seed, "level": 0}


def main(cfg: BenchWriterConfig) -> list[dict]:
    chunk = min(cfg.steps, cfg.chunk_steps)
    gen = dataclasses.replace(generate.GenerateConfig(), worlds=cfg.worlds, segment_steps=cfg.steps,
                              chunk_steps=chunk, sample_every=cfg.sample_every)  # fmt: skip
    print(f"device: {jax.devices()[0].device_kind}; host cores: {os.cpu_count()}; flying {cfg.worlds} worlds "
          f"x {cfg.steps} replans ...", flush=True)  # fmt: skip
    batches = record(gen)
    samples = sum(len(p) for _, _, p, _ in batches)
    flight_h = samples * gen.sample_every * gen.env.replan_dt / 3600  # the flight the samples cover
    root = cfg.out_dir or tempfile.mkdtemp(prefix="bench-writer-")
    print(f"{samples} samples ({flight_h:.3f} flight-h)\n{'writer':>16} {'wall s':>8} {'flight-h/min':>13} "
          f"{'vs baseline':>12}")  # fmt: skip
    rows = []
    base = _in_process(gen, batches, os.path.join(root, "in_process"), distinct=False)
    frames = _in_process(gen, batches, os.path.join(root, "in_process_frames"), distinct=True)
    for name, wall in [("in process", base), ("in process, frames", frames)] + [
        (f"{n} processes", _processes(gen, batches, os.path.join(root, f"procs{n}"), n)) for n in cfg.procs
    ]:
        rate = flight_h / (wall / 60)
        rows.append({"writer": name, "wall_s": wall, "flight_h_per_min": rate, "vs_baseline": base / wall})
        print(f"{name:>16} {wall:>8.2f} {rate:>13.2f} {base / wall:>11.2f}x", flush=True)
    if not cfg.out_dir:
        shutil.rmtree(root, ignore_errors=True)
    if cfg.json:
        result = {
            "benchmark": "envs.bench_writer (shard writing alone, the same expert samples on every row)",
            "command": " ".join(["python -m envs.bench_writer"] + sys.argv[1:]),
            "commit": results_io.git_commit(),
            "device": f"{jax.devices()[0].device_kind}, {os.cpu_count()} host cores",
            "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "samples": samples,
            "flight_hours": flight_h,
            "rows": rows,
        }
        results_io.write_json_atomic(cfg.json, result)
    return rows


if __name__ == "__main__":
    cli.run_main(main, BenchWriterConfig, PRESETS, prog="envs.bench_writer")
