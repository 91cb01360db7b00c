"""fpjax.base.mcap_shards: exact round trip, valid ROS 2 MCAP, atomic shards and resume."""

import json
import os
import shutil

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from fpjax.base import mcap_shards as ms

META = {"config": {"sparsity": 15, "speeds": [3.0, 8.0]}, "seed": 7, "level": 0}
T = 1.6


def episode_batch(rng, n, world=3, episode=11):
    """n consecutive samples of one episode at 0.1 s: sample k sees frames k, k+2, ..., k+16, so
    neighbours share future frames exactly as the generator's output will."""
    frames = rng.uniform(0.3, 6.0, size=(n + 16, 96, 160)).astype(np.float32)
    frames[rng.random(frames.shape) < 0.1] = 0.0  # invalid pixels
    idx = np.arange(n)[:, None] + 2 * np.arange(9)
    q = rng.normal(size=(n, 4))
    q[:, 3] = 0.0  # ego attitude has no yaw component; roll/pitch only
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    sg = rng.normal(size=(n, 25)).astype(np.float32)
    sg[:, 0:3] = 0.0
    sg[:, 12:16] = q
    return {
        "depth": frames[idx],
        "state_goal": sg,
        "speed_cmd": rng.uniform(3, 8, n).astype(np.float32),
        "prev_ctrl": rng.normal(size=(n, 8, 3)).astype(np.float32),
        "prev_valid": rng.random(n) < 0.8,
        "label_free": rng.normal(size=(n, 5, 3)).astype(np.float32),
        "episode_id": np.full(n, episode, np.int64),
        "world_id": np.full(n, world, np.int64),
        "level": np.zeros(n, np.int8),
    }


def concat(batches):
    return {k: np.concatenate([b[k] for b in batches]) for k in batches[0]}


def assert_rows_identical(got, want):
    assert set(got) == set(ms.SAMPLE_SPEC)
    for key, (shape, dtype) in ms.SAMPLE_SPEC.items():
        assert got[key].dtype == dtype and got[key].shape[1:] == shape, key
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)


def test_write_then_read_identical_across_shard_boundaries(tmp_path):
    rng = np.random.default_rng(0)
    batches = [episode_batch(rng, 4, episode=e) for e in range(3)]
    with ms.ShardWriter(str(tmp_path), shard_size=5, metadata=META, process_index=2) as w:
        for b in batches:
            w.add(b)
    paths = ms.list_complete_shards(str(tmp_path))
    assert [os.path.basename(p) for p in paths] == [ms.shard_name(2, i) for i in range(3)]
    assert paths == w.written
    assert_rows_identical(concat([ms.read_shard(p) for p in paths]), concat(batches))
    # Shared future frames are stored once: shard 0 holds samples 0-3 of episode 0 (frames 0..19)
    # and sample 0 of episode 1 (9 frames) -> 20 + 9 instead of 45.
    meta = ms.read_shard_metadata(paths[0])
    assert (meta["num_samples"], meta["num_frames"]) == ("5", "29")
    assert json.loads(meta["config"]) == META["config"]
    assert (meta["seed"], meta["level"], meta["process_index"], meta["shard_index"]) == ("7", "0", "2", "0")


def test_frame_keys_replace_hashing_and_fixed_indices_write_side_by_side(tmp_path):
    rng = np.random.default_rng(1)
    b = episode_batch(rng, 4)
    keys = np.arange(4)[:, None] + 2 * np.arange(9)  # frame k of sample i is render i + 2k (episode_batch)
    # Two writers of one process at once, each its own fixed shard index; neither removes the other's
    # temp file, and both shards are complete and identical to the hashed write.
    w1 = ms.ShardWriter(str(tmp_path / "k"), 100, META, shard_index=1)
    w0 = ms.ShardWriter(str(tmp_path / "k"), 100, META, shard_index=0)
    w1.add(b, frame_keys=keys)
    w0.add(b)
    paths = [w0.close()[0], w1.close()[0]]
    assert [os.path.basename(p) for p in paths] == [ms.shard_name(0, 0), ms.shard_name(0, 1)]
    for p in paths:
        assert_rows_identical(ms.read_shard(p), b)
        assert ms.read_shard_metadata(p)["num_frames"] == str(4 + 16)  # shared frames stored once
    with pytest.raises(ValueError, match="frame_keys"):
        ms.ShardWriter(str(tmp_path / "bad"), 100, META).add(b, frame_keys=keys[:, :8])


