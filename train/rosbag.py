"""Recorded flights (ROS 2 MCAP bags) -> training samples in DESIGN.md's format.

A bag needs a depth topic (sensor_msgs/msg/Image, 16UC1/mono16 or 32FC1 at `depth_scale_m` metres per
unit: by default 0.001 for the integer encodings, e.g. a RealSense D455 at 848x480 in mm, and 1 for
32FC1) and an odometry topic (nav_msgs/msg/Odometry). A bag whose depth cannot be metres at that scale
(median valid depth outside `median_range_m`, or less than `min_valid_frac` of the preprocessed pixels
valid) is refused with its numbers and the likely cause, rather than training on blank frames.

Depth is preprocessed as onboard (`preprocess_depth`):
  1. metres; non-finite, <= 0, < min_range or > max_range (6 m, the D455's useful range) -> 0 invalid;
  2. resize to 160x96 (paper: "resized to 160x96", no crop) with cv2.INTER_NEAREST_EXACT by default:
     one source pixel per output pixel, taken at the output pixel's centre, which is what our
     simulator's per-pixel-centre rays measure, and it never blends a foreground edge with the
     background into depths that exist nowhere in the scene. "area" instead averages the valid
     pixels of each footprint (invalid ones excluded) and keeps it only where >= area_min_valid of
     the footprint is valid;
  3. hole filling at 160x96: 4-connected invalid regions of at most max_hole_px pixels (stereo
     dropouts, occlusion shadows) are filled from their neighbours by repeated 3x3 max filters, the
     farthest neighbour winning as in the RealSense "farest_from_around" mode (a shadow belongs to
     the background). Larger invalid regions (sky, out of range) stay 0.

Samples are taken every `sample_dt_s` at depth frames; the 8 future frames are the frames nearest to
t + 0.2 k (k = 1..8), each within `future_tol_s`, else the sample is dropped. State, goal, labels and
previous plans come from the flown track: the label is the least-squares Bernstein fit
(fpjax.bernstein.fit_free_points) of the path flown over the next T seconds with b0..b2 pinned by the
sample's (p0, v0, a0); the goal is the pose `goal_ahead_s` further along that path; the previous plan
is the previous sample's curve moved into the current ego frame; the commanded speed (not recorded)
is the mean flown speed over the goal window. Velocity comes from the odometry twist; acceleration
and jerk from central differences with step h on the linearly interpolated velocity,
  a(t) = (v(t+h) - v(t-h)) / 2h,   j(t) = (v(t+2h) - 2 v(t) + v(t-2h)) / 4h^2,
both O(h^2) accurate; a larger h trades bias for less amplified sensor noise. Float64 throughout.
"""

from __future__ import annotations

import functools
import os
import zlib
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from fpjax import bernstein as bz
from fpjax import statevec as sv
from fpjax.base import geometry as geo
from fpjax.base.depth_preprocess import DepthConfig, preprocess_depth
from fpjax.base.geometry import quat_to_rot
from fpjax.base.mcap_shards import FRAME_DT_S

_IMAGE, _ODOMETRY = "sensor_msgs/msg/Image", "nav_msgs/msg/Odometry"
_DEPTH_DTYPES = {"16UC1": "u2", "mono16": "u2", "32FC1": "f4"}


class DataError(ValueError):
    """Unreadable or unexpected input; the message names the file (and topic)."""


@dataclass(frozen=True)
class BagConfig:
    depth_topic: str = "/camera/depth/image_rect_raw"
    odom_topic: str = "/odom"  # the one default; train.common.DataConfig takes it from here
    depth_scale_m: float | None = None  # m per unit; None: 0.001 for 16UC1/mono16 (D455: mm), 1 for 32FC1
    expected_hw: tuple[int, int] | None = (480, 848)  # None: any size, but constant in a bag
    min_valid_frac: float = 0.1  # of the preprocessed pixels over the bag, else the bag is refused
    median_range_m: tuple[float, float] = (0.1, 20.0)  # plausible median of the valid raw depth
    stamp: str = "header"  # "header" (sensor time) | "log"
    twist_frame: str = "child"  # REP 105 body twist; "parent" for world-frame twist (VINS-Fusion)
    sample_dt_s: float = 0.1
    future_tol_s: float = 0.02
    goal_ahead_s: float = 3.0
    diff_step_s: float = 0.05
    max_odom_gap_s: float = 0.1
    n_fit: int = 16
    depth: DepthConfig = field(default_factory=DepthConfig)


