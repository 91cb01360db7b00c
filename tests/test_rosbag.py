"""train.rosbag and fpjax.base.depth_preprocess: depth preprocessing, ROS 2 bag ingestion against an
analytic flight (state, labels, previous plans, future frames by timestamp) and bad bags. References are
numpy float64 / closed form."""

import os
import shutil
import struct
from math import comb

import numpy as np
import pytest
from mcap.writer import CompressionType, Writer

from fpjax.base import depth_preprocess as dp
from fpjax.base import ros2_msgs
from train import rosbag as rb

T = 1.6
BASE_NS = 1_700_000_000_000_000_000  # wall-clock stamps, as a real recording has
FPS, ODOM_HZ, DEPTH_T0, DURATION = 30, 200, 0.02, 4.2
GOAL_S, H = 2.0, 0.05


# --- preprocess_depth ----------------------------------------------------------------------------


@pytest.mark.parametrize("encoding", ["16UC1", "32FC1", "int32"])
def test_nearest_resize_is_centre_sampling_with_range_clipping(encoding):
    rng = np.random.default_rng(0)
    raw = rng.integers(0, 9000, size=(480, 848)).astype(np.uint16)  # mm, some beyond 6 m
    scale = 0.001
    if encoding == "32FC1":  # metres, with the non-finite and negative values a driver may emit
        raw, scale = raw.astype(np.float32) * 1e-3, 1.0
        raw[rng.random(raw.shape) < 0.05] = np.nan
        raw[rng.random(raw.shape) < 0.02] = np.inf
        raw[rng.random(raw.shape) < 0.02] = -1.0
    elif encoding == "int32":  # a dtype OpenCV's resize does not take
        raw = raw.astype(np.int32)
    cfg = dp.DepthConfig(fill_holes=False, min_range_m=0.3)
    got = dp.preprocess_depth(raw, scale, cfg)
    ys = np.floor((np.arange(96) + 0.5) * 480 / 96).astype(int)
    xs = np.floor((np.arange(160) + 0.5) * 848 / 160).astype(int)
    ref = raw[np.ix_(ys, xs)].astype(np.float64) * scale
    ref[~np.isfinite(ref) | (ref > 6.0) | (ref <= 0) | (ref < 0.3)] = 0.0
    assert got.shape == (96, 160) and got.dtype == np.float32
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=0)


def test_area_resize_averages_valid_pixels_only():
    rng = np.random.default_rng(1)
    raw = rng.uniform(0.5, 5.0, size=(480, 800)).astype(np.float32)  # 32FC1 metres, 5x5 footprints
    raw[rng.random(raw.shape) < 0.3] = np.nan
    raw[:50, :50] = 0.0  # footprints with no valid pixel
    cfg = dp.DepthConfig(resize="area", fill_holes=False, area_min_valid=0.5)
    got = dp.preprocess_depth(raw, 1.0, cfg)
    blocks = raw.astype(np.float64).reshape(96, 5, 160, 5).transpose(0, 2, 1, 3).reshape(96, 160, 25)
    valid = np.isfinite(blocks) & (blocks > 0)
    frac = valid.mean(-1)
    mean = np.where(valid, blocks, 0).sum(-1) / np.maximum(valid.sum(-1), 1)
    ref = np.where(frac >= 0.5, mean, 0.0)
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-6)


def test_hole_filling_takes_the_far_side_and_keeps_large_invalid_regions():
    d = np.full((96, 160), 4.0, np.float32)
    d[:, :80] = 2.0  # near obstacle on the left
    d[40:42, 79:82] = 0.0  # 6-pixel dropout straddling the edge (an occlusion shadow)
    d[:10, :] = 0.0  # sky: 1600 invalid pixels
    d[60, 20] = 0.0  # isolated dropout inside the obstacle
    out = dp.preprocess_depth(d, 1.0, dp.DepthConfig(max_hole_px=12))
    np.testing.assert_array_equal(out[:10], 0.0)
    assert out[60, 20] == 2.0
    np.testing.assert_array_equal(out[40:42, 79:82], 4.0)
    np.testing.assert_array_equal(out[10:40], d[10:40])


