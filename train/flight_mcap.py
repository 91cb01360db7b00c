"""Recorded closed-loop flights as MCAP files in standard ROS 2 types: Foxglove opens one with no plugin.

One file per flight (MCAP profile ros2, ros2msg schemas, CDR, zstd chunks), every stamp on simulation
time from the episode's start (log time == header stamp), positions in the frame ``world``:

  /flowpilot/obstacles    visualization_msgs/msg/MarkerArray  trunks (CYLINDER), boxes (CUBE), start and
                          goal (SPHERE, the goal's success radius); once, at t = 0
  /flowpilot/path         nav_msgs/msg/Path  the flown path at the replan instants; once, at t = 0, so
                          the whole flight shows from the start of playback
  /flowpilot/plan         nav_msgs/msg/Path  each plan sampled over its horizon, at its replan time
  /flowpilot/pose         geometry_msgs/msg/PoseStamped  the vehicle at each replan instant
  /tf                     tf2_msgs/msg/TFMessage  world -> flowpilot/base_link, the same poses
  /flowpilot/depth        sensor_msgs/msg/Image 32FC1 metres (0 = no return): what the planner saw
  /flowpilot/future_depth sensor_msgs/msg/Image 32FC1: a plan's predicted future frames side by side,
                          only when the flight carries them
  metadata "flowpilot_flight": planner, cell, outcome, ...

A closed-loop trace (envs.closed_loop.run, record=True) holds positions and plans but neither attitude
nor images, so `replay` flies the recorded plans again from the episode's reset state: that gives the
attitude, the depth image and the world-frame plan at every replan, and its positions are checked
against the recorded ones (`Flight.meta["replay_max_deviation_m"]`).
"""

from __future__ import annotations

import dataclasses
import os
import re
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mcap.writer import CompressionType, Writer

from envs import closed_loop, forest, quadrotor
from envs import env as envlib
from fpjax import bernstein as bz
from fpjax import statevec as sv
from fpjax.base import geometry as geo
from fpjax.base import ros2_msgs as msgs
from fpjax.base.mcap_shards import BODY_FRAME_ID, DEPTH_FRAME_ID

WORLD_FRAME_ID = "world"
METADATA_NAME = "flowpilot_flight"
PLAN_SAMPLES = 17  # points per plan: 0.1 s apart over the 1.6 s horizon
TOPIC_OBSTACLES, TOPIC_PATH, TOPIC_PLAN = "/flowpilot/obstacles", "/flowpilot/path", "/flowpilot/plan"
TOPIC_POSE, TOPIC_TF = "/flowpilot/pose", "/tf"
TOPIC_DEPTH, TOPIC_FUTURE = "/flowpilot/depth", "/flowpilot/future_depth"

# ros2msg text of each type (humble's definitions; comments dropped), keyed as in "MSG:" headers.
_MARKER = (
    "int32 ARROW=0\nint32 CUBE=1\nint32 SPHERE=2\nint32 CYLINDER=3\nint32 ADD=0\nint32 DELETE=2\n"
    "int32 DELETEALL=3\nstd_msgs/Header header\nstring ns\nint32 id\nint32 type\nint32 action\n"
    "geometry_msgs/Pose pose\ngeometry_msgs/Vector3 scale\nstd_msgs/ColorRGBA color\n"
    "builtin_interfaces/Duration lifetime\nbool frame_locked\ngeometry_msgs/Point[] points\n"
    "std_msgs/ColorRGBA[] colors\nstring text\nstring mesh_resource\nbool mesh_use_embedded_materials\n"
)
_DEFS = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec\n",
    "builtin_interfaces/Duration": "int32 sec\nuint32 nanosec\n",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "std_msgs/ColorRGBA": "float32 r\nfloat32 g\nfloat32 b\nfloat32 a\n",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    "geometry_msgs/Pose": "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
    "geometry_msgs/PoseStamped": "std_msgs/Header header\ngeometry_msgs/Pose pose\n",
    "geometry_msgs/Transform": "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n",
    "geometry_msgs/TransformStamped": (
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform\n"
    ),
    "tf2_msgs/TFMessage": "geometry_msgs/TransformStamped[] transforms\n",
    "nav_msgs/Path": "std_msgs/Header header\ngeometry_msgs/PoseStamped[] poses\n",
    "visualization_msgs/Marker": _MARKER,
    "visualization_msgs/MarkerArray": "visualization_msgs/Marker[] markers\n",
}
CYLINDER, CUBE, SPHERE = 3, 1, 2
_IDENTITY = (1.0, 0.0, 0.0, 0.0)  # wxyz


def _deps(name: str, seen: list[str]) -> list[str]:
    """Message types `name` uses, depth first, each once (the order rosbag2 writes them)."""
    for line in _DEFS[name].splitlines():
        ftype = re.sub(r"\[.*\]$", "", line.split()[0])
        if "/" in ftype and ftype not in seen:
            seen.append(ftype)
            _deps(ftype, seen)
    return seen


