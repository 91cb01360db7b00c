"""Simulation-level training shards as ROS 2 MCAP files (DESIGN.md sample table).

One shard `shard-p{process:05d}-{index:06d}.mcap` (MCAP profile ros2, ros2msg schemas, CDR, zstd chunks):

  /flowpilot/depth   sensor_msgs/msg/Image, 32FC1 metres, 160x96, 0.0 = invalid. Each distinct frame
                     once per shard (consecutive samples share future frames); MCAP sequence = frame no.
  /flowpilot/depth_true  (shards written with_true_depth, e.g. level-1 stereo data) the true depth of
                     each frame above, same number and stamp: what the sensor model is measured against.
  /flowpilot/sample  flowpilot_msgs/msg/TrainingSample: every per-sample field of DESIGN.md, with
                     depth_seq = frame numbers of the conditioning frame and the 8 future frames.
  /flowpilot/odom    nav_msgs/msg/Odometry in the sample's ego frame (position p0 = 0, orientation q,
                     twist in the body frame per REP 105), for viewing in Foxglove.
  /flowpilot/plan    flowpilot_msgs/msg/BernsteinTrajectory: the label's 8 control points, ego frame.
  metadata "flowpilot": format, config JSON, seed, level, process and shard index, counts.

32FC1 rather than 16UC1 mm because DESIGN's depth is float32 metres and a read must return the
generator's arrays bit for bit; millimetres would quantize them. Shards are written under a hidden
temp name in the same directory, fsynced and os.replace()d, so a visible shard is always complete.

Time: one clock per shard, as rosbag2 would record a fleet flying at once under sim time. Every
message's log time, publish time and header stamp are the simulation time since the shard's segment
was reset (envs.generate: replan step i at i * replan_dt, all worlds in lockstep). A depth frame
carries the time it was rendered, so frame k of a sample is stamped at the sample's stamp plus k frame
intervals; frames are shared by content and render time together. Per-world time offsets were not
chosen: every chunk would then span the whole shard's time range, and a player could not stream it.
Within each topic log times never decrease in file order as long as the stamps of successive add()
calls do not decrease (envs.generate's do not): a call's samples are written sorted by time, and frames
newer than the newest sample wait in a reorder buffer (about one horizon of frames) until a later
sample passes them or the shard closes. Sequence numbers stay what readers index by: the sample's
position in the shard in add() order, the frame's number in first-use order.
"""

from __future__ import annotations

import glob
import hashlib
import heapq
import json
import os
import re
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from mcap_ros2.decoder import DecoderFactory

from fpjax.base import curve
from fpjax.base import geometry as geo
from fpjax.base import ros2_msgs as msgs

FORMAT_VERSION = "1"
METADATA_NAME = "flowpilot"
FRAME_DT_S = 0.2  # DESIGN: future frames 0.2 s apart
FRAME_DT_NS = round(FRAME_DT_S * 1e9)  # stamps are integer ns, so shared frames match exactly
DEPTH_FRAME_ID = "flowpilot/camera"
EGO_FRAME_ID = "flowpilot/ego"
BODY_FRAME_ID = "flowpilot/base_link"
TOPIC_DEPTH, TOPIC_SAMPLE = "/flowpilot/depth", "/flowpilot/sample"
TOPIC_ODOM, TOPIC_PLAN = "/flowpilot/odom", "/flowpilot/plan"
TOPIC_DEPTH_TRUE = "/flowpilot/depth_true"

SAMPLE_SPEC = {
    "depth": ((9, 96, 160), np.float32),
    "state_goal": ((25,), np.float32),
    "speed_cmd": ((), np.float32),
    "prev_ctrl": ((8, 3), np.float32),
    "prev_valid": ((), np.bool_),
    "label_free": ((5, 3), np.float32),
    "episode_id": ((), np.int64),
    "world_id": ((), np.int64),
    "level": ((), np.int8),
}
_MCAP_MAGIC = b"\x89MCAP0\r\n"
_SHARD_RE = re.compile(r"^shard-p(\d{5})-(\d{6})\.mcap$")


class ShardError(ValueError):
    """A shard that cannot be read; the message names the file (and topic)."""


def shard_name(process_index: int, shard_index: int) -> str:
    return f"shard-p{process_index:05d}-{shard_index:06d}.mcap"


