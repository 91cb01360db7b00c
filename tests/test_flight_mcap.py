"""train.flight_mcap: flights as ROS 2 MCAP, decoded with mcap's reader and mcap_ros2's DecoderFactory."""

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from envs import closed_loop, forest
from envs import env as envlib
from envs.baselines import yopo
from train import flight_mcap as fm

TYPES = {
    fm.TOPIC_OBSTACLES: "visualization_msgs/msg/MarkerArray",
    fm.TOPIC_PATH: "nav_msgs/msg/Path",
    fm.TOPIC_PLAN: "nav_msgs/msg/Path",
    fm.TOPIC_POSE: "geometry_msgs/msg/PoseStamped",
    fm.TOPIC_TF: "tf2_msgs/msg/TFMessage",
    fm.TOPIC_DEPTH: "sensor_msgs/msg/Image",
    fm.TOPIC_FUTURE: "sensor_msgs/msg/Image",
}


def read(path):
    """topic -> [(log_time, schema name, decoded)], and the file's metadata."""
    out = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            out.setdefault(channel.topic, []).append((message.log_time, schema.name, decoded))
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return out, meta


def ns(stamp):
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def xyz(p):
    return [p.x, p.y, p.z]


def wxyz(q):
    return [q.w, q.x, q.y, q.z]


def check_stamps(topics):
    """Log time == header stamp everywhere; each topic's stamps non-decreasing."""
    for topic, msgs in topics.items():
        times = [t for t, _, _ in msgs]
        assert times == sorted(times), topic
        for t, _, m in msgs:
            header = m.transforms[0].header if topic == fm.TOPIC_TF else getattr(m, "header", None)
            headers = [mk.header for mk in m.markers] if topic == fm.TOPIC_OBSTACLES else [header]
            assert all(ns(h.stamp) == t for h in headers), topic


def check_markers(markers, world, goal_radius):
    """Every valid trunk is a cylinder and every valid box a cube, where the world has them."""
    w = jax.tree.map(np.asarray, world)
    by_ns = {}
    for m in markers:
        by_ns.setdefault(m.ns, []).append(m)
    trees = w.trees_Nx3[w.tree_valid_N]
    assert len(by_ns.get("trees", [])) == len(trees)
    for m, (x, y, r) in zip(by_ns.get("trees", []), trees, strict=True):
        assert m.type == fm.CYLINDER and m.action == 0 and m.header.frame_id == fm.WORLD_FRAME_ID
        np.testing.assert_allclose(xyz(m.pose.position), [x, y, w.tree_h / 2], rtol=1e-6)
        np.testing.assert_allclose(xyz(m.scale), [2 * r, 2 * r, w.tree_h], rtol=1e-6)
    boxes = np.flatnonzero(w.box_valid_M)
    assert len(by_ns.get("boxes", [])) == len(boxes)
    for m, i in zip(by_ns.get("boxes", []), boxes, strict=True):
        yaw = w.box_yaw_M[i]
        assert m.type == fm.CUBE
        np.testing.assert_allclose(xyz(m.pose.position), w.box_center_Mx3[i], rtol=1e-6)
        np.testing.assert_allclose(
            wxyz(m.pose.orientation), [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)], atol=1e-7
        )
        np.testing.assert_allclose(xyz(m.scale), 2 * w.box_half_Mx3[i], rtol=1e-6)
    (goal,) = by_ns["goal"]
    assert goal.type == fm.SPHERE and goal.scale.x == pytest.approx(2 * goal_radius)
    np.testing.assert_allclose(xyz(goal.pose.position), w.goal_x3, rtol=1e-6)