def msgdef(name: str) -> str:
    """The concatenated ros2msg schema text of `name` ("pkg/Type") and its dependencies."""
    sep = "=" * 80
    return "\n".join([_DEFS[name], *(f"{sep}\nMSG: {d}\n{_DEFS[d]}" for d in _deps(name, []))])


def schema_name(name: str) -> str:
    pkg, typ = name.split("/")
    return f"{pkg}/msg/{typ}"


class Marker(NamedTuple):
    ns: str
    id: int
    type: int
    pos: tuple
    quat_wxyz: tuple
    scale: tuple
    rgba: tuple


def _pose(c: msgs.CdrWriter, p_3, q_wxyz) -> None:
    w, x, y, z = (float(v) for v in q_wxyz)
    c.pack("7d", *(float(v) for v in p_3), x, y, z, w, align=8)


def encode_pose_stamped(stamp_ns: int, frame_id: str, p_3, q_wxyz) -> bytes:
    c = msgs.CdrWriter()
    c.header(stamp_ns, frame_id)
    _pose(c, p_3, q_wxyz)
    return c.to_bytes()


def encode_path(stamp_ns: int, frame_id: str, stamps_ns, pos_Nx3, quat_Nx4) -> bytes:
    """nav_msgs/Path; every pose carries its own stamp."""
    c = msgs.CdrWriter()
    c.header(stamp_ns, frame_id)
    c.pack("I", len(pos_Nx3), align=4)
    for t, p, q in zip(stamps_ns, pos_Nx3, quat_Nx4, strict=True):
        c.header(int(t), frame_id)
        _pose(c, p, q)
    return c.to_bytes()


def encode_tf(stamp_ns: int, parent: str, child: str, p_3, q_wxyz) -> bytes:
    """tf2_msgs/TFMessage with one transform parent -> child."""
    c = msgs.CdrWriter()
    c.pack("I", 1, align=4)
    c.header(stamp_ns, parent)
    c.string(child)
    _pose(c, p_3, q_wxyz)  # Vector3 translation then Quaternion rotation: the same layout as a Pose
    return c.to_bytes()


def encode_markers(stamp_ns: int, frame_id: str, markers: list[Marker]) -> bytes:
    """visualization_msgs/MarkerArray of ADD markers that never expire."""
    c = msgs.CdrWriter()
    c.pack("I", len(markers), align=4)
    for m in markers:
        c.header(stamp_ns, frame_id)
        c.string(m.ns)
        c.pack("iii", m.id, m.type, 0, align=4)
        _pose(c, m.pos, m.quat_wxyz)
        c.pack("3d", *(float(v) for v in m.scale), align=8)
        c.pack("4f", *m.rgba, align=4)
        c.pack("iI?", 0, 0, False, align=4)  # lifetime 0 (forever), frame_locked
        c.pack("II", 0, 0, align=4)  # points[], colors[]
        c.string("")  # text
        c.string("")  # mesh_resource
        c.pack("?", False, align=1)
    return c.to_bytes()


def obstacle_markers(world: forest.World, goal_radius: float) -> list[Marker]:
    """One marker per valid trunk, box and capsule of one (unbatched) world, plus start and goal. A
    capsule shows as a cylinder along its segment (a sphere when its ends meet)."""
    w = jax.tree.map(np.asarray, world)
    h = float(w.tree_h)
    out = []
    for i in np.flatnonzero(w.tree_valid_N):
        x, y, r = (float(v) for v in w.trees_Nx3[i])
        out.append(Marker("trees", int(i), CYLINDER, (x, y, h / 2), _IDENTITY, (2 * r, 2 * r, h),
                          (0.45, 0.32, 0.2, 1.0)))  # fmt: skip
    for i in np.flatnonzero(w.box_valid_M):
        q = tuple(geo.yaw_quat(float(w.box_yaw_M[i])).tolist())
        out.append(Marker("boxes", int(i), CUBE, tuple(w.box_center_Mx3[i]), q,
                          tuple(2 * w.box_half_Mx3[i]), (0.6, 0.6, 0.65, 1.0)))  # fmt: skip
    for i in np.flatnonzero(w.cap_valid_K):
        a, b, r = w.cap_a_Kx3[i].astype(np.float64), w.cap_b_Kx3[i].astype(np.float64), float(w.cap_r_K[i])
        length = float(np.linalg.norm(b - a))
        bark = (0.45, 0.32, 0.2, 1.0)
        if length < 1e-6:
            out.append(
                Marker("capsules", int(i), SPHERE, tuple(a), _IDENTITY, (2 * r,) * 3, (0.3, 0.5, 0.25, 1.0))
            )
            continue
        u = (b - a) / length
        q = np.array([1.0 + u[2], -u[1], u[0], 0.0])  # wxyz: turns the marker's z onto the segment
        q = q / np.linalg.norm(q) if q[0] > 1e-9 else np.array([0.0, 1.0, 0.0, 0.0])
        out.append(Marker("capsules", int(i), CYLINDER, tuple(0.5 * (a + b)), tuple(q.tolist()),
                          (2 * r, 2 * r, length), bark))  # fmt: skip
    d = 2 * goal_radius
    out.append(Marker("goal", 0, SPHERE, tuple(w.goal_x3), _IDENTITY, (d, d, d), (0.1, 0.8, 0.2, 0.4)))
    start = Marker("start", 0, SPHERE, tuple(w.start_x3), _IDENTITY, (0.3, 0.3, 0.3), (0.2, 0.4, 1.0, 0.8))
    out.append(start)
    return out