def _ends_with_magic(path: str) -> bool:
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        if f.tell() < 2 * len(_MCAP_MAGIC):
            return False
        f.seek(-len(_MCAP_MAGIC), os.SEEK_END)
        return f.read() == _MCAP_MAGIC


def list_complete_shards(out_dir: str, process_index: int | None = None) -> list[str]:
    """Complete shards in `out_dir` (optionally of one process), sorted by (process, index).

    Temp files are hidden and never match; the trailing-magic check also rejects a shard that was
    truncated after the fact (e.g. a partial copy)."""
    found = []
    for path in glob.glob(os.path.join(glob.escape(out_dir), "shard-p*.mcap")):
        m = _SHARD_RE.match(os.path.basename(path))
        if m and (process_index is None or int(m[1]) == process_index) and _ends_with_magic(path):
            found.append((int(m[1]), int(m[2]), path))
    return [p for *_, p in sorted(found)]


def remove_temps(out_dir: str, process_index: int) -> None:
    """Delete this process's temp shards in out_dir: a killed writer's partial shards."""
    for stale in glob.glob(os.path.join(glob.escape(out_dir), f".shard-p{process_index:05d}-*")):
        os.remove(stale)


def shard_index_of(path: str) -> int:
    """The shard index in a shard's file name."""
    m = _SHARD_RE.match(os.path.basename(path))
    if m is None:
        raise ShardError(f"{path}: not a shard name (shard-pPPPPP-IIIIII.mcap)")
    return int(m[2])


def last_complete_shard(out_dir: str, process_index: int = 0) -> tuple[int, str] | None:
    """(shard index, path) of the last complete shard of `process_index`, or None: where a rerun
    resumes (its metadata, `read_shard_metadata`, holds the seed and sample count)."""
    done = list_complete_shards(out_dir, process_index)
    return (int(_SHARD_RE.match(os.path.basename(done[-1]))[2]), done[-1]) if done else None


def validate_batch(batch: dict, with_depth: bool = True) -> tuple[dict, int]:
    """Batch of DESIGN rows -> (arrays at DESIGN dtypes, B). Only lossless casts are accepted.
    with_depth=False: every DESIGN key but "depth" (ShardWriter.add_frames)."""
    spec = {k: v for k, v in SAMPLE_SPEC.items() if with_depth or k != "depth"}
    if set(batch) != set(spec):
        raise KeyError(f"batch keys {sorted(batch)} != DESIGN keys {sorted(spec)}")
    out, size = {}, None
    for key, (shape, dtype) in spec.items():
        arr = np.asarray(batch[key])
        if arr.shape[1:] != shape or (size is not None and arr.shape[0] != size):
            raise ValueError(f"batch[{key!r}] has shape {arr.shape}, want (B, *{shape})")
        if not np.can_cast(arr.dtype, dtype, "safe"):
            raise TypeError(f"batch[{key!r}] dtype {arr.dtype} does not cast safely to {dtype}")
        out[key], size = np.ascontiguousarray(arr, dtype), arr.shape[0]
    problem = value_problem({k: v for k, v in out.items() if k != "depth"})  # depth: _check_frames
    if problem:
        raise ValueError(f"batch {problem}")
    return out, size


def value_problem(arrays: dict, row: str = "row") -> str | None:
    """The first implausible value of DESIGN arrays (leading dim = rows), or None: a non-finite float
    anywhere, or a negative depth (0 is the invalid pixel). One NaN pixel would turn every training
    step that draws its clip into a skipped, non-finite step, so it is refused where it enters."""
    for key, arr in arrays.items():
        if arr is None or np.asarray(arr[:0]).dtype.kind != "f":
            continue
        nonneg = key.endswith("depth")  # depth, true_depth
        bad_rows = _bad_rows(arr, nonneg)
        if bad_rows.size:
            r = int(bad_rows[0])
            values = np.asarray(arr[r], np.float64).ravel()
            v = values[_bad(values, nonneg)][0]
            what = "non-finite or negative" if nonneg else "non-finite"
            return f"{key!r}: {bad_rows.size} {row}(s) with {what} values, the first {row} {r} (value {v})"
    return None


def _bad_rows(arr, nonneg: bool, chunk: int = 4096) -> np.ndarray:
    """Rows of `arr` holding a non-finite (or, with nonneg, a negative) value. Chunked so that a
    memory-mapped frame file is checked without loading it whole; a chunk that `_passes` costs two
    reductions."""
    out = []
    for start in range(0, len(arr), chunk):
        a = np.asarray(arr[start : start + chunk])
        if not a.size:
            continue
        if not _passes(a, nonneg):
            out.append(start + np.flatnonzero(_bad(a, nonneg).reshape(len(a), -1).any(axis=1)))
    return np.concatenate(out) if out else np.zeros(0, np.int64)