# --- a synthetic ROS 2 bag: RealSense-like depth and odometry along an analytic flight ------------

# Position p(t) = (3t, 0, 1.5) + AMP sin(OMEGA t) per axis; attitude ZYX yaw(t), pitch(t), roll(t).
AMP, OMEGA = np.array([0.5, 1.0, 0.3]), np.array([2.0, 1.5, 2.5])


def path_deriv(t, order):
    """order-th time derivative of the analytic position, float64, (..., 3)."""
    t = np.asarray(t, np.float64)[..., None]
    out = AMP * OMEGA**order * np.sin(OMEGA * t + order * np.pi / 2)
    if order == 0:
        out = out + np.array([3.0, 0.0, 0.0]) * t + np.array([0.0, 0.0, 1.5])
    elif order == 1:
        out = out + np.array([3.0, 0.0, 0.0])
    return out


def deriv_bound(order):
    """Bound on |d^order p / dt^order| (order >= 2): the norm of the per-axis amplitudes."""
    return float(np.linalg.norm(AMP * OMEGA**order))


def yaw_of(t):
    return 0.3 + 0.4 * np.sin(1.2 * t)


def quat_axis(angle, axis):
    q = np.zeros(np.shape(angle) + (4,))
    q[..., 0], q[..., 1 + axis] = np.cos(angle / 2), np.sin(angle / 2)
    return q


def qmul(a, b):
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def attitude(t):
    """(world attitude q, ego attitude q with yaw removed) for ZYX Euler yaw, pitch, roll."""
    q_rp = qmul(quat_axis(0.05 * np.cos(1.7 * t), 1), quat_axis(0.1 * np.sin(2 * t), 0))
    return qmul(quat_axis(yaw_of(t), 2), q_rp), q_rp


def rotmat(q):
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def to_ego(vec, t):
    """World vector(s) -> the ego frame at time t (rotation by -yaw about z), (..., 3)."""
    c, s = np.cos(yaw_of(t)), np.sin(yaw_of(t))
    x, y, z = np.moveaxis(vec, -1, 0)
    return np.stack([c * x + s * y, -s * x + c * y, z], -1)


class _Cdr:
    """Independent little-endian CDR writer for the test bag (not fpjax.base.ros2_msgs)."""

    def __init__(self):
        self.b = bytearray(b"\x00\x01\x00\x00")

    def put(self, fmt, *v, align):
        self.b += bytes(-(len(self.b) - 4) % align)
        self.b += struct.pack("<" + fmt, *v)

    def string(self, s):
        raw = s.encode() + b"\0"
        self.put("I", len(raw), align=4)
        self.b += raw

    def header(self, ns, frame):
        self.put("iI", *divmod(ns, 10**9), align=4)
        self.string(frame)


