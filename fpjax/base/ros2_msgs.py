"""ROS 2 message definitions (ros2msg text) and a fast CDR encoder for the shard topics.

We encode CDR ourselves instead of through mcap_ros2's dynamic encoder because that one writes a
`uint8[]` one byte per Python call (a 160x96 float32 depth image is 61,440 calls). The byte layout is
plain little-endian CDR (XCDR1, encapsulation 0x0001): primitives aligned to their size, measured
from the end of the 4-byte encapsulation header; sequences carry a uint32 length, fixed arrays do
not; strings carry a uint32 length that counts the trailing NUL. tests/test_mcap_shards.py decodes
every topic with mcap_ros2's public DecoderFactory to prove the layout.
"""

from __future__ import annotations

import struct

import numpy as np

_SEP = "=" * 80

_TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
_HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
_POINT = "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"
_QUAT = "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"
_VEC3 = "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n"


def _schema(top: str, *deps: str) -> str:
    return "\n".join([top, *(f"{_SEP}\n{d}" for d in deps)])


IMAGE = "sensor_msgs/msg/Image"
IMAGE_MSGDEF = _schema(
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
    "uint32 step\nuint8[] data\n",
    _HEADER,
    _TIME,
)

ODOMETRY = "nav_msgs/msg/Odometry"
ODOMETRY_MSGDEF = _schema(
    "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
    "geometry_msgs/TwistWithCovariance twist\n",
    _HEADER,
    _TIME,
    "MSG: geometry_msgs/PoseWithCovariance\ngeometry_msgs/Pose pose\nfloat64[36] covariance\n",
    "MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
    _POINT,
    _QUAT,
    "MSG: geometry_msgs/TwistWithCovariance\ngeometry_msgs/Twist twist\nfloat64[36] covariance\n",
    "MSG: geometry_msgs/Twist\ngeometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n",
    _VEC3,
)

# Our planned trajectory: the curve itself rather than sampled waypoints, so a consumer can evaluate
# any derivative in closed form (paper Sec. III-C).
TRAJECTORY = "flowpilot_msgs/msg/BernsteinTrajectory"
TRAJECTORY_MSGDEF = _schema(
    "# Bernstein curve p(t) = sum_k b_k B_{k,n}(t / duration), t in [0, duration], n = len - 1.\n"
    "# Control points are in header.frame_id; the first num_fixed are pinned by (p0, v0, a0).\n"
    "std_msgs/Header header\nfloat64 duration\nuint8 num_fixed\n"
    "geometry_msgs/Point[] control_points\n",
    _HEADER,
    _TIME,
    _POINT,
)

# One training row of DESIGN.md. depth_seq holds the MCAP sequence numbers of the depth topic's
# messages for the conditioning frame and the 8 future frames (frames shared by samples are stored
# once per shard).
SAMPLE = "flowpilot_msgs/msg/TrainingSample"
SAMPLE_MSGDEF = _schema(
    "std_msgs/Header header\nuint32[9] depth_seq\nfloat32[25] state_goal\nfloat32 speed_cmd\n"
    "float32[24] prev_ctrl\nbool prev_valid\nfloat32[15] label_free\nint64 episode_id\n"
    "int64 world_id\nint8 level\n",
    _HEADER,
    _TIME,
)


class CdrWriter:
    """Appends little-endian CDR fields to one message buffer."""

    __slots__ = ("buf",)

    def __init__(self):
        self.buf = bytearray(b"\x00\x01\x00\x00")

    def _align(self, size: int):
        pad = -(len(self.buf) - 4) % size
        if pad:
            self.buf += bytes(pad)

    def pack(self, fmt: str, *values, align: int):
        self._align(align)
        self.buf += struct.pack("<" + fmt, *values)

    def string(self, text: str):
        raw = text.encode() + b"\x00"
        self.pack("I", len(raw), align=4)
        self.buf += raw

    def header(self, stamp_ns: int, frame_id: str):
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        self.pack("iI", sec, nsec, align=4)
        self.string(frame_id)

    def array(self, values: np.ndarray, dtype: str, sequence: bool):
        """A primitive array; `sequence` adds the uint32 length of an unbounded `T[]` field."""
        arr = np.ascontiguousarray(values, dtype=np.dtype(dtype).newbyteorder("<"))
        if sequence:
            self.pack("I", arr.size, align=4)
        self._align(arr.dtype.itemsize)
        self.buf += arr.tobytes()

    def to_bytes(self) -> bytes:
        return bytes(self.buf)


def encode_image(stamp_ns: int, frame_id: str, depth_HxW: np.ndarray) -> bytes:
    """sensor_msgs/Image, 32FC1 little-endian metres."""
    h, w = depth_HxW.shape
    c = CdrWriter()
    c.header(stamp_ns, frame_id)
    c.pack("II", h, w, align=4)
    c.string("32FC1")
    c.pack("B", 0, align=1)
    c.pack("I", 4 * w, align=4)
    raw = np.ascontiguousarray(depth_HxW, dtype="<f4").data
    c.pack("I", raw.nbytes, align=4)
    c.buf += raw
    return c.to_bytes()


def encode_odometry(
    stamp_ns: int,
    frame_id: str,
    child_frame_id: str,
    p_3: np.ndarray,
    q_wxyz: np.ndarray,
    v_child_3: np.ndarray,
) -> bytes:
    """nav_msgs/Odometry; twist is in child_frame_id as REP 105 says, angular rate left zero."""
    c = CdrWriter()
    c.header(stamp_ns, frame_id)
    c.string(child_frame_id)
    w, x, y, z = (float(v) for v in q_wxyz)
    c.pack("7d", *map(float, p_3), x, y, z, w, align=8)
    c.array(np.zeros(36), "f8", sequence=False)
    c.pack("6d", *map(float, v_child_3), 0.0, 0.0, 0.0, align=8)
    c.array(np.zeros(36), "f8", sequence=False)
    return c.to_bytes()


def encode_trajectory(stamp_ns: int, frame_id: str, duration_s: float, ctrl_Kx3, num_fixed: int):
    """flowpilot_msgs/BernsteinTrajectory."""
    c = CdrWriter()
    c.header(stamp_ns, frame_id)
    c.pack("d", float(duration_s), align=8)
    c.pack("B", int(num_fixed), align=1)
    ctrl = np.asarray(ctrl_Kx3, np.float64)
    c.pack("I", ctrl.shape[0], align=4)
    c.array(ctrl.ravel(), "f8", sequence=False)
    return c.to_bytes()


def encode_sample(stamp_ns: int, frame_id: str, depth_seq_9, row: dict) -> bytes:
    """flowpilot_msgs/TrainingSample from one row of DESIGN.md's table (numpy scalars/arrays)."""
    c = CdrWriter()
    c.header(stamp_ns, frame_id)
    c.array(depth_seq_9, "u4", sequence=False)
    c.array(row["state_goal"], "f4", sequence=False)
    c.array(row["speed_cmd"], "f4", sequence=False)
    c.array(row["prev_ctrl"].ravel(), "f4", sequence=False)
    c.pack("?", bool(row["prev_valid"]), align=1)
    c.array(row["label_free"].ravel(), "f4", sequence=False)
    c.pack("qqb", int(row["episode_id"]), int(row["world_id"]), int(row["level"]), align=8)
    return c.to_bytes()