@dataclasses.dataclass(frozen=True)
class Flight:
    """One episode on the host. Row i of pos/quat/depth is the replan instant t_i = i * dt, i = 0..n
    (row 0 the reset state, n the steps flown); plan i (n of them) was made at t_i."""

    world: forest.World  # unbatched
    dt: float  # s between replans
    pos: np.ndarray  # (n+1, 3) m, world
    quat: np.ndarray  # (n+1, 4) body to world, wxyz
    plans: np.ndarray  # (n, K, 3) each plan sampled over its horizon, world frame
    depth: np.ndarray | None = None  # (n+1, H, W) metres
    future_depth: np.ndarray | None = None  # (n, F, H, W) metres, predicted by plan i
    goal_radius: float = 1.0
    horizon_s: float = bz.HORIZON_S  # s covered by each plan
    meta: dict = dataclasses.field(default_factory=dict)  # str -> str


def _stamp_ns(i: int, dt: float) -> int:
    return round(i * dt * 1e9)


def _messages(flight: Flight):
    """(topic, stamp_ns, CDR) in time order."""
    f, W = flight, WORLD_FRAME_ID
    n = len(f.plans)
    stamps = [_stamp_ns(i, f.dt) for i in range(n + 1)]
    yield TOPIC_OBSTACLES, 0, encode_markers(0, W, obstacle_markers(f.world, f.goal_radius))
    yield TOPIC_PATH, 0, encode_path(0, W, stamps, f.pos, f.quat)
    for i, t in enumerate(stamps):
        yield TOPIC_TF, t, encode_tf(t, W, BODY_FRAME_ID, f.pos[i], f.quat[i])
        yield TOPIC_POSE, t, encode_pose_stamped(t, W, f.pos[i], f.quat[i])
        if f.depth is not None:
            yield TOPIC_DEPTH, t, msgs.encode_image(t, DEPTH_FRAME_ID, f.depth[i])
        if i < n:
            k = len(f.plans[i])
            plan_t = [t + _stamp_ns(j, f.horizon_s / (k - 1)) for j in range(k)]
            yield TOPIC_PLAN, t, encode_path(t, W, plan_t, f.plans[i], [_IDENTITY] * k)
            if f.future_depth is not None:
                strip = np.concatenate(list(f.future_depth[i]), axis=1)  # F frames left to right
                yield TOPIC_FUTURE, t, msgs.encode_image(t, DEPTH_FRAME_ID, strip)


_TOPIC_TYPES = {
    TOPIC_OBSTACLES: "visualization_msgs/MarkerArray",
    TOPIC_PATH: "nav_msgs/Path",
    TOPIC_PLAN: "nav_msgs/Path",
    TOPIC_POSE: "geometry_msgs/PoseStamped",
    TOPIC_TF: "tf2_msgs/TFMessage",
}


def _register(mcap: Writer, topic: str, schemas: dict) -> int:
    if topic in (TOPIC_DEPTH, TOPIC_FUTURE):
        name, text = msgs.IMAGE, msgs.IMAGE_MSGDEF
    else:
        name, text = schema_name(_TOPIC_TYPES[topic]), msgdef(_TOPIC_TYPES[topic])
    if name not in schemas:
        schemas[name] = mcap.register_schema(name, "ros2msg", text.encode())
    return mcap.register_channel(topic, "cdr", schemas[name])


def write(path: str, flight: Flight) -> None:
    """Write `flight` to `path` atomically: a hidden temp file in the same folder, fsynced, renamed."""
    head, tail = os.path.split(path)
    tmp = os.path.join(head, f".{tail}.tmp")
    try:
        with open(tmp, "wb") as f:
            mcap = Writer(f, compression=CompressionType.ZSTD)
            mcap.start(profile="ros2", library="flowpilot-jax train.flight_mcap")
            channels, schemas, seq = {}, {}, {}
            for topic, stamp, data in _messages(flight):
                if topic not in channels:
                    channels[topic] = _register(mcap, topic, schemas)
                seq[topic] = seq.get(topic, -1) + 1
                mcap.add_message(channels[topic], stamp, data, stamp, sequence=seq[topic])
            mcap.add_metadata(METADATA_NAME, {k: str(v) for k, v in flight.meta.items()})
            mcap.finish()
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _at_replan(state: envlib.State):
    qs = jax.vmap(quadrotor.read_state)(state.data)
    return {"pos": qs.pos_x3, "quat": qs.quat_x4, "depth": state.obs.depth_HxW}