def check_flight(path, flight):
    """The decoded file holds the flight: types, stamps, path, poses, markers, plans, images."""
    topics, meta = read(path)
    for topic, msgs in topics.items():
        assert {s for _, s, _ in msgs} == {TYPES[topic]}, topic
    check_stamps(topics)
    n = len(flight.plans)
    stamps = [fm._stamp_ns(i, flight.dt) for i in range(n + 1)]
    ((t, _, path_msg),) = topics[fm.TOPIC_PATH]
    assert t == 0 and [ns(p.header.stamp) for p in path_msg.poses] == stamps
    np.testing.assert_allclose([xyz(p.pose.position) for p in path_msg.poses], flight.pos, rtol=1e-6)
    poses = [m for _, _, m in topics[fm.TOPIC_POSE]]
    assert [ns(m.header.stamp) for m in poses] == stamps
    np.testing.assert_allclose([wxyz(m.pose.orientation) for m in poses], flight.quat, rtol=1e-6)
    tfs = [m.transforms[0] for _, _, m in topics[fm.TOPIC_TF]]
    assert {(tf.header.frame_id, tf.child_frame_id) for tf in tfs} == {(fm.WORLD_FRAME_ID, fm.BODY_FRAME_ID)}
    np.testing.assert_allclose([xyz(tf.transform.translation) for tf in tfs], flight.pos, rtol=1e-6)
    ((_, _, obstacles),) = topics[fm.TOPIC_OBSTACLES]
    check_markers(obstacles.markers, flight.world, flight.goal_radius)
    plans = [m for _, _, m in topics[fm.TOPIC_PLAN]]
    assert [ns(m.header.stamp) for m in plans] == stamps[:-1]
    np.testing.assert_allclose(
        [[xyz(p.pose.position) for p in m.poses] for m in plans], flight.plans, rtol=1e-6
    )
    images = [m for _, _, m in topics[fm.TOPIC_DEPTH]]
    assert [(m.encoding, m.height, m.width) for m in images[:1]] == [("32FC1", *flight.depth.shape[1:])]
    got = np.stack([np.frombuffer(bytes(m.data), "<f4").reshape(m.height, m.width) for m in images])
    np.testing.assert_array_equal(got, flight.depth)
    assert meta[fm.METADATA_NAME] == {k: str(v) for k, v in flight.meta.items()}
    return topics


def tiny_world():
    """Two trunks and a padding slot, one yawed box and a padding slot."""
    f = np.float32
    return forest.World(
        trees_Nx3=np.array([[5, 1, 0.2], [9, -2, 0.3], [1e4, 1e4, 0]], f),
        tree_valid_N=np.array([True, True, False]),
        tree_h=f(8.0),
        box_center_Mx3=np.array([[7, 3, 1.25], [1e4, 1e4, 0]], f),
        box_half_Mx3=np.array([[0.5, 0.3, 1.25], [0, 0, 0]], f),
        box_yaw_M=np.array([0.4, 0.0], f),
        box_valid_M=np.array([True, False]),
        start_x3=np.array([0, 0, 1.5], f),
        goal_x3=np.array([20, 0, 1.5], f),
    )


def test_msgdef_lists_each_dependency_once_after_a_separator():
    text = fm.msgdef("visualization_msgs/MarkerArray")
    assert text.startswith("visualization_msgs/Marker[] markers\n")
    for dep in ("visualization_msgs/Marker", "std_msgs/Header", "builtin_interfaces/Time",
                "builtin_interfaces/Duration", "geometry_msgs/Pose", "std_msgs/ColorRGBA"):  # fmt: skip
        assert text.count(f"{'=' * 80}\nMSG: {dep}\n") == 1, dep
    assert "MSG: nav_msgs" not in text


def test_a_synthetic_flight_decodes_with_boxes_and_future_depth(tmp_path):
    rng = np.random.default_rng(0)
    n, k = 4, 5
    flight = fm.Flight(
        world=tiny_world(), dt=0.1,
        pos=rng.normal(size=(n + 1, 3)), quat=np.tile([0.9, 0.1, 0.0, 0.4], (n + 1, 1)) / 0.9899,
        plans=rng.normal(size=(n, k, 3)), depth=rng.uniform(0, 6, (n + 1, 6, 10)).astype(np.float32),
        future_depth=rng.uniform(0, 6, (n, 3, 6, 10)).astype(np.float32), goal_radius=1.5,
        meta={"planner": "fake", "steps": n},
    )  # fmt: skip
    path = str(tmp_path / "fake.mcap")
    fm.write(path, flight)
    assert os.listdir(tmp_path) == ["fake.mcap"]  # the temp file was renamed, none left behind
    topics = check_flight(path, flight)
    futures = [m for _, _, m in topics[fm.TOPIC_FUTURE]]
    assert len(futures) == n and (futures[0].height, futures[0].width) == (6, 30)
    strip = np.frombuffer(bytes(futures[2].data), "<f4").reshape(6, 30)
    np.testing.assert_array_equal(strip[:, 10:20], flight.future_depth[2, 1])  # frames left to right
    plan = topics[fm.TOPIC_PLAN][1][2]  # plan 1, poses at t_1 + j * horizon / (k - 1)
    assert [ns(p.header.stamp) for p in plan.poses] == [100_000_000 + j * 400_000_000 for j in range(k)]