def _decode_all(path):
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        out = {}
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            out.setdefault(channel.topic, {})[message.sequence] = (schema.name, decoded)
        return reader.get_header(), summary, out


def test_files_are_ros2_mcap_decodable_by_mcap_ros2(tmp_path):
    rng = np.random.default_rng(1)
    batch = episode_batch(rng, 3)
    with ms.ShardWriter(str(tmp_path), shard_size=10, metadata=META) as w:
        w.add(batch, stamp_ns=np.array([1_000_000_000, 1_100_000_000, 1_200_000_000]))
    header, summary, topics = _decode_all(w.written[0])
    assert header.profile == "ros2"
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    assert set(topics) == {ms.TOPIC_DEPTH, ms.TOPIC_SAMPLE, ms.TOPIC_ODOM, ms.TOPIC_PLAN}
    sg = batch["state_goal"].astype(np.float64)
    for i in range(3):
        name, s = topics[ms.TOPIC_SAMPLE][i]
        assert name == "flowpilot_msgs/msg/TrainingSample"
        assert (s.header.stamp.sec, s.header.stamp.nanosec) == (1, int(round((0.1 * i) * 1e9)))
        for j, seq in enumerate(s.depth_seq):
            img_name, img = topics[ms.TOPIC_DEPTH][seq]
            assert img_name == "sensor_msgs/msg/Image" and img.encoding == "32FC1"
            assert (img.height, img.width, img.step, img.is_bigendian) == (96, 160, 640, 0)
            got = np.frombuffer(img.data, "<f4").reshape(96, 160)
            np.testing.assert_array_equal(got, batch["depth"][i, j])
        _, odom = topics[ms.TOPIC_ODOM][i]
        o = odom.pose.pose.orientation
        np.testing.assert_allclose([o.w, o.x, o.y, o.z], sg[i, 12:16], rtol=0, atol=0)
        # Body-frame twist: R(q)^T v0 with R written out independently (float64).
        w_, x, y, z = sg[i, 12:16]
        R = np.array(
            [
                [w_**2 + x**2 - y**2 - z**2, 2 * (x * y - w_ * z), 2 * (x * z + w_ * y)],
                [2 * (x * y + w_ * z), w_**2 - x**2 + y**2 - z**2, 2 * (y * z - w_ * x)],
                [2 * (x * z - w_ * y), 2 * (y * z + w_ * x), w_**2 - x**2 - y**2 + z**2],
            ]
        )
        tw = odom.twist.twist.linear
        np.testing.assert_allclose([tw.x, tw.y, tw.z], R.T @ sg[i, 3:6], atol=1e-6)
        # Plan: paper eq. (4) for b0..b2, then the label's five free points.
        _, plan = topics[ms.TOPIC_PLAN][i]
        p0, v0, a0 = sg[i, 0:3], sg[i, 3:6], sg[i, 6:9]
        b1 = p0 + T / 7 * v0
        want = np.concatenate([[p0, b1, 2 * b1 - p0 + T * T / 42 * a0], batch["label_free"][i]])
        got = np.array([[p.x, p.y, p.z] for p in plan.control_points])
        np.testing.assert_allclose(got, want, atol=1e-5)
        assert plan.duration == pytest.approx(T) and plan.num_fixed == 3