def depth_frame_mm(n, hw=(480, 848)):
    """Frame n: a wall at (1000 + n) mm, a 2.5 m box bottom-left, sky (7 m) on top, one dropout."""
    h, w = hw
    img = np.full(hw, 1000 + n, np.uint16)
    img[: h * 5 // 24] = 7000
    img[h * 19 // 24 :, : w // 4] = 2500
    img[h * 5 // 8 : h * 5 // 8 + 3, w * 25 // 53 : w * 25 // 53 + 6] = 0
    return img


def write_bag(
    path, *, encoding="16UC1", hw=(480, 848), duration=DURATION, depth_topic="/camera/depth",
    frame_mm=depth_frame_mm, mm_per_float=1000.0,
):  # fmt: skip
    """The analytic flight; depth frames `frame_mm(n, hw)` in mm, as 32FC1 divided by `mm_per_float`."""
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="ros2", library="test")
        img_s = w.register_schema(ros2_msgs.IMAGE, "ros2msg", ros2_msgs.IMAGE_MSGDEF.encode())
        odo_s = w.register_schema(ros2_msgs.ODOMETRY, "ros2msg", ros2_msgs.ODOMETRY_MSGDEF.encode())
        img_c = w.register_channel(depth_topic, "cdr", img_s)
        odo_c = w.register_channel("/vins/odometry", "cdr", odo_s)
        t_o = np.arange(0, duration + 1e-9, 1 / ODOM_HZ)
        q_w, _ = attitude(t_o)
        v_body = np.einsum("nji,nj->ni", rotmat(q_w), path_deriv(t_o, 1))
        for i, t in enumerate(t_o):
            ns = BASE_NS + round(t * 1e9)
            c = _Cdr()
            c.header(ns, "world")
            c.string("body")
            (x, y, z), (qw, qx, qy, qz) = path_deriv(t, 0), q_w[i]
            c.put("7d", x, y, z, qx, qy, qz, qw, align=8)
            c.put("36d", *np.zeros(36), align=8)
            c.put("6d", *v_body[i], 0, 0, 0, align=8)
            c.put("36d", *np.zeros(36), align=8)
            w.add_message(odo_c, ns, bytes(c.b), ns)
        itemsize = 4 if encoding == "32FC1" else 2
        for n in range(int((duration - DEPTH_T0) * FPS) + 1):
            ns = BASE_NS + round((DEPTH_T0 + n / FPS) * 1e9)
            raw = frame_mm(n, hw)
            data = (raw.astype("<f4") / mm_per_float).tobytes() if encoding == "32FC1" else raw.tobytes()
            c = _Cdr()
            c.header(ns, "camera_depth_optical_frame")
            c.put("II", hw[0], hw[1], align=4)
            c.string(encoding)
            c.put("B", 0, align=1)
            c.put("I", hw[1] * itemsize, align=4)
            c.put("I", len(data), align=4)
            c.b += data
            w.add_message(img_c, ns, bytes(c.b), ns)
        w.finish()


def bag_config(**kw):
    kw = {"depth_topic": "/camera/depth", "odom_topic": "/vins/odometry", "goal_ahead_s": GOAL_S, **kw}
    return rb.BagConfig(**kw)


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    d = tmp_path_factory.mktemp("bag")
    path = str(d / "flight.mcap")
    write_bag(path)
    frames, depth_idx, fields = rb.read_bag(path, bag_config(), 2, str(d / "frames.npy"))
    return path, {"depth": np.asarray(frames)[depth_idx], **fields}


def expected_frame(n):
    """Independent model of preprocess_depth on depth_frame_mm(n): centre sampling, sky -> 0,
    the dropout (a 1x2 hole at 160x96) filled from the wall around it."""
    ys = np.floor((np.arange(96) + 0.5) * 5).astype(int)
    xs = np.floor((np.arange(160) + 0.5) * 848 / 160).astype(int)
    out = np.full((96, 160), np.float32(1000 + n) * np.float32(1e-3), np.float32)
    out[np.ix_(ys >= 380, xs < 212)] = np.float32(2500) * np.float32(1e-3)
    out[ys < 100] = 0.0
    return out


def test_bag_samples_and_future_frames_by_timestamp(bag):
    _, s = bag
    # Samples every 0.1 s = every 3rd frame; first with odometry 2h before it (t >= 0.1 s), last
    # with odometry up to t + goal + h (t <= 4.2 - 2.05 s): frames 3, 6, ..., 63.
    n_S = np.rint(s["depth"][:, 0, 50, 100] * 1000).astype(int) - 1000
    np.testing.assert_array_equal(n_S, np.arange(3, 64, 3))
    for i, n in enumerate(n_S):
        for k in range(9):  # future k is 0.2 k s = 6 k frames later
            np.testing.assert_allclose(s["depth"][i, k], expected_frame(n + 6 * k), rtol=1e-6, atol=0)
    assert s["depth"].dtype == np.float32 and (s["level"] == 2).all()
    np.testing.assert_array_equal(s["prev_valid"], np.arange(len(n_S)) > 0)
    assert len(np.unique(s["episode_id"])) == 1 and len(np.unique(s["world_id"])) == 1


def tolerances():
    """Error bounds of the ingest's numerics on the analytic flight (module rb docstring):
    linear interpolation of v at the odometry step dt (dt^2/8 max|p'''|), central differences
    with step h (h^2/6 max|p''''| for a, h^2/3 max|p^(5)| for j) plus interpolation error
    amplified by 1/h resp. 1/h^2; 10% margin and float32 storage slack."""
    dt = 1.0 / ODOM_HZ
    tol_p = dt**2 / 8 * deriv_bound(2)
    tol_v = dt**2 / 8 * deriv_bound(3)
    tol_a = H**2 / 6 * deriv_bound(4) + tol_v / H
    tol_j = H**2 / 3 * deriv_bound(5) + tol_v / H**2
    return {k: 1.1 * v + 2e-6 for k, v in dict(p=tol_p, v=tol_v, a=tol_a, j=tol_j).items()}


def test_bag_state_goal_matches_the_analytic_flight(bag):
    _, s = bag
    tol = tolerances()
    t = DEPTH_T0 + np.arange(3, 64, 3) / FPS
    sg = s["state_goal"].astype(np.float64)
    _, q_ego = attitude(t)
    q_ego *= np.sign(q_ego[:, :1])
    want = {
        "v0": (to_ego(path_deriv(t, 1), t), tol["v"]),
        "a0": (to_ego(path_deriv(t, 2), t), tol["a"]),
        "j0": (to_ego(path_deriv(t, 3), t), tol["j"]),
        "pg": (to_ego(path_deriv(t + GOAL_S, 0) - path_deriv(t, 0), t), 2 * tol["p"]),
        "vg": (to_ego(path_deriv(t + GOAL_S, 1), t), tol["v"]),
        "ag": (to_ego(path_deriv(t + GOAL_S, 2), t), tol["a"]),
        "q": (q_ego, 1e-6),
    }
    slices = dict(v0=slice(3, 6), a0=slice(6, 9), j0=slice(9, 12), q=slice(12, 16))
    slices.update(pg=slice(16, 19), vg=slice(19, 22), ag=slice(22, 25))
    np.testing.assert_array_equal(sg[:, :3], 0.0)
    for name, (ref, bound) in want.items():
        err = np.linalg.norm(sg[:, slices[name]] - ref, axis=1).max()
        assert err <= bound, f"{name}: error {err:.3g} > bound {bound:.3g}"
    # a and j are far from trivially small, so the bounds are meaningful
    assert np.linalg.norm(want["a0"][0], axis=1).min() > 20 * tol["a"]
    speed = np.linalg.norm(path_deriv(t[:, None] + np.linspace(0, GOAL_S, 16), 1), axis=-1).mean(1)
    np.testing.assert_allclose(s["speed_cmd"], speed, atol=tol["v"])


def constrained_ls(v0, a0, path_Nx3, tau_N):
    """Reference fit (float64 lstsq, closed-form Bernstein basis) and its sensitivity matrices."""
    u = tau_N / T
    B = np.stack([comb(7, k) * u**k * (1 - u) ** (7 - k) for k in range(8)], 1)
    b1 = T / 7 * v0
    b2 = 2 * b1 + T * T / 42 * a0
    S = np.linalg.pinv(B[:, 3:])
    free = S @ (path_Nx3 - np.outer(B[:, 1], b1) - np.outer(B[:, 2], b2))
    return free, S, B


def test_bag_labels_fit_the_flown_path(bag):
    _, s = bag
    tol = tolerances()
    tau = np.linspace(T / 16, T, 16)
    for i, t in enumerate(DEPTH_T0 + np.arange(3, 64, 3) / FPS):
        v0, a0 = to_ego(path_deriv(t, 1), t), to_ego(path_deriv(t, 2), t)
        path = to_ego(path_deriv(t + tau, 0) - path_deriv(t, 0), t)
        ref, S, B = constrained_ls(v0, a0, path, tau)
        # The label is linear in (v0, a0, path): bound its deviation by the sensitivities.
        dv = np.abs(S @ (B[:, 1] + 2 * B[:, 2])) * T / 7 * tol["v"]
        da = np.abs(S @ B[:, 2]) * T * T / 42 * tol["a"]
        bound = dv + da + np.abs(S).sum(1) * tol["p"] + 1e-5  # float32 label storage
        err = np.abs(s["label_free"][i] - ref).max(1)
        assert np.all(err <= bound), (i, err, bound)
        # And the label's curve follows the analytic path to within the fit's own residual plus the
        # control-point error (Bernstein weights sum to one, so the curve moves by <= max point error).
        u = np.linspace(0, 1, 65)
        Bd = np.stack([comb(7, k) * u**k * (1 - u) ** (7 - k) for k in range(8)], 1)
        sg = s["state_goal"][i].astype(np.float64)
        b1 = T / 7 * sg[3:6]
        ctrl = np.concatenate([[np.zeros(3), b1, 2 * b1 + T * T / 42 * sg[6:9]], s["label_free"][i]])
        ref_ctrl = np.concatenate([[np.zeros(3), T / 7 * v0, 2 * T / 7 * v0 + T * T / 42 * a0], ref])
        truth = to_ego(path_deriv(t + u * T, 0) - path_deriv(t, 0), t)
        resid = np.abs(Bd @ ref_ctrl - truth).max()
        assert resid < 2e-3  # degree 7 captures 1.6 s of this flight to millimetres
        assert np.abs(Bd @ ctrl - truth).max() <= resid + np.abs(ctrl - ref_ctrl).max() + 1e-9


def test_bag_prev_ctrl_is_previous_label_in_current_ego_frame(bag):
    _, s = bag
    t = DEPTH_T0 + np.arange(3, 64, 3) / FPS
    np.testing.assert_array_equal(s["prev_ctrl"][0], 0.0)
    for i in range(1, len(t)):
        sg = s["state_goal"][i - 1].astype(np.float64)
        b1 = T / 7 * sg[3:6]
        ctrl = np.concatenate([[np.zeros(3), b1, 2 * b1 + T * T / 42 * sg[6:9]], s["label_free"][i - 1]])
        c, sn = np.cos(yaw_of(t[i - 1])), np.sin(yaw_of(t[i - 1]))
        world = ctrl @ np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]]).T + path_deriv(t[i - 1], 0)
        want = to_ego(world - path_deriv(t[i], 0), t[i])
        np.testing.assert_allclose(s["prev_ctrl"][i], want, atol=1e-4)