@jax.jit
def replay(state0_B: envlib.State, ctrl_SxBx8x3) -> dict:
    """Fly recorded plans (ego frame, as in a trace) again from the reset states -> pos, quat, depth at
    the S+1 replan instants and `plan` (S, B, PLAN_SAMPLES, 3), each plan sampled in the world frame."""
    cfg = state0_B.cfg
    t_K = jnp.linspace(0.0, cfg.horizon_s, PLAN_SAMPLES)

    def body(state, ctrl):
        row = _at_replan(state)
        # The same ego-to-world map as envs.env.step applies to the plan it executes.
        world_ctrl = sv.ego_to_world_points(ctrl, row["pos"], sv.yaw_of_quat(row["quat"]))
        row["plan"] = bz.position(world_ctrl, t_K, cfg.horizon_s)
        return envlib.step_batch(state, ctrl), row

    last, rows = jax.lax.scan(body, state0_B, ctrl_SxBx8x3)
    end = _at_replan(last)
    return {k: jnp.concatenate([v, end[k][None]]) if k in end else v for k, v in rows.items()}


def steps_flown(done_S) -> int:
    """Replans until the episode ended (all of them if it never did)."""
    done_S = np.asarray(done_S)
    return int(np.argmax(done_S)) + 1 if done_S.any() else done_S.size


def outcome(ep: dict, b: int) -> str:
    """How episode b of `closed_loop.episode_metrics` ended."""
    for key in ("success", "collision", "out_of_bounds", "diverged", "timeout"):
        if ep[key][b]:
            return key
    return "unknown"


def pick(n: int, trial_B) -> list[int]:
    """Up to n episodes: trial 0 of every cell first (in batch order), then trial 1, ..."""
    trial_B = np.asarray(trial_B)
    return sorted(range(trial_B.size), key=lambda b: (trial_B[b], b))[:n]


def flights(state0_B: envlib.State, trace: dict, idx, metas: list[dict]) -> list[Flight]:
    """The Flights of episodes `idx` of a recorded batch: `state0_B` its reset states, `trace` the
    closed loop's (S, B, ...) trace, metas one dict per index."""
    idx = np.asarray(idx)
    state0 = jax.tree.map(lambda a: a[idx], state0_B)
    tr = jax.device_get(jax.tree.map(lambda a: a[:, idx], trace))
    rep = jax.device_get(replay(state0, jnp.asarray(tr["ctrl_ego"])))
    worlds = jax.device_get(state0.world)
    out = []
    for k, meta in enumerate(metas):
        n = steps_flown(tr["done"][:, k])
        # Recorded positions (what happened) for the path; the replay gives what the trace lacks.
        pos = np.concatenate([rep["pos"][:1, k], tr["pos"][:n, k]])
        dev = float(np.abs(rep["pos"][: n + 1, k] - pos).max())
        out.append(Flight(
            world=jax.tree.map(lambda a, k=k: a[k], worlds), dt=state0_B.cfg.replan_dt, pos=pos,
            quat=rep["quat"][: n + 1, k], plans=rep["plan"][:n, k], depth=rep["depth"][: n + 1, k],
            goal_radius=state0_B.cfg.goal_radius, horizon_s=state0_B.cfg.horizon_s,
            meta={**meta, "steps": n, "replay_max_deviation_m": f"{dev:.3g}"},
        ))  # fmt: skip
    return out


def write_batch(out_dir: str, state0_B, trace, final_B, speeds_B, episodes: list[tuple[int, str, dict]]):
    """Write episodes [(batch index, file stem, meta)] of a recorded batch to out_dir/<stem>.mcap ->
    (paths, worst replay deviation in m)."""
    os.makedirs(out_dir, exist_ok=True)
    ep = closed_loop.episode_metrics(final_B, speeds_B)
    metas = [{**meta, "outcome": outcome(ep, b), "time_s": f"{ep['time'][b]:.2f}"} for b, _, meta in episodes]
    flist = flights(state0_B, trace, [b for b, _, _ in episodes], metas)
    paths = [os.path.join(out_dir, f"{stem}.mcap") for _, stem, _ in episodes]
    for path, flight in zip(paths, flist, strict=True):
        write(path, flight)
    return paths, max((float(f.meta["replay_max_deviation_m"]) for f in flist), default=0.0)