# --- Kinematics of the flown track -------------------------------------------------------------
@dataclass(frozen=True)
class Track:
    """Odometry sorted by time: t_M seconds, p_Mx3 and v_Mx3 in the world frame, q_Mx4 wxyz unit."""

    t_M: np.ndarray
    p_Mx3: np.ndarray
    q_Mx4: np.ndarray
    v_Mx3: np.ndarray


def interp_rows(t_Q: np.ndarray, t_M: np.ndarray, x_MxK: np.ndarray) -> np.ndarray:
    """Piecewise-linear interpolation of every column; t_Q of any shape -> t_Q.shape + (K,)."""
    flat = np.ravel(t_Q)
    cols = [np.interp(flat, t_M, x_MxK[:, k]) for k in range(x_MxK.shape[1])]
    return np.stack(cols, -1).reshape(np.shape(t_Q) + (x_MxK.shape[1],))


def interp_quat(t_Q: np.ndarray, t_M: np.ndarray, q_Mx4: np.ndarray) -> np.ndarray:
    """Normalized linear interpolation (nlerp) of unit quaternions, sign-aligned per interval.

    At odometry rates (>= 30 Hz) the rotation per interval is small and nlerp's angle error, of
    third order in it, is far below the attitude estimate's own error."""
    flat = np.ravel(t_Q)
    i = np.clip(np.searchsorted(t_M, flat, side="right") - 1, 0, len(t_M) - 2)
    w = np.clip((flat - t_M[i]) / (t_M[i + 1] - t_M[i]), 0.0, 1.0)[:, None]
    q0, q1 = q_Mx4[i], q_Mx4[i + 1]
    q1 = np.where(np.sum(q0 * q1, -1, keepdims=True) < 0, -q1, q1)
    q = (1 - w) * q0 + w * q1
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return q.reshape(np.shape(t_Q) + (4,))


def derivatives(track: Track, t_Q: np.ndarray, h: float):
    """(v, a, j) at t_Q from the velocity stream by central differences (module docstring)."""
    v0, vp, vm, vpp, vmm = (interp_rows(t_Q + dt, track.t_M, track.v_Mx3) for dt in (0, h, -h, 2 * h, -2 * h))
    return v0, (vp - vm) / (2 * h), (vpp - 2 * v0 + vmm) / (4 * h * h)


def flown_speed(track: Track, t_S: np.ndarray, window_s: float, n: int = 16) -> np.ndarray:
    """Mean flown speed over [t, t + window] (the commanded speed of a recorded flight is unknown)."""
    v = interp_rows(t_S[:, None] + np.linspace(0.0, window_s, n), track.t_M, track.v_Mx3)
    return np.linalg.norm(v, axis=-1).mean(-1)


@functools.partial(jax.jit, static_argnames=("horizon_s",))
def _ego_labels(p, v, a, j, q, pg, vg, ag, path_world_SxNx3, tau_N, horizon_s):
    """World kinematics -> (s, free, prev) in each sample's ego frame; one compiled function so a
    bag costs one XLA compile, not one per eager op."""
    s = sv.build(p, v, a, j, q, pg, vg, ag)
    yaw = sv.yaw_of_quat(q)
    path_ego = sv.world_to_ego_points(path_world_SxNx3, p, yaw)
    p0, v0, a0 = s[:, geo.P0], s[:, geo.V0], s[:, geo.A0]
    free = bz.fit_free_points(tau_N, path_ego, p0, v0, a0, horizon_s)
    ctrl = bz.full_points(p0, v0, a0, free, horizon_s)
    # Sample i-1's curve in sample i's frame: with x_w = R_i x + p_i, p' = R p + t where
    # R = R_i^T R_{i-1} (a yaw rotation by yaw_{i-1} - yaw_i) and t = R_i^T (p_{i-1} - p_i).
    R = bz.yaw_rotation(yaw[:-1] - yaw[1:])
    t = sv.world_to_ego_vec(p[:-1] - p[1:], yaw[1:])
    prev = bz.transform_points(ctrl[:-1], R, t)
    return s, free, jnp.concatenate([jnp.zeros_like(prev[:1]), prev])