def test_interrupted_write_leaves_no_visible_shard_and_resume(tmp_path):
    rng = np.random.default_rng(2)
    d = str(tmp_path)
    with pytest.raises(RuntimeError), ms.ShardWriter(d, 4, META) as w:
        w.add(episode_batch(rng, 6))  # one complete shard, two samples pending
        raise RuntimeError("generator crashed")
    assert [os.path.basename(p) for p in ms.list_complete_shards(d)] == [ms.shard_name(0, 0)]
    assert sorted(os.listdir(d)) == [ms.shard_name(0, 0)]
    assert ms.last_complete_shard(d) == (0, os.path.join(d, ms.shard_name(0, 0)))
    assert ms.last_complete_shard(d, process_index=1) is None
    # A hard kill (no __exit__) leaves only the hidden temp file, never a visible shard.
    w = ms.ShardWriter(d, 4, META)
    assert w.next_shard_index == 1
    w.add(episode_batch(rng, 2))
    assert len(ms.list_complete_shards(d)) == 1 and len(os.listdir(d)) == 2
    w._shard.file.flush()
    del w
    w = ms.ShardWriter(d, 4, META)  # resumes and removes the stale temp file
    assert w.next_shard_index == 1 and sorted(os.listdir(d)) == [ms.shard_name(0, 0)]
    w.add(episode_batch(rng, 4))
    assert [os.path.basename(p) for p in w.close()] == [ms.shard_name(0, 1)]