def _passes(a: np.ndarray, nonneg: bool) -> bool:
    """No NaN, no inf (and with nonneg no negative) in `a`, by one min and one max: NaN fails both
    comparisons. The fast path; `_bad` finds the culprits where it fails."""
    lo, hi = a.min(), a.max()
    return bool((lo >= 0 if nonneg else lo > -np.inf) and hi < np.inf)


def _bad(a: np.ndarray, nonneg: bool) -> np.ndarray:
    """Mask of the non-finite (with nonneg, also the negative) entries of `a`."""
    return ~(np.isfinite(a) & (a >= 0)) if nonneg else ~np.isfinite(a)


class _Frames(NamedTuple):
    """A batch's depth: distinct frames (F, 96, 160), their truth or None, sample i's frame k is
    frames[index[i, k]], one digest per frame, frame_ns (B, 9) the stamps."""

    frames: np.ndarray
    true: np.ndarray | None
    index: np.ndarray
    digests: list
    frame_ns: np.ndarray

    def at(self, i: int, j: int):
        """_OpenShard.frame's arguments for sample i's frame j."""
        f = self.index[i, j]
        return (
            self.frames[f],
            self.digests[f],
            int(self.frame_ns[i, j]),
            None if self.true is None else self.true[f],
        )


def _check_frames(known: dict, pics: _Frames):
    """Refuse (ValueError) a batch before any of it is written if a frame not in `known` (the open
    shard's frames, checked when they came) holds a non-finite value or a negative depth. Only new
    frames are looked at, each by `_passes`: the 9-fold clips of a batch would cost the writer far more."""
    seen = set()
    for i, j in np.ndindex(*pics.index.shape):
        f = pics.index[i, j]
        key = (pics.digests[f], int(pics.frame_ns[i, j]))
        if key in known or key in seen:
            continue
        seen.add(key)
        for name, d in (("depth", pics.frames), ("true_depth", pics.true)):
            if d is not None and not _passes(d[f], nonneg=True):
                bad = d[f][_bad(d[f], nonneg=True)]
                raise ValueError(f"batch {name!r}: sample {i} frame {j} holds {bad.size} "
                                 f"non-finite or negative pixels (value {bad[0]})")  # fmt: skip


def _digests(frames_FxHxW: np.ndarray) -> list[bytes]:
    return [hashlib.sha1(f.data).digest() for f in frames_FxHxW]