def ego_samples(track: Track, t_S, goal_ahead_s, h, n_fit=16, horizon_s=bz.HORIZON_S):
    """At sample times t_S -> (s_Sx25 state-goal vectors, free_Sx5x3 labels, prev_Sx8x3).

    The label is the least-squares fit of the path flown over (t, t + T] with b0..b2 pinned by the
    sample's (p0 = 0, v0, a0); prev[i] is sample i-1's curve in sample i's ego frame (prev[0] = 0;
    the caller masks rows whose predecessor is not their previous replanning step)."""
    tau_N = np.linspace(horizon_s / n_fit, horizon_s, n_fit)
    t_g = t_S + goal_ahead_s
    world = [interp_rows(t_S, track.t_M, track.p_Mx3), *derivatives(track, t_S, h)]
    world += [interp_quat(t_S, track.t_M, track.q_Mx4), interp_rows(t_g, track.t_M, track.p_Mx3)]
    world += list(derivatives(track, t_g, h)[:2])
    world.append(interp_rows(t_S[:, None] + tau_N, track.t_M, track.p_Mx3))
    # Pad to a power of two (edge rows, so the padded solves stay well posed) to reuse compiles.
    n = len(t_S)
    size = max(64, 1 << (n - 1).bit_length())
    padded = [np.pad(x, [(0, size - n)] + [(0, 0)] * (x.ndim - 1), mode="edge") for x in world]
    with jax.enable_x64(True):
        out = _ego_labels(*padded, tau_N, horizon_s)
        return tuple(np.array(x)[:n] for x in out)  # writable host copies


def _stamp_ns(message, decoded, cfg: BagConfig) -> int:
    if cfg.stamp == "log":
        return message.log_time
    return decoded.header.stamp.sec * 1_000_000_000 + decoded.header.stamp.nanosec


def depth_scale(cfg: BagConfig, dtype: np.dtype) -> float:
    """Metres per unit of a decoded depth image of `dtype`."""
    if cfg.depth_scale_m is not None:
        return cfg.depth_scale_m
    return 0.001 if dtype.kind == "u" else 1.0


@dataclass
class DepthStats:
    """What a bag's depth looks like: preprocessed pixels valid, and a strided sample of the raw depth."""

    valid_px: int = 0
    total_px: int = 0
    raw_m: list = field(default_factory=list)  # finite, > 0 raw depths in metres, some frames

    def add(self, raw_HxW: np.ndarray, scale: float, out_hxw: np.ndarray, sample: bool):
        self.valid_px += int(np.count_nonzero(out_hxw > 0))
        self.total_px += out_hxw.size
        if sample:  # every 8th pixel of a few hundred frames pins the median well enough
            d = raw_HxW[::8, ::8].astype(np.float64) * scale
            self.raw_m.append(d[np.isfinite(d) & (d > 0)])

    def problem(self, cfg: BagConfig, scale: float) -> str | None:
        """Why this depth cannot be metres at `scale` m per unit, or None if it looks plausible."""
        raw = np.concatenate(self.raw_m) if self.raw_m else np.zeros(0)
        frac = self.valid_px / max(self.total_px, 1)
        if raw.size == 0:
            return f"valid fraction {frac:.3f}: no raw pixel is finite and > 0 (an empty depth stream?)"
        med, (lo, hi) = float(np.median(raw)), cfg.median_range_m
        nums = f"valid fraction {frac:.3f}, median valid depth {med:.4g} m at {scale:g} m per unit"
        if not lo <= med <= hi:
            span = f"outside the plausible {lo:g}..{hi:g} m (--data.depth_median_m)"
            return f"{nums}, {span}: {_unit_hint(med, scale, lo, hi)}"
        if frac < cfg.min_valid_frac:
            d = cfg.depth
            return (
                f"{nums}, below min_valid_frac {cfg.min_valid_frac:g}: most pixels are invalid or outside "
                f"{d.min_range_m:g}..{d.max_range_m:g} m (sky, a blocked lens?); lower --data.min_valid_frac "
                "to keep it"
            )
        return None