def test_truncated_shard_is_not_listed_and_read_names_the_file(tmp_path):
    rng = np.random.default_rng(3)
    with ms.ShardWriter(str(tmp_path / "a"), 8, META) as w:
        w.add(episode_batch(rng, 3))
    good = w.written[0]
    bad_dir = tmp_path / "b"
    bad_dir.mkdir()
    bad = str(bad_dir / os.path.basename(good))
    shutil.copy(good, bad)
    with open(bad, "r+b") as f:
        f.truncate(os.path.getsize(good) // 2)
    assert ms.list_complete_shards(str(bad_dir)) == []
    with pytest.raises(ms.ShardError, match=os.path.basename(bad)):
        ms.read_shard(bad)


def test_bad_batches_are_rejected(tmp_path):
    rng = np.random.default_rng(4)
    w = ms.ShardWriter(str(tmp_path), 8, META)
    batch = episode_batch(rng, 2)
    with pytest.raises(KeyError):
        w.add({k: v for k, v in batch.items() if k != "level"})
    with pytest.raises(TypeError, match="state_goal"):
        w.add({**batch, "state_goal": batch["state_goal"].astype(np.float64)})
    with pytest.raises(ValueError, match="prev_ctrl"):
        w.add({**batch, "prev_ctrl": batch["prev_ctrl"][:, :5]})
    with pytest.raises(ValueError, match="level"):
        w.add({**batch, "level": np.ones(2, np.int8)})
    with pytest.raises(TypeError, match="stamp_ns"):
        w.add(batch, stamp_ns=np.array([0.1, 0.2]))  # float seconds
    with pytest.raises(ValueError, match="stamp_ns"):
        w.add(batch, stamp_ns=np.array([-1, 0]))
    # Lossless casts are fine (JAX without x64 hands out int32 ids).
    w.add({**batch, "episode_id": batch["episode_id"].astype(np.int32)})
    assert ms.read_shard(w.close()[0])["episode_id"].dtype == np.int64


# --- simulation time -----------------------------------------------------------------------------

STEP_NS = 100_000_000


def read_times(path):
    """Independent read (mcap + mcap_ros2, file order): per topic, [(log_time, stamp_ns, seq, msg)];
    asserts log time == publish time == header stamp for every message."""
    out = {}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            stamp = decoded.header.stamp.sec * 1_000_000_000 + decoded.header.stamp.nanosec
            assert message.log_time == message.publish_time == stamp, channel.topic
            out.setdefault(channel.topic, []).append((message.log_time, stamp, message.sequence, decoded))
    return out


def check_sim_time(path, frame_dt_ns):
    """log time == stamp, monotonic per topic in file order, and frame k of every sample stamped at
    the sample's stamp + k * frame_dt_ns. -> sample stamps in sequence (read_shard) order."""
    topics = read_times(path)
    for topic, msgs in topics.items():
        t = np.array([m[0] for m in msgs])
        assert np.all(np.diff(t) >= 0), f"{topic} log times go back in file order"
    frame_ns = {seq: t for t, _, seq, _ in topics[ms.TOPIC_DEPTH]}
    assert len(frame_ns) == len(topics[ms.TOPIC_DEPTH])  # frame numbers are unique
    samples = sorted((seq, t, m) for t, _, seq, m in topics[ms.TOPIC_SAMPLE])
    for seq, t, m in samples:
        got = [frame_ns[s] for s in m.depth_seq]
        assert got == [t + k * frame_dt_ns for k in range(9)], f"sample {seq}"
    for topic in (ms.TOPIC_ODOM, ms.TOPIC_PLAN):  # same times as the sample of the same sequence
        assert sorted((q, t) for t, _, q, _ in topics[topic]) == [(q, t) for q, t, _ in samples]
    assert [q for q, _, _ in samples] == list(range(len(samples)))
    return np.array([t for _, t, _ in samples])


def lockstep_fleet(rng, steps=40, worlds=3):
    """Frames (steps, worlds) and episode numbers of a fleet flying in lockstep, as envs.generate sees
    it: world 1 resets at step 12, and world 2 sees nothing (an all-invalid frame) at steps 5 and 9."""
    frames = rng.uniform(0.3, 6.0, size=(steps, worlds, 96, 160)).astype(np.float32)
    frames[[5, 9], 2] = 0.0
    episode = np.zeros((steps, worlds), np.int64)
    episode[12:, 1] = 1
    return frames, episode


def fleet_samples(frames, episode, lo, hi):
    """Samples at steps [lo, hi) whose 16-step window lies in one episode, in envs.generate's order
    (by step, then world), with their stamps and (step, world) pairs."""
    rows = np.arange(lo, hi)
    i, b = np.nonzero(episode[rows + 16] == episode[rows])
    i = rows[i]
    n = len(i)
    batch = episode_batch(np.random.default_rng(int(lo)), n)
    batch["depth"] = frames[i[:, None] + 2 * np.arange(9), b[:, None]]
    batch["episode_id"] = episode[i, b] * 10 + b
    batch["world_id"] = batch["episode_id"]
    return batch, i * STEP_NS, np.stack([i, b], -1)


def test_non_finite_values_are_refused_by_the_writer(tmp_path):
    rng = np.random.default_rng(5)
    w = ms.ShardWriter(str(tmp_path), 8, META)
    batch = episode_batch(rng, 4)
    cases = [("depth", (2, 3, 10, 20), np.nan), ("depth", (1, 0, 0, 0), -0.5),
             ("state_goal", (3, 7), np.inf), ("label_free", (0, 4, 2), np.nan)]  # fmt: skip
    for key, where, value in cases:
        bad = {k: v.copy() for k, v in batch.items()}
        bad[key][where] = value
        if key == "depth":
            want = rf"'depth': sample {where[0]} frame {where[1]} holds 1 non-finite or negative pixels"
        else:
            want = rf"'{key}': 1 row\(s\) with non-finite values, the first row {where[0]} \(value {value}\)"
        with pytest.raises(ValueError, match=want):
            w.add(bad)
    w.add(batch)  # nothing of the refused batches was taken
    assert w.close() and len(ms.read_shard(ms.list_complete_shards(str(tmp_path))[0])["depth"]) == 4


def test_a_shard_holding_non_finite_values_is_refused_by_the_reader(tmp_path, monkeypatch):
    rng = np.random.default_rng(6)
    batch = episode_batch(rng, 3)
    batch["depth"][1, 4, 50, 60] = np.nan  # future frame 4 of sample 1 is frame 1 + 8 = 9
    batch["prev_ctrl"][2, 1, 0] = np.inf
    monkeypatch.setattr(ms, "value_problem", lambda *a, **k: None)  # a writer without the checks
    monkeypatch.setattr(ms, "_check_frames", lambda *a, **k: None)
    with ms.ShardWriter(str(tmp_path), 8, META) as w:
        w.add(batch)
    monkeypatch.undo()
    (path,) = ms.list_complete_shards(str(tmp_path))
    with pytest.raises(
        ms.ShardError, match=rf"{os.path.basename(path)}: topic /flowpilot/depth: 'depth'.*frame"
    ):
        ms.read_shard_frames(path)
    batch["depth"][1, 4, 50, 60] = 1.0
    with ms.ShardWriter(str(tmp_path / "b"), 8, META) as w:
        monkeypatch.setattr(ms, "value_problem", lambda *a, **k: None)
        monkeypatch.setattr(ms, "_check_frames", lambda *a, **k: None)
        w.add(batch)
    monkeypatch.undo()
    (path,) = ms.list_complete_shards(str(tmp_path / "b"))
    with pytest.raises(
        ms.ShardError, match=r"topic /flowpilot/sample: 'prev_ctrl': 1 sample\(s\) .* sample 2 \(value inf\)"
    ):
        ms.read_shard_frames(path)


def test_stamps_are_simulation_time_and_monotonic_per_topic(tmp_path):
    """Two add() calls like two of envs.generate's chunks: the second brings world 1's new episode,
    whose first frames (from 1.2 s) are older than frames the first call already needed (to 1.9 s)."""
    frames, episode = lockstep_fleet(np.random.default_rng(5))
    calls = [fleet_samples(frames, episode, 0, 4), fleet_samples(frames, episode, 4, 24)]
    assert len(calls[0][0]["level"]) == 8 and len(calls[1][0]["level"]) == 52
    with ms.ShardWriter(str(tmp_path), shard_size=40, metadata=META) as w:  # shard 1 starts mid-call
        for batch, stamp_ns, _ in calls:
            w.add(batch, stamp_ns=stamp_ns)
    assert len(w.written) == 2
    want = concat([c[0] for c in calls])
    want_ns = np.concatenate([c[1] for c in calls])
    steps_worlds = np.concatenate([c[2] for c in calls])
    got_ns = np.concatenate([check_sim_time(p, ms.FRAME_DT_NS) for p in w.written])
    np.testing.assert_array_equal(got_ns, want_ns)
    assert_rows_identical(concat([ms.read_shard(p) for p in w.written]), want)
    # Each frame message holds the image rendered at its stamp: the all-invalid frames of world 2 at
    # 0.5 s and 0.9 s are two messages, each at its own time.
    topics = read_times(w.written[0])
    depth = {seq: (t, img) for t, _, seq, img in topics[ms.TOPIC_DEPTH]}
    for _, _, n, m in topics[ms.TOPIC_SAMPLE]:
        step, world = steps_worlds[n]
        for k, seq in enumerate(m.depth_seq):
            frame_t, img = depth[seq]
            assert frame_t == (step + 2 * k) * STEP_NS
            got = np.frombuffer(img.data, "<f4").reshape(96, 160)
            np.testing.assert_array_equal(got, frames[step + 2 * k, world])
    zero_frames = [t for t, _, _, img in topics[ms.TOPIC_DEPTH] if not any(img.data)]
    assert zero_frames == [5 * STEP_NS, 9 * STEP_NS]


def test_default_stamps_are_one_step_per_sample(tmp_path):
    rng = np.random.default_rng(6)
    with ms.ShardWriter(str(tmp_path), shard_size=10, metadata=META) as w:
        w.add(episode_batch(rng, 3))
        w.add(episode_batch(rng, 2, episode=12))
    np.testing.assert_array_equal(check_sim_time(w.written[0], ms.FRAME_DT_NS), np.arange(5) * STEP_NS)


def test_writer_processes_write_what_the_writer_writes_and_name_a_failure(tmp_path):
    from fpjax.base.shard_procs import WriterProcessError, WriterProcesses

    rng = np.random.default_rng(8)
    batch = episode_batch(rng, 6)
    fields = {k: v for k, v in batch.items() if k != "depth"}
    frames, index = batch["depth"].reshape(-1, 96, 160), np.arange(54).reshape(6, 9)
    with ms.ShardWriter(str(tmp_path / "ref"), 1 << 40, META, shard_index=0) as w:
        w.add(batch)
    with WriterProcesses(2) as wp:
        for p in range(2):
            wp.open(p, out_dir=str(tmp_path / "procs"), shard_size=1 << 40, metadata=META, shard_index=p)
        buf = wp.frames_buffer(len(frames))
        buf[...] = frames
        wp.add(0, fields, buf, index)  # a RAM-disk buffer goes over as it is
        wp.add(1, fields, frames, index)  # a plain array is copied into one first
        for p in range(2):
            wp.close(p)
        written = wp.join()
        assert os.listdir(wp._dir) == []  # each process deleted the buffers it wrote
    assert not os.path.isdir(wp._dir)
    ref = ms.read_shard(ms.list_complete_shards(str(tmp_path / "ref"))[0])
    assert [os.path.basename(p) for p in written] == ["shard-p00000-000000.mcap", "shard-p00000-000001.mcap"]
    for path in written:
        assert_rows_identical(ms.read_shard(path), ref)
    bad = frames.copy()
    bad[7, 3, 4] = np.nan  # sample 0's frame 7
    with pytest.raises(WriterProcessError, match=r"process 0: shard-p00000-000005.mcap: .*non-finite"):
        with WriterProcesses(1) as wp:
            wp.open(0, out_dir=str(tmp_path / "bad"), shard_size=1 << 40, metadata=META, shard_index=5)
            wp.add(0, fields, bad, index)
            wp.close(0)
    assert ms.list_complete_shards(str(tmp_path / "bad")) == [] and not os.path.isdir(wp._dir)


def test_writer_processes_fall_back_to_disk_when_the_ram_disk_is_short(tmp_path, monkeypatch):
    from fpjax.base import shard_procs

    rng = np.random.default_rng(9)
    batch = episode_batch(rng, 2)
    fields = {k: v for k, v in batch.items() if k != "depth"}
    small = os.statvfs_result((4096, 4096, 1000, 10, 10, 1000, 10, 10, 0, 255))  # 40 kB free
    with shard_procs.WriterProcesses(1) as wp:
        monkeypatch.setattr(shard_procs.os, "statvfs", lambda path: small)
        buf = wp.frames_buffer(18)
        assert os.path.dirname(buf.filename) == wp._disk_dir != wp._dir
        buf[...] = batch["depth"].reshape(-1, 96, 160)
        wp.open(0, out_dir=str(tmp_path), shard_size=1 << 40, metadata=META, shard_index=0)
        wp.add(0, fields, buf, np.arange(18).reshape(2, 9))
        wp.close(0)
        (path,) = wp.join()
    assert_rows_identical(ms.read_shard(path), batch)
    assert not os.path.isdir(wp._disk_dir) and not os.path.isdir(wp._dir)


def test_writer_processes_remove_buffers_of_dead_runs_only(tmp_path):
    import subprocess
    import tempfile

    from fpjax.base import shard_procs

    dead = subprocess.Popen(["true"])
    dead.wait()  # its pid is gone now
    where = "/dev/shm" if os.access("/dev/shm", os.W_OK) else tempfile.gettempdir()
    orphan = tempfile.mkdtemp(prefix=shard_procs.buffer_prefix(dead.pid), dir=where)
    alive = tempfile.mkdtemp(prefix=shard_procs.buffer_prefix(os.getpid()), dir=where)
    try:
        with shard_procs.WriterProcesses(1):
            pass
        assert not os.path.exists(orphan) and os.path.isdir(alive)
    finally:
        shutil.rmtree(alive, ignore_errors=True)
        shutil.rmtree(orphan, ignore_errors=True)