class _OpenShard:
    """One shard being written under its temp name."""

    def __init__(self, final_path: str, chunk_size: int, with_true_depth: bool = False):
        self.final_path = final_path
        head, tail = os.path.split(final_path)
        self.tmp_path = os.path.join(head, f".{tail}.tmp")
        self.file = open(self.tmp_path, "wb")
        self.mcap = Writer(self.file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self.mcap.start(profile="ros2", library="flowpilot-jax fpjax.base.mcap_shards")
        self.channels = {}
        for topic, name, text in [
            (TOPIC_DEPTH, msgs.IMAGE, msgs.IMAGE_MSGDEF),
            (TOPIC_SAMPLE, msgs.SAMPLE, msgs.SAMPLE_MSGDEF),
            (TOPIC_ODOM, msgs.ODOMETRY, msgs.ODOMETRY_MSGDEF),
            (TOPIC_PLAN, msgs.TRAJECTORY, msgs.TRAJECTORY_MSGDEF),
        ] + ([(TOPIC_DEPTH_TRUE, msgs.IMAGE, msgs.IMAGE_MSGDEF)] if with_true_depth else []):
            schema_id = self.mcap.register_schema(name, "ros2msg", text.encode())
            self.channels[topic] = self.mcap.register_channel(topic, "cdr", schema_id)
        self.frame_of_key: dict[tuple[bytes, int], int] = {}
        self.held: list[tuple[int, int, bytes]] = []  # heap of (stamp_ns, frame no., CDR) not yet written
        self.newest_sample_ns = -1
        self.num_samples = 0

    def write(self, topic: str, stamp_ns: int, seq: int, data: bytes):
        self.mcap.add_message(self.channels[topic], stamp_ns, data, stamp_ns, sequence=seq)

    def frame(self, depth_HxW: np.ndarray, digest: bytes, stamp_ns: int, true_HxW=None) -> int:
        """Frame number of this exact image rendered at stamp_ns, holding it back if it is new here
        (with its true depth, `true_HxW`, in a shard written with_true_depth).

        The key includes the render time so that every reference's stamp is that frame's own time
        (an all-invalid image, say, recurs at other times)."""
        number = self.frame_of_key.get((digest, stamp_ns))
        if number is None:
            number = self.frame_of_key[(digest, stamp_ns)] = len(self.frame_of_key)
            data = msgs.encode_image(stamp_ns, DEPTH_FRAME_ID, depth_HxW)
            heapq.heappush(self.held, (stamp_ns, number, TOPIC_DEPTH, data))
            if true_HxW is not None:
                true = msgs.encode_image(stamp_ns, DEPTH_FRAME_ID, true_HxW)
                heapq.heappush(self.held, (stamp_ns, number, TOPIC_DEPTH_TRUE, true))
        return number

    def release_frames(self, upto_ns: int | None = None):
        """Write the held frames stamped <= upto_ns (all of them if None), oldest first.

        A later sample's frames are never older than that sample, so once a sample at upto_ns is
        written no frame older than upto_ns can still turn up (given non-decreasing calls)."""
        while self.held and (upto_ns is None or self.held[0][0] <= upto_ns):
            stamp_ns, number, topic, data = heapq.heappop(self.held)
            self.write(topic, stamp_ns, number, data)

    def finish(self, meta: dict[str, str]):
        self.release_frames()
        meta = {**meta, "num_samples": str(self.num_samples)}
        meta["num_frames"] = str(len(self.frame_of_key))
        self.mcap.add_metadata(METADATA_NAME, meta)
        self.mcap.finish()
        self.file.flush()
        os.fsync(self.file.fileno())
        self.file.close()
        os.replace(self.tmp_path, self.final_path)
        dir_fd = os.open(os.path.dirname(self.final_path) or ".", os.O_RDONLY)
        try:  # make the rename itself durable
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)

    def discard(self):
        self.file.close()
        if os.path.exists(self.tmp_path):
            os.remove(self.tmp_path)


def _encode_row(t_ns: int, seq: list[int], row: dict, derived: dict, i: int) -> list[tuple[str, bytes]]:
    """The sample, odometry and plan messages of one row."""
    p0, q, v_body, ctrl = (derived[k][i] for k in ("p0", "q", "v_body", "ctrl"))
    return [
        (TOPIC_SAMPLE, msgs.encode_sample(t_ns, EGO_FRAME_ID, seq, row)),
        (TOPIC_ODOM, msgs.encode_odometry(t_ns, EGO_FRAME_ID, BODY_FRAME_ID, p0, q, v_body)),
        (TOPIC_PLAN, msgs.encode_trajectory(t_ns, EGO_FRAME_ID, curve.HORIZON_S, ctrl, 3)),
    ]


