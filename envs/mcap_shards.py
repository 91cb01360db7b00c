"""Simulation-level training shards as ROS 2 MCAP files (issue 4, sec. 2; DESIGN.md sample table).

One shard `shard-p{process:05d}-{index:06d}.mcap` (MCAP profile ros2, ros2msg schemas, CDR, zstd chunks):

  /flowpilot/depth   sensor_msgs/msg/Image, 32FC1 metres, 160x96, 0.0 = invalid. Each distinct frame
                     once per shard (consecutive samples share future frames); MCAP sequence = frame no.
  /flowpilot/sample  flowpilot_msgs/msg/TrainingSample: every per-sample field of DESIGN.md, with
                     depth_seq = frame numbers of the conditioning frame and the 8 future frames.
  /flowpilot/odom    nav_msgs/msg/Odometry in the sample's ego frame (position p0 = 0, orientation q,
                     twist in the body frame per REP 105), for viewing in Foxglove.
  /flowpilot/plan    flowpilot_msgs/msg/BernsteinTrajectory: the label's 8 control points, ego frame.
  metadata "flowpilot": format, config JSON, seed, level, process and shard index, counts.

32FC1 rather than 16UC1 mm because DESIGN's depth is float32 metres and a read must return the
generator's arrays bit for bit; millimetres would quantize them. Shards are written under a hidden
temp name in the same directory, fsynced and os.replace()d, so a visible shard is always complete.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import re
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from mcap_ros2.decoder import DecoderFactory

from envs import ros2_msgs as msgs
from fpjax import bernstein as bz
from fpjax import statevec as sv

FORMAT_VERSION = "1"
METADATA_NAME = "flowpilot"
FRAME_DT_S = 0.2  # DESIGN: future frames 0.2 s apart
DEPTH_FRAME_ID = "flowpilot/camera"
EGO_FRAME_ID = "flowpilot/ego"
BODY_FRAME_ID = "flowpilot/base_link"
TOPIC_DEPTH, TOPIC_SAMPLE = "/flowpilot/depth", "/flowpilot/sample"
TOPIC_ODOM, TOPIC_PLAN = "/flowpilot/odom", "/flowpilot/plan"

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


def last_complete_shard(out_dir: str, process_index: int = 0) -> tuple[int, str] | None:
    """(shard index, path) of the last complete shard of `process_index`, or None: where a rerun
    resumes (its metadata, `read_shard_metadata`, holds the seed and sample count)."""
    done = list_complete_shards(out_dir, process_index)
    return (int(_SHARD_RE.match(os.path.basename(done[-1]))[2]), done[-1]) if done else None


def validate_batch(batch: dict) -> tuple[dict, int]:
    """Batch of DESIGN rows -> (arrays at DESIGN dtypes, B). Only lossless casts are accepted."""
    if set(batch) != set(SAMPLE_SPEC):
        raise KeyError(f"batch keys {sorted(batch)} != DESIGN keys {sorted(SAMPLE_SPEC)}")
    out, size = {}, None
    for key, (shape, dtype) in SAMPLE_SPEC.items():
        arr = np.asarray(batch[key])
        if arr.shape[1:] != shape or (size is not None and arr.shape[0] != size):
            raise ValueError(f"batch[{key!r}] has shape {arr.shape}, want (B, *{shape})")
        if not np.can_cast(arr.dtype, dtype, "safe"):
            raise TypeError(f"batch[{key!r}] dtype {arr.dtype} does not cast safely to {dtype}")
        out[key], size = np.ascontiguousarray(arr, dtype), arr.shape[0]
    return out, size


def _digests(frames_FxHxW: np.ndarray) -> list[bytes]:
    return [hashlib.sha1(f.data).digest() for f in frames_FxHxW]


def quat_to_rot(q_wxyz: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) wxyz -> rotation matrices (..., 3, 3), float64."""
    w, x, y, z = np.moveaxis(np.asarray(q_wxyz, np.float64), -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(r, -1) for r in rows], -2)