# --- bad input ------------------------------------------------------------------------------------


def small_bag(path, **kw):
    write_bag(path, duration=0.3, **kw)
    return path


def test_bad_bags_raise_errors_naming_file_and_topic(tmp_path, bag):
    good, _ = bag
    cut = str(tmp_path / "cut.mcap")
    shutil.copy(good, cut)
    with open(cut, "r+b") as f:
        f.truncate(os.path.getsize(good) * 2 // 3)
    out = str(tmp_path / "f.npy")
    with pytest.raises(rb.DataError, match="cut.mcap"):
        rb.read_bag(cut, bag_config(), 2, out)
    flip = str(tmp_path / "flip.mcap")  # intact index, one corrupted chunk in the middle
    shutil.copy(good, flip)
    with open(flip, "r+b") as f:
        f.seek(os.path.getsize(good) // 2)
        f.write(bytes(64))
    chunks = r"flip.mcap: topic /camera/depth or /vins/odometry \(reading chunks\)"
    with pytest.raises(rb.DataError, match=chunks):
        rb.read_bag(flip, bag_config(), 2, out)
    with pytest.raises(rb.DataError, match="flight.mcap: topic /nope: .*topic missing"):
        rb.read_bag(good, bag_config(odom_topic="/nope"), 2, out)
    enc = small_bag(str(tmp_path / "enc.mcap"), encoding="rgb8", hw=(48, 80))
    with pytest.raises(rb.DataError, match="enc.mcap: topic /camera/depth: .*encoding 'rgb8'"):
        rb.read_bag(enc, bag_config(expected_hw=None), 2, out)
    size = small_bag(str(tmp_path / "size.mcap"), hw=(48, 80))
    with pytest.raises(rb.DataError, match="size.mcap: topic /camera/depth: .*image 48x80"):
        rb.read_bag(size, bag_config(), 2, out)
    assert sorted(os.listdir(tmp_path)) == ["cut.mcap", "enc.mcap", "flip.mcap", "size.mcap"]  # no temp


def test_missing_topic_lists_the_bags_topics_with_types(tmp_path):
    path = small_bag(str(tmp_path / "topics.mcap"), hw=(48, 80))
    listing = r"/camera/depth \(sensor_msgs/msg/Image, 9 msgs\), /vins/odometry \(nav_msgs/msg/Odometry, 61"
    with pytest.raises(
        rb.DataError, match=r"topics.mcap: topic /nope: .*topic missing; the bag has " + listing
    ):
        rb.read_bag(path, bag_config(depth_topic="/nope", expected_hw=None), 2, str(tmp_path / "f.npy"))


def test_wrong_image_size_names_the_cli_field(tmp_path):
    path = small_bag(str(tmp_path / "size.mcap"), hw=(48, 80))
    with pytest.raises(rb.DataError, match=r"image 48x80, want 480x848 \(HxW\) \(set --data.image_hw=H,W"):
        rb.read_bag(path, bag_config(), 2, str(tmp_path / "f.npy"))


@pytest.mark.parametrize(
    "encoding, mm_per_float, scale, nums, hint",
    [  # the frames are a wall at ~1 m (1000 + n mm) with a box and sky: the median is ~1000 units
        ("32FC1", 1.0, None, r"0.000, median valid depth 10\d\d m at 1 m", "looks like millimetres"),
        ("16UC1", 1000.0, 1.0, r"0.000, median valid depth 10\d\d m at 1 m", "looks like millimetres"),
        # 1 mm is within range, so nearly every pixel is "valid": only the median tells
        ("16UC1", 1000.0, 1e-6, r"0.995, median valid depth 0.0010\d\d m at 1e-06 m", "looks off by 1e3"),
    ],
)
def test_depth_in_the_wrong_unit_is_refused_with_numbers_and_the_fix(
    tmp_path, encoding, mm_per_float, scale, nums, hint
):
    path = small_bag(str(tmp_path / "unit.mcap"), encoding=encoding, hw=(48, 80), mm_per_float=mm_per_float)
    want = rf"unit.mcap: topic /camera/depth: .*valid fraction {nums} .*{hint}: set --data.depth_scale=0.001$"
    with pytest.raises(rb.DataError, match=want):
        rb.read_bag(path, bag_config(expected_hw=None, depth_scale_m=scale), 2, str(tmp_path / "f.npy"))
    assert os.listdir(tmp_path) == ["unit.mcap"]  # nothing half written left behind


def test_mostly_invalid_depth_is_refused_unless_the_threshold_allows_it(tmp_path):
    def sky(n, hw):  # 7 m everywhere (beyond the 6 m range) but a 4% patch at 2 m
        img = np.full(hw, 7000, np.uint16)
        img[: hw[0] // 5, : hw[1] // 5] = 2000
        return img

    path = small_bag(str(tmp_path / "sky.mcap"), hw=(50, 80), frame_mm=sky)
    out = str(tmp_path / "f.npy")
    want = (
        r"sky.mcap: topic /camera/depth: .*valid fraction 0.040, median valid depth 7 m .*min_valid_frac 0.1"
    )
    with pytest.raises(rb.DataError, match=want):
        rb.read_bag(path, bag_config(expected_hw=None), 2, out)
    # Allowed, it passes the depth check and fails only for being too short to sample.
    with pytest.raises(rb.DataError, match="no sample has 8 future frames"):
        rb.read_bag(path, bag_config(expected_hw=None, min_valid_frac=0.03), 2, out)


def test_millimetre_floats_with_depth_scale_read_like_the_integer_bag(tmp_path):
    frames = {}
    for name, enc, mm_per_float, scale in [
        ("u16", "16UC1", 1000.0, None),
        ("metres", "32FC1", 1000.0, None),
        ("mm", "32FC1", 1.0, 0.001),
    ]:
        path = str(tmp_path / f"{name}.mcap")
        write_bag(path, encoding=enc, hw=(96, 160), mm_per_float=mm_per_float)
        cfg = bag_config(expected_hw=(96, 160), depth_scale_m=scale)
        f, idx, _ = rb.read_bag(path, cfg, 2, str(tmp_path / f"{name}.npy"))
        frames[name] = np.asarray(f)[idx]
    assert frames["u16"].shape[0] > 0 and (frames["u16"] > 0).mean() > 0.7
    np.testing.assert_allclose(frames["metres"], frames["u16"], rtol=1e-6, atol=0)
    np.testing.assert_array_equal(frames["mm"], frames["u16"])