class ShardWriter:
    """Writes batches of DESIGN rows into shards of `shard_size` samples.

    metadata needs "config" (JSON-able or a JSON string), "seed" and "level"; other keys are stored
    JSON-encoded. A new writer resumes after the last complete shard of `process_index` and deletes
    that process's stale temp files (a crashed run's partial shard). Use as a context manager: an
    exception discards the open partial shard, a normal exit closes it as a (smaller) last shard.

    ``shard_index`` fixes the index of the first shard instead (several writers of one process side
    by side, each its own shard: envs.generate writes segment j as shard j); such a writer removes only
    its own shard's stale temp file, never a neighbour's that is being written.
    """

    def __init__(
        self,
        out_dir: str,
        shard_size: int,
        metadata: dict,
        process_index: int = 0,
        *,
        chunk_size: int = 4 << 20,
        frame_dt_ns: int = FRAME_DT_NS,
        sample_dt_ns: int = 100_000_000,
        shard_index: int | None = None,
        with_true_depth: bool = False,
    ):
        missing = {"config", "seed", "level"} - set(metadata)
        if missing or shard_size < 1:
            raise ValueError(f"metadata lacks {sorted(missing)} or shard_size {shard_size} < 1")
        os.makedirs(out_dir, exist_ok=True)
        self.out_dir, self.shard_size, self.process_index = out_dir, shard_size, process_index
        self.with_true_depth = with_true_depth  # add() then takes each sample's true depth too
        self.chunk_size, self.frame_dt_ns, self.sample_dt_ns = chunk_size, int(frame_dt_ns), int(sample_dt_ns)
        self.level = int(metadata["level"])
        config = metadata["config"]
        self._meta = {k: json.dumps(v, sort_keys=True) for k, v in metadata.items()}
        self._meta["config"] = config if isinstance(config, str) else self._meta["config"]
        self._meta.update(format_version=FORMAT_VERSION, process_index=str(process_index))
        self._meta["depth_encoding"] = "32FC1"
        if shard_index is None:
            remove_temps(out_dir, process_index)
            last = last_complete_shard(out_dir, process_index)
            self.next_shard_index = 0 if last is None else last[0] + 1
        else:
            stale = os.path.join(out_dir, f".{shard_name(process_index, shard_index)}.tmp")
            if os.path.exists(stale):
                os.remove(stale)
            self.next_shard_index = shard_index
        self.written: list[str] = []
        self._shard: _OpenShard | None = None
        self._clock_ns = 0  # the default stamps' clock (add() without stamp_ns)
        self._workers = min(8, os.cpu_count() or 1)
        self._pool = ThreadPoolExecutor(max_workers=self._workers)

    def _open(self) -> _OpenShard:
        name = shard_name(self.process_index, self.next_shard_index)
        return _OpenShard(os.path.join(self.out_dir, name), self.chunk_size, self.with_true_depth)

    def _finish_shard(self):
        meta = {**self._meta, "shard_index": str(self.next_shard_index)}
        self._shard.finish(meta)
        self.written.append(self._shard.final_path)
        self._shard, self.next_shard_index = None, self.next_shard_index + 1

    def _stamps(self, stamp_ns, size: int) -> np.ndarray:
        """Per-sample int64 stamps; default: this writer's clock, one `sample_dt_ns` per sample, as
        for one world's consecutive replans."""
        if stamp_ns is None:
            stamps = self._clock_ns + self.sample_dt_ns * np.arange(size, dtype=np.int64)
            self._clock_ns += self.sample_dt_ns * size
            return stamps
        arr = np.asarray(stamp_ns)
        if arr.dtype.kind not in "iu":  # float seconds would round differently per message
            raise TypeError(f"stamp_ns must be integer nanoseconds, got dtype {arr.dtype}")
        if arr.size and arr.min() < 0:
            raise ValueError(f"stamp_ns must be >= 0 (MCAP log times are unsigned), got {arr.min()}")
        return np.broadcast_to(arr.astype(np.int64), (size,))

    def add(self, batch: dict, stamp_ns=None, frame_keys=None, true_depth=None):
        """Append B samples (dict of arrays, leading dim B, DESIGN keys). stamp_ns: the samples'
        simulation times in integer nanoseconds (scalar or (B,)); frame k of sample i is stamped
        stamp_ns[i] + k * frame_dt_ns. Used only as ROS times: the rows read back do not depend on it.

        frame_keys: optional (B, 9) integers naming each depth frame (equal keys: the same image, as a
        generator that knows which render a frame is can say); they replace the content hashes that
        otherwise find the frames samples share, and save hashing every frame.

        true_depth: (B, 9, 96, 160) float32, the true depth of each frame; required exactly when the
        writer was made with_true_depth."""
        arrays, size = validate_batch(batch)
        depth = arrays.pop("depth")
        index = np.arange(size * 9).reshape(size, 9)
        if frame_keys is not None:
            keys = np.asarray(frame_keys)
            if keys.shape != (size, 9) or keys.dtype.kind not in "iu":
                raise ValueError(f"frame_keys must be ({size}, 9) integers, got {keys.shape} {keys.dtype}")
            frame_keys = keys.reshape(-1)
        if true_depth is not None:
            true_depth = np.asarray(true_depth)
            if true_depth.shape != depth.shape:
                raise ValueError(f"true_depth has shape {true_depth.shape}, want {depth.shape}")
            true_depth = true_depth.reshape(-1, 96, 160)
        self._add(arrays, size, depth.reshape(-1, 96, 160), index, stamp_ns, frame_keys, true_depth)

    def add_frames(self, fields: dict, frames_Fx96x160, index_Bx9, stamp_ns=None, frame_keys=None,
                   true_frames=None):  # fmt: skip
        """`add` with the depth given once per distinct frame: sample i's frame k is
        frames_Fx96x160[index_Bx9[i, k]] (fields: the DESIGN keys but "depth"). frame_keys: optional
        (F,) integers naming the frames as in `add`; true_frames: (F, 96, 160), with_true_depth only.
        A generator whose samples share frames sends each frame once (envs.shard_procs)."""
        arrays, size = validate_batch(fields, with_depth=False)
        frames = np.asarray(frames_Fx96x160)
        index = np.asarray(index_Bx9)
        if frames.ndim != 3 or frames.shape[1:] != (96, 160) or not np.can_cast(frames.dtype, np.float32):
            raise ValueError(f"frames must be (F, 96, 160) float32, got {frames.shape} {frames.dtype}")
        if index.shape != (size, 9) or index.dtype.kind not in "iu":
            raise ValueError(f"index must be ({size}, 9) integers, got {index.shape} {index.dtype}")
        if index.size and (index.min() < 0 or index.max() >= len(frames)):
            raise ValueError(f"index holds {index.min()}..{index.max()}, outside the {len(frames)} frames")
        if frame_keys is not None:
            frame_keys = np.asarray(frame_keys)
            if frame_keys.shape != (len(frames),) or frame_keys.dtype.kind not in "iu":
                raise ValueError(f"frame_keys must be ({len(frames)},) integers, got {frame_keys.shape}")
        if true_frames is not None and np.shape(true_frames) != frames.shape:
            raise ValueError(f"true_frames has shape {np.shape(true_frames)}, want {frames.shape}")
        self._add(arrays, size, frames, index, stamp_ns, frame_keys, true_frames)

    def _add(self, arrays, size, frames, index, stamp_ns, frame_keys, true_frames):
        """Both forms of add: fields without depth, frames (F, 96, 160), index (B, 9) into them."""
        if (true_frames is None) == self.with_true_depth:
            raise ValueError(f"true_depth is {'missing' if true_frames is None else 'given'} but this writer "
                             f"was made with_true_depth={self.with_true_depth}")  # fmt: skip
        frames = np.ascontiguousarray(frames, np.float32)
        if true_frames is not None:
            true_frames = np.ascontiguousarray(true_frames, np.float32)
        if np.any(arrays["level"] != self.level):
            raise ValueError(f"batch levels {np.unique(arrays['level'])} != shard level {self.level}")
        stamps_ns = self._stamps(stamp_ns, size)
        frame_ns = stamps_ns[:, None] + self.frame_dt_ns * np.arange(9, dtype=np.int64)
        sg = arrays["state_goal"].astype(np.float64)
        p0, v0, a0, q = sg[:, geo.P0], sg[:, geo.V0], sg[:, geo.A0], sg[:, geo.Q]
        derived = {
            "p0": p0,
            "q": q,
            "ctrl": curve.full_points(p0, v0, a0, arrays["label_free"]),
            "v_body": np.einsum("bji,bj->bi", geo.quat_to_rot(q), v0),
        }
        if frame_keys is not None:
            digests = [k.to_bytes(8, "little", signed=True) for k in frame_keys.astype(np.int64).tolist()]
        else:
            # Content digests find frames shared between samples; hashlib drops the GIL on big buffers,
            # so the pool hashes on several cores.
            parts = np.array_split(frames, self._workers)
            digests = [d for part in self._pool.map(_digests, parts) for d in part]
        pics = _Frames(frames, true_frames, index, digests, frame_ns)
        _check_frames(self._shard.frame_of_key if self._shard else {}, pics)
        start = 0
        while start < size:  # one run of samples per shard they land in
            if self._shard is None:
                self._shard = self._open()
            stop = min(size, start + self.shard_size - self._shard.num_samples)
            self._write_run(range(start, stop), arrays, derived, pics, stamps_ns)
            start = stop
            if self._shard.num_samples == self.shard_size:
                self._finish_shard()

    def _write_run(self, idx: range, arrays, derived, pics: _Frames, stamps_ns):
        """Samples `idx` of a batch into the open shard, written in time order; sequence numbers
        follow the batch order."""
        sh, out = self._shard, []
        for i in idx:  # per sample: a handful of message encodes, no per-pixel work
            t_ns, n = int(stamps_ns[i]), sh.num_samples + (i - idx.start)
            seq = [sh.frame(*pics.at(i, j)) for j in range(9)]
            row = {k: v[i] for k, v in arrays.items()}
            out += [(t_ns, topic, n, data) for topic, data in _encode_row(t_ns, seq, row, derived, i)]
        out.sort(key=lambda m: m[0])  # stable: equal times keep the batch order
        for t_ns, topic, n, data in out:
            sh.write(topic, t_ns, n, data)
        sh.num_samples += len(idx)
        if len(idx):
            sh.newest_sample_ns = max(sh.newest_sample_ns, int(stamps_ns[idx.start : idx.stop].max()))
        sh.release_frames(sh.newest_sample_ns)

    def close(self) -> list[str]:
        """Finish the open partial shard (if any); returns every shard this writer wrote."""
        if self._shard is not None and self._shard.num_samples:
            self._finish_shard()
        self.abort()
        return self.written

    def abort(self):
        """Drop the open partial shard without making it visible."""
        if self._shard is not None:
            self._shard.discard()
            self._shard = None
        self._pool.shutdown(wait=False)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.abort()