def test_a_failed_write_leaves_no_file(tmp_path):
    bad = fm.Flight(
        world=tiny_world(), dt=0.1, pos=np.zeros((3, 3)), quat=np.zeros((2, 4)), plans=np.zeros((2, 5, 3))
    )
    with pytest.raises(ValueError):
        fm.write(str(tmp_path / "bad.mcap"), bad)  # path and quat rows disagree
    assert os.listdir(tmp_path) == []


def test_pick_takes_trial_zero_of_every_cell_first():
    assert fm.pick(3, [0, 0, 1, 1, 0, 0, 1, 1]) == [0, 1, 4]
    assert fm.pick(10, [0, 1]) == [0, 1]


@pytest.mark.slow  # two compiles of the environment step (the closed loop and the replay): ~30 s
def test_a_recorded_closed_loop_flight_round_trips(tmp_path):
    """The real path: a recorded yopo flight, replayed for attitude and depth, written and decoded."""
    cfg = envlib.EnvConfig(world=forest.WorldConfig(sparsity=10.0, route_length=8.0), max_time=0.6)
    speeds = jnp.array([4.0, 7.0])
    state = closed_loop.reset_episodes(jax.random.split(jax.random.key(5), 2), speeds, cfg)
    planner = yopo.planner()
    final, trace = closed_loop.jit_run(planner, 6, record=True)(planner.consts, state, jax.random.key(1))
    paths, dev = fm.write_batch(str(tmp_path), state, trace, final, speeds,
                                [(1, "yopo_b1", {"planner": "yopo"})])  # fmt: skip
    assert dev < 1e-4  # the replay flew the recorded plans to the recorded positions
    (flight,) = fm.flights(state, trace, [1], [{}])
    tr = jax.device_get(trace)
    n = fm.steps_flown(tr["done"][:, 1])
    np.testing.assert_array_equal(
        flight.pos, np.concatenate([np.asarray(state.world.start_x3[1:2]), tr["pos"][:n, 1]])
    )
    np.testing.assert_array_equal(flight.depth[0], np.asarray(state.obs.depth_HxW[1]))  # what the planner saw
    np.testing.assert_allclose(
        flight.plans[:, 0], flight.pos[:-1], atol=1e-4
    )  # each plan starts at the vehicle
    meta = read(paths[0])[1][fm.METADATA_NAME]
    assert meta["planner"] == "yopo" and meta["steps"] == str(n)
    assert meta["outcome"] in ("success", "collision", "timeout", "out_of_bounds")
    # write_batch wrote this flight, with outcome and time added to its metadata.
    topics = check_flight(paths[0], dataclasses.replace(flight, meta=meta))
    check_markers(topics[fm.TOPIC_OBSTACLES][0][2].markers, jax.tree.map(lambda a: a[1], state.world), 1.0)


def test_capsules_show_as_cylinders_along_their_segments():
    """A rich forest's capsules: the marker's z axis (scipy's rotation of its quaternion) lies along the
    segment, centred on it, as long as it; spheres (bushes, mounds) are spheres of their radius."""
    from scipy.spatial.transform import Rotation

    from envs import scenery

    wcfg = forest.WorldConfig(sparsity=15.0, **scenery.scene("rich"))
    w = jax.tree.map(np.asarray, forest.generate(jax.random.PRNGKey(4), wcfg))
    caps = [m for m in fm.obstacle_markers(w, 1.0) if m.ns == "capsules"]
    assert [m.id for m in caps] == np.flatnonzero(w.cap_valid_K).tolist()
    n_cyl = 0
    for m in caps:
        a, b, r = w.cap_a_Kx3[m.id], w.cap_b_Kx3[m.id], w.cap_r_K[m.id]
        if np.allclose(a, b):
            assert m.type == fm.SPHERE and m.scale == pytest.approx((2 * r,) * 3)
            continue
        qw, qx, qy, qz = m.quat_wxyz
        z_axis = Rotation.from_quat([qx, qy, qz, qw]).apply([0.0, 0.0, 1.0])
        seg = (b - a) / np.linalg.norm(b - a)
        np.testing.assert_allclose(z_axis, seg, atol=1e-5)
        np.testing.assert_allclose(m.pos, 0.5 * (a + b), rtol=1e-6)
        assert m.type == fm.CYLINDER and m.scale[2] == pytest.approx(np.linalg.norm(b - a), rel=1e-6)
        n_cyl += 1
    assert n_cyl > 50 and len(caps) > n_cyl