def _unit_hint(median_m: float, scale: float, lo: float, hi: float) -> str:
    """The likely unit mistake: the power of ten that moves the median nearest the middle of lo..hi."""
    mid = np.log10(lo * hi) / 2
    fits = [e for e in range(-6, 7) if e and lo <= median_m * 10.0**e <= hi]
    if not fits:
        return "set --data.depth_scale to the depth's metres per unit"
    e = min(fits, key=lambda e: abs(np.log10(median_m) + e - mid))
    unit = {-3: "looks like millimetres", -2: "looks like centimetres"}.get(e, f"looks off by 1e{e}")
    return f"{unit}: set --data.depth_scale={scale * 10.0**e:g}"


def _topics_listing(summary) -> str:
    """The bag's topics with their message types and counts, for a 'topic missing' error."""
    counts = summary.statistics.channel_message_counts
    rows = []
    for c in sorted(summary.channels.values(), key=lambda c: c.topic):
        schema = summary.schemas.get(c.schema_id)
        rows.append(f"{c.topic} ({schema.name if schema else '?'}, {counts.get(c.id, 0)} msgs)")
    return ", ".join(rows) or "none"


def _decode_depth(m, cfg: BagConfig, shape: list) -> np.ndarray:
    if m.encoding not in _DEPTH_DTYPES:
        raise DataError(f"encoding {m.encoding!r}, want one of {sorted(_DEPTH_DTYPES)}")
    if (cfg.expected_hw and (m.height, m.width) != tuple(cfg.expected_hw)) or (
        shape and (m.height, m.width) != shape[0]
    ):
        want = cfg.expected_hw or shape[0]
        hint = " (set --data.image_hw=H,W, or empty for any)" if cfg.expected_hw else " (it changed mid-bag)"
        raise DataError(f"image {m.height}x{m.width}, want {want[0]}x{want[1]} (HxW){hint}")
    shape[:] = [(m.height, m.width)]
    dtype = np.dtype(_DEPTH_DTYPES[m.encoding]).newbyteorder(">" if m.is_bigendian else "<")
    if m.step % dtype.itemsize or m.step < m.width * dtype.itemsize or len(m.data) < m.height * m.step:
        raise DataError(f"step {m.step} / {len(m.data)} data bytes do not fit {m.height}x{m.width}")
    rows = np.frombuffer(m.data, dtype, count=m.height * m.step // dtype.itemsize)
    return rows.reshape(m.height, -1)[:, : m.width]


def _read_streams(path: str, cfg: BagConfig, frames_path: str):
    """One pass over the bag -> (depth stamps (F,) ns, frames memmap (F, 96, 160), odometry rows)."""
    topic = "(file)"
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                raise DataError("no summary/statistics section (truncated or unindexed)")
            counts = {}
            for topic, want in [(cfg.depth_topic, _IMAGE), (cfg.odom_topic, _ODOMETRY)]:
                chans = [c for c in summary.channels.values() if c.topic == topic]
                if not chans:
                    raise DataError(f"topic missing; the bag has {_topics_listing(summary)}")
                schema = summary.schemas.get(chans[0].schema_id)
                if schema is None or schema.name != want:
                    raise DataError(f"schema {schema and schema.name!r}, want {want}")
                n_msgs = summary.statistics.channel_message_counts
                counts[topic] = sum(n_msgs.get(c.id, 0) for c in chans)
                if counts[topic] == 0:
                    raise DataError("no messages")
            w, h = cfg.depth.out_wh
            shape_Fxhxw = (counts[cfg.depth_topic], h, w)
            frames = np.lib.format.open_memmap(frames_path, "w+", np.float32, shape_Fxhxw)
            stamps, odom, shape = [], [], []
            stats, every = DepthStats(), max(1, len(frames) // 256)
            topics = [cfg.depth_topic, cfg.odom_topic]
            factory = DecoderFactory()
            # Decode here rather than in iter_decoded_messages so that an error while reading a
            # chunk (which holds both topics) is told apart from one in a topic's message.
            topic = f"{topics[0]} or {topics[1]} (reading chunks)"
            for schema, channel, message in reader.iter_messages(topics=topics, log_time_order=False):
                topic = channel.topic
                decode = factory.decoder_for(channel.message_encoding, schema)
                if decode is None:
                    raise DataError(f"message encoding {channel.message_encoding!r} is not ROS 2 CDR")
                m = decode(message.data)
                if topic == cfg.depth_topic:
                    raw = _decode_depth(m, cfg, shape)
                    scale = depth_scale(cfg, raw.dtype)
                    i = len(stamps)
                    frames[i] = out = preprocess_depth(raw, scale, cfg.depth)
                    stats.add(raw, scale, out, sample=i % every == 0)
                    stamps.append(_stamp_ns(message, m, cfg))
                else:
                    pp, tw = m.pose.pose, m.twist.twist.linear
                    o = pp.orientation
                    row = (_stamp_ns(message, m, cfg), pp.position.x, pp.position.y, pp.position.z)
                    odom.append(row + (o.w, o.x, o.y, o.z, tw.x, tw.y, tw.z))
                topic = f"{topics[0]} or {topics[1]} (reading chunks)"
        if len(stamps) != len(frames):
            raise DataError(f"{len(stamps)} depth messages, the summary counts {len(frames)}")
        topic = cfg.depth_topic
        why = stats.problem(cfg, scale)
        if why:
            raise DataError(why)
        return np.asarray(stamps, np.int64), frames, odom
    except Exception as e:
        raise DataError(f"{path}: topic {topic}: {type(e).__name__}: {e}") from e


def _track(odom: list, cfg: BagConfig, t0_ns: int) -> Track:
    rows = np.asarray(odom, np.float64)
    t_ns = np.asarray([r[0] for r in odom], np.int64)
    order = np.argsort(t_ns, kind="stable")
    t_ns, rows = t_ns[order], rows[order]
    keep = np.concatenate([[True], np.diff(t_ns) > 0])  # duplicate stamps would divide by zero
    rows, t = rows[keep], (t_ns[keep] - t0_ns) * 1e-9
    if len(t) < 2:
        raise DataError(f"{len(t)} distinct odometry stamps, need at least 2")
    q = rows[:, 4:8] / np.linalg.norm(rows[:, 4:8], axis=1, keepdims=True)
    v = rows[:, 8:11]
    if cfg.twist_frame == "child":
        v = np.einsum("mij,mj->mi", quat_to_rot(q), v)
    elif cfg.twist_frame != "parent":
        raise ValueError(f"twist_frame must be 'child' or 'parent', got {cfg.twist_frame!r}")
    return Track(t, rows[:, 1:4], q, v)


def _nearest(t_sorted: np.ndarray, t_Q: np.ndarray):
    """Index of the nearest element of t_sorted and its distance, for any shape of t_Q."""
    i = np.clip(np.searchsorted(t_sorted, t_Q), 1, len(t_sorted) - 1)
    left = (t_Q - t_sorted[i - 1]) < (t_sorted[i] - t_Q)
    i = np.where(left, i - 1, i)
    return i, np.abs(t_sorted[i] - t_Q)


def _odom_covers(track: Track, lo_S, hi_S, max_gap_s) -> np.ndarray:
    bad_gap = np.concatenate([[0], np.cumsum(np.diff(track.t_M) > max_gap_s)])
    inside = (lo_S >= track.t_M[0]) & (hi_S <= track.t_M[-1])
    i_lo = np.clip(np.searchsorted(track.t_M, lo_S, side="right") - 1, 0, len(track.t_M) - 1)
    i_hi = np.clip(np.searchsorted(track.t_M, hi_S, side="left"), 0, len(track.t_M) - 1)
    return inside & (bad_gap[i_hi] == bad_gap[i_lo])


def read_bag(path: str, cfg: BagConfig, level: int, frames_out: str, frames_dtype=np.float32):
    """-> (frames_Fx96x160, depth_idx_Sx9, fields) like mcap_shards.read_shard_frames, for one bag.

    The frames some sample uses are written to the .npy `frames_out` (returned memory-mapped), so a
    long bag never sits in RAM; the full-rate frames pass through a temp file beside it. The frames
    are stored as `frames_dtype` (the data cache stores float16)."""
    tmp = frames_out + ".allframes.npy"
    try:
        stamps_ns, frames_all, odom = _read_streams(path, cfg, tmp)
        if len(stamps_ns) < 9:
            raise DataError(f"{path}: topic {cfg.depth_topic}: {len(stamps_ns)} frames, need 9+")
        order = np.argsort(stamps_ns, kind="stable")
        t0 = int(stamps_ns[order[0]])
        t_F = (stamps_ns[order] - t0) * 1e-9
        track = _track(odom, cfg, t0)
        # Sample instants: the depth frame nearest each point of a sample_dt grid.
        grid = np.arange(t_F[0], t_F[-1], cfg.sample_dt_s)
        cand, err = _nearest(t_F, grid)
        cand = np.unique(cand[err <= cfg.future_tol_s])
        t_S = t_F[cand]
        fut, fut_err = _nearest(t_F, t_S[:, None] + FRAME_DT_S * np.arange(1, 9))
        h = cfg.diff_step_s
        hi = t_S + max(bz.HORIZON_S, cfg.goal_ahead_s + h, 2 * h)
        covered = _odom_covers(track, t_S - 2 * h, hi, cfg.max_odom_gap_s)
        ok = (fut_err <= cfg.future_tol_s).all(1) & covered
        if not ok.any():
            raise DataError(f"{path}: no sample has 8 future frames and odometry over its horizon")
        cand, t_S, fut = cand[ok], t_S[ok], fut[ok]
        s, free, prev_ctrl = ego_samples(track, t_S, cfg.goal_ahead_s, h, cfg.n_fit)
        new_seg = np.concatenate([[True], np.diff(t_S) > 1.5 * cfg.sample_dt_s])
        prev_ctrl[new_seg] = 0.0  # no previous plan at a segment's start
        used, depth_idx = np.unique(order[np.concatenate([cand[:, None], fut], 1)], return_inverse=True)
        n = len(t_S)
        # Provenance: world_id = CRC of the bag name, episode_id = world_id * 2^16 + segment.
        world = zlib.crc32(os.path.basename(path).encode())
        fields = {
            "state_goal": s.astype(np.float32),
            "speed_cmd": flown_speed(track, t_S, cfg.goal_ahead_s).astype(np.float32),
            "prev_ctrl": prev_ctrl.astype(np.float32),
            "prev_valid": ~new_seg,
            "label_free": free.astype(np.float32),
            "episode_id": world * 65536 + np.cumsum(new_seg).astype(np.int64) - 1,
            "world_id": np.full(n, world, np.int64),
            "level": np.full(n, level, np.int8),
        }
        shape_Fxhxw = (len(used),) + frames_all.shape[1:]
        frames = np.lib.format.open_memmap(frames_out, "w+", frames_dtype, shape_Fxhxw)
        for i in range(0, len(used), 1024):  # chunked gather keeps memory bounded
            frames[i : i + 1024] = frames_all[used[i : i + 1024]]
        frames.flush()
        return frames, depth_idx.reshape(n, 9).astype(np.int64), fields
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