def _open_reader(path: str, f):
    try:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        if reader.get_summary() is None:
            raise ShardError("no summary section")
    except Exception as e:
        raise ShardError(f"{path}: not a complete MCAP file ({type(e).__name__}: {e})") from e
    return reader


def read_shard_metadata(path: str) -> dict[str, str]:
    """The shard's "flowpilot" metadata record (all values are strings)."""
    with open(path, "rb") as f:
        for record in _open_reader(path, f).iter_metadata():
            if record.name == METADATA_NAME:
                return dict(record.metadata)
    raise ShardError(f"{path}: no {METADATA_NAME!r} metadata record")


def read_shard_frames(path: str, true_depth: bool = False) -> tuple[np.ndarray, np.ndarray, dict]:
    """-> (frames_Fx96x160 float32, depth_idx_Nx9 int64 into frames, other DESIGN fields (N, ...)).
    The compact form the pyramid cache stores; `frames[depth_idx]` is the depth of each sample.
    true_depth=True: the frames are /flowpilot/depth_true's (a shard written with_true_depth)."""
    meta = read_shard_metadata(path)
    if meta.get("format_version") != FORMAT_VERSION:
        raise ShardError(f"{path}: format_version {meta.get('format_version')} != {FORMAT_VERSION}")
    n_frames, n_samples = int(meta["num_frames"]), int(meta["num_samples"])
    frames = np.zeros((n_frames, 96, 160), np.float32)
    seen = np.zeros(n_frames, bool)
    rows: list = [None] * n_samples
    image_topic = TOPIC_DEPTH_TRUE if true_depth else TOPIC_DEPTH
    topic = image_topic
    with open(path, "rb") as f:
        try:
            messages = _open_reader(path, f).iter_decoded_messages(
                topics=[image_topic, TOPIC_SAMPLE], log_time_order=False
            )
            for _, channel, message, m in messages:
                topic = channel.topic
                if topic == image_topic:
                    if m.encoding != "32FC1" or (m.height, m.width) != (96, 160):
                        raise ShardError(f"{m.encoding} {m.height}x{m.width}, want 32FC1 96x160")
                    frames[message.sequence] = np.frombuffer(m.data, "<f4").reshape(96, 160)
                    seen[message.sequence] = True
                    continue
                rows[message.sequence] = m
        except Exception as e:
            raise ShardError(f"{path}: topic {topic}: {type(e).__name__}: {e}") from e
    n_rows = sum(r is not None for r in rows)
    if not seen.all() or n_rows != n_samples:
        raise ShardError(f"{path}: {seen.sum()}/{n_frames} frames, {n_rows}/{n_samples} samples")
    fields = {}
    for key, (shape, dtype) in SAMPLE_SPEC.items():
        if key != "depth":
            values = np.asarray([getattr(r, key) for r in rows])
            fields[key] = values.reshape((n_samples, *shape)).astype(dtype)
    depth_idx = np.asarray([r.depth_seq for r in rows], np.int64).reshape(n_samples, 9)
    for topic, arrays, row in [(image_topic, {"depth": frames}, "frame"), (TOPIC_SAMPLE, fields, "sample")]:
        problem = value_problem(arrays, row)
        if problem:
            raise ShardError(f"{path}: topic {topic}: {problem}")
    return frames, depth_idx, fields


def read_shard(path: str) -> dict[str, np.ndarray]:
    """Whole shard as DESIGN arrays with a leading N (depth expanded to (N, 9, 96, 160))."""
    frames, depth_idx, fields = read_shard_frames(path)
    return {"depth": frames[depth_idx], **fields}