class _OpenShard:
    """One shard being written under its temp name."""

    def __init__(self, final_path: str, chunk_size: int):
        self.final_path = final_path
        head, tail = os.path.split(final_path)
        self.tmp_path = os.path.join(head, f".{tail}.tmp")
        self.file = open(self.tmp_path, "wb")
        self.mcap = Writer(self.file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self.mcap.start(profile="ros2", library="flowpilot-jax envs.mcap_shards")
        self.channels = {}
        for topic, name, text in [
            (TOPIC_DEPTH, msgs.IMAGE, msgs.IMAGE_MSGDEF),
            (TOPIC_SAMPLE, msgs.SAMPLE, msgs.SAMPLE_MSGDEF),
            (TOPIC_ODOM, msgs.ODOMETRY, msgs.ODOMETRY_MSGDEF),
            (TOPIC_PLAN, msgs.TRAJECTORY, msgs.TRAJECTORY_MSGDEF),
        ]:
            schema_id = self.mcap.register_schema(name, "ros2msg", text.encode())
            self.channels[topic] = self.mcap.register_channel(topic, "cdr", schema_id)
        self.frame_of_digest: dict[bytes, int] = {}
        self.num_samples = 0

    def write(self, topic: str, stamp_ns: int, seq: int, data: bytes):
        self.mcap.add_message(self.channels[topic], stamp_ns, data, stamp_ns, sequence=seq)

    def frame(self, depth_HxW: np.ndarray, digest: bytes, stamp_ns: int) -> int:
        """Frame number of this exact image (by content digest), writing it if it is new here."""
        number = self.frame_of_digest.get(digest)
        if number is None:
            number = self.frame_of_digest[digest] = len(self.frame_of_digest)
            data = msgs.encode_image(stamp_ns, DEPTH_FRAME_ID, depth_HxW)
            self.write(TOPIC_DEPTH, stamp_ns, number, data)
        return number

    def finish(self, meta: dict[str, str]):
        meta = {**meta, "num_samples": str(self.num_samples)}
        meta["num_frames"] = str(len(self.frame_of_digest))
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


class ShardWriter:
    """Writes batches of DESIGN rows into shards of `shard_size` samples.

    metadata needs "config" (JSON-able or a JSON string), "seed" and "level"; other keys are stored
    JSON-encoded. A new writer resumes after the last complete shard of `process_index` and deletes
    that process's stale temp files (a crashed run's partial shard). Use as a context manager: an
    exception discards the open partial shard, a normal exit closes it as a (smaller) last shard.
    """

    def __init__(
        self,
        out_dir: str,
        shard_size: int,
        metadata: dict,
        process_index: int = 0,
        *,
        chunk_size: int = 4 << 20,
        sample_dt_s: float = 0.1,
    ):
        missing = {"config", "seed", "level"} - set(metadata)
        if missing or shard_size < 1:
            raise ValueError(f"metadata lacks {sorted(missing)} or shard_size {shard_size} < 1")
        os.makedirs(out_dir, exist_ok=True)
        self.out_dir, self.shard_size, self.process_index = out_dir, shard_size, process_index
        self.chunk_size, self.sample_dt_s = chunk_size, sample_dt_s
        self.level = int(metadata["level"])
        config = metadata["config"]
        self._meta = {k: json.dumps(v, sort_keys=True) for k, v in metadata.items()}
        self._meta["config"] = config if isinstance(config, str) else self._meta["config"]
        self._meta.update(format_version=FORMAT_VERSION, process_index=str(process_index))
        self._meta["depth_encoding"] = "32FC1"
        for stale in glob.glob(os.path.join(glob.escape(out_dir), f".shard-p{process_index:05d}-*")):
            os.remove(stale)
        last = last_complete_shard(out_dir, process_index)
        self.next_shard_index = 0 if last is None else last[0] + 1
        self.written: list[str] = []
        self._shard: _OpenShard | None = None
        self._next_stamp_s = 0.0
        self._workers = min(8, os.cpu_count() or 1)
        self._pool = ThreadPoolExecutor(max_workers=self._workers)

    def _open(self) -> _OpenShard:
        name = shard_name(self.process_index, self.next_shard_index)
        return _OpenShard(os.path.join(self.out_dir, name), self.chunk_size)

    def _finish_shard(self):
        meta = {**self._meta, "shard_index": str(self.next_shard_index)}
        self._shard.finish(meta)
        self.written.append(self._shard.final_path)
        self._shard, self.next_shard_index = None, self.next_shard_index + 1

    def add(self, batch: dict, stamp_s=None):
        """Append B samples (dict of arrays, leading dim B, DESIGN keys). stamp_s: the samples'
        times in seconds (scalar or (B,)), used only as ROS stamps; default one `sample_dt_s`
        step per add() call, since a batch is usually many worlds at one simulation time."""
        arrays, size = validate_batch(batch)
        if np.any(arrays["level"] != self.level):
            raise ValueError(f"batch levels {np.unique(arrays['level'])} != shard level {self.level}")
        if stamp_s is None:
            stamp_s, self._next_stamp_s = self._next_stamp_s, self._next_stamp_s + self.sample_dt_s
        stamp_B = np.broadcast_to(np.asarray(stamp_s, np.float64), (size,))
        stamps_ns = np.rint(stamp_B * 1e9).astype(np.int64)
        frame_ns = stamps_ns[:, None] + np.rint(np.arange(9) * FRAME_DT_S * 1e9).astype(np.int64)
        sg = arrays["state_goal"].astype(np.float64)
        p0, v0, a0, q = sg[:, sv.P0], sg[:, sv.V0], sg[:, sv.A0], sg[:, sv.Q]
        ctrl_Bx8x3 = np.asarray(bz.full_points(p0, v0, a0, arrays["label_free"]))
        v_body_Bx3 = np.einsum("bji,bj->bi", quat_to_rot(q), v0)
        # Content digests find frames shared between samples; hashlib drops the GIL on big buffers,
        # so the pool hashes on several cores.
        parts = np.array_split(arrays["depth"].reshape(-1, 96, 160), self._workers)
        digests = [d for part in self._pool.map(_digests, parts) for d in part]
        for i in range(size):  # per sample: a handful of message encodes, no per-pixel work
            if self._shard is None:
                self._shard = self._open()
            sh, t_ns = self._shard, int(stamps_ns[i])
            d = arrays["depth"][i]
            seq = [sh.frame(d[j], digests[i * 9 + j], int(frame_ns[i, j])) for j in range(9)]
            row = {k: v[i] for k, v in arrays.items()}
            n = sh.num_samples
            sh.write(TOPIC_SAMPLE, t_ns, n, msgs.encode_sample(t_ns, EGO_FRAME_ID, seq, row))
            odom = msgs.encode_odometry(t_ns, EGO_FRAME_ID, BODY_FRAME_ID, p0[i], q[i], v_body_Bx3[i])
            sh.write(TOPIC_ODOM, t_ns, n, odom)
            plan = msgs.encode_trajectory(t_ns, EGO_FRAME_ID, bz.HORIZON_S, ctrl_Bx8x3[i], 3)
            sh.write(TOPIC_PLAN, t_ns, n, plan)
            sh.num_samples += 1
            if sh.num_samples == self.shard_size:
                self._finish_shard()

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


def read_shard_frames(path: str) -> tuple[np.ndarray, np.ndarray, dict]:
    """-> (frames_Fx96x160 float32, depth_idx_Nx9 int64 into frames, other DESIGN fields (N, ...)).
    The compact form the pyramid cache stores; `frames[depth_idx]` is the depth of each sample."""
    meta = read_shard_metadata(path)
    if meta.get("format_version") != FORMAT_VERSION:
        raise ShardError(f"{path}: format_version {meta.get('format_version')} != {FORMAT_VERSION}")
    n_frames, n_samples = int(meta["num_frames"]), int(meta["num_samples"])
    frames = np.zeros((n_frames, 96, 160), np.float32)
    seen = np.zeros(n_frames, bool)
    rows: list = [None] * n_samples
    topic = TOPIC_DEPTH
    with open(path, "rb") as f:
        try:
            messages = _open_reader(path, f).iter_decoded_messages(
                topics=[TOPIC_DEPTH, TOPIC_SAMPLE], log_time_order=False
            )
            for _, channel, message, m in messages:
                topic = channel.topic
                if topic == TOPIC_DEPTH:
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
    return frames, depth_idx, fields


def read_shard(path: str) -> dict[str, np.ndarray]:
    """Whole shard as DESIGN arrays with a leading N (depth expanded to (N, 9, 96, 160))."""
    frames, depth_idx, fields = read_shard_frames(path)
    return {"depth": frames[depth_idx], **fields}
