"""envs.generate: generate-then-read identity, sample windows, resume; the expert flies closed loop."""

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import closed_loop, forest, generate
from envs import env as envlib
from fpjax.base import mcap_shards
from fpjax.mesh import data_mesh
from tests.test_mcap_shards import META, check_sim_time, episode_batch

CFG = dataclasses.replace(
    generate.GenerateConfig(), worlds=2, segments=2, segment_steps=26, chunk_steps=13, sample_every=2
)


def test_select_samples_keeps_only_whole_windows():
    cfg = CFG
    ep = np.zeros((30, 2), np.int32)
    ep[20:, 1] = 1  # world 1 resets at step 20
    pairs = generate.select_samples(ep, 0, cfg)
    rows_w0 = pairs[pairs[:, 1] == 0, 0]
    rows_w1 = pairs[pairs[:, 1] == 1, 0]
    np.testing.assert_array_equal(rows_w0, np.arange(0, 30 - 16, 2))
    np.testing.assert_array_equal(rows_w1, np.arange(0, 4, 2))  # i + 16 < 20
    # Offsets keep the global stride: first_step = 1 selects odd rows.
    assert np.all((generate.select_samples(ep, 1, cfg)[:, 0] + 1) % 2 == 0)


def test_generate_then_read_identical_and_resume(tmp_path):
    out = str(tmp_path / "sim")
    cfg = dataclasses.replace(CFG, out_dir=out)
    captured = []
    mesh = data_mesh()
    fns = {}

    def chunk_fn(n):
        return fns.setdefault(n, generate.make_chunk_fn(cfg.expert, n))

    def fly(seg):  # -> [(rows, stamp_ns)] per batch
        calls = []
        rows = generate.RowsSink(cfg, lambda *a: calls.append(a))
        generate.run_segment(cfg, seg, chunk_fn, mesh, rows, lambda c: None)
        return calls

    stamps = []
    for seg in range(2):
        calls = fly(seg)
        captured.append({k: np.concatenate([r[k] for r, *_ in calls]) for k in calls[0][0]})
        stamps.append(np.concatenate([t for _, t, _, _ in calls]))
        keys = np.concatenate([k for _, _, k, _ in calls])
        assert all(true is None for *_, true in calls)  # level 0: no true depth beside the image
        # Frame keys name renders: equal keys hold the same image (the writer trusts them, unhashed).
        depth = captured[-1]["depth"]
        flat_k, flat_d = keys.ravel(), depth.reshape(-1, *depth.shape[2:])
        _, first_of = np.unique(flat_k, return_index=True)
        rep = first_of[np.searchsorted(np.unique(flat_k), flat_k)]
        np.testing.assert_array_equal(flat_d, flat_d[rep])
        assert len(first_of) < len(flat_k)  # consecutive samples share frames
    summary = generate.main(cfg)
    assert summary["samples"] == sum(len(c["level"]) for c in captured)
    shards = mcap_shards.list_complete_shards(out, 0)
    assert len(shards) == 2
    for path, ref in zip(shards, captured, strict=True):
        got = mcap_shards.read_shard(path)
        assert set(got) == set(ref)
        for k in ref:
            np.testing.assert_array_equal(got[k], ref[k], err_msg=k)
    # Simulation time, read back independently: every sample at its replan step, frames 0.2 s apart.
    assert cfg.step_ns == 100_000_000 and cfg.frame_dt_ns == 200_000_000
    for path, ref, want_ns in zip(shards, captured, stamps, strict=True):
        got_ns = check_sim_time(path, cfg.frame_dt_ns)
        np.testing.assert_array_equal(got_ns, want_ns)
        assert np.all(got_ns % (cfg.sample_every * cfg.step_ns) == 0)
        for ep in np.unique(ref["episode_id"]):  # an episode's samples: every sample_every steps
            t = got_ns[ref["episode_id"] == ep]
            assert np.all(np.diff(t) == cfg.sample_every * cfg.step_ns)
        # Every world starts its segment with an episode at t = 0; the last sample is the last step
        # with a whole window after it.
        assert got_ns.min() == 0 and np.sum(got_ns == 0) == cfg.worlds
        assert got_ns.max() <= (cfg.segment_steps - 1 - cfg.window) * cfg.step_ns
    # Samples are self-consistent: the label starts from the sample's own state (p0 = 0 in ego).
    s = captured[0]
    assert np.allclose(s["state_goal"][:, 0:3], 0.0, atol=1e-5)
    assert s["depth"].shape[1:] == (9, 96, 160) and np.any(s["depth"] > 0)
    # Consecutive conditioning frames of one world reappear as future frames of earlier samples.
    same_ep = s["episode_id"] == s["episode_id"][0]
    first, second = np.nonzero(same_ep)[0][:2]
    np.testing.assert_array_equal(s["depth"][first, 1], s["depth"][second, 0])
    # Rerun: nothing to do; remove the first shard (as if a later segment's writer had finished before
    # an earlier one was killed): only it is regenerated, identically, and with one writer at a time.
    assert generate.main(cfg)["samples"] == 0
    os.remove(shards[0])
    again = generate.main(dataclasses.replace(cfg, write_threads=1))
    assert again["samples"] == len(captured[0]["level"])
    assert mcap_shards.list_complete_shards(out, 0) == shards
    np.testing.assert_array_equal(mcap_shards.read_shard(shards[0])["label_free"], captured[0]["label_free"])


def test_rerun_with_another_config_is_refused(tmp_path):
    out = str(tmp_path / "sim")
    cfg = dataclasses.replace(CFG, out_dir=out)
    generate.check_out_dir(cfg)  # no directory yet: fine
    meta = {**META, "config": generate.config_json(cfg)}
    with mcap_shards.ShardWriter(out, 8, meta) as w:
        w.add(episode_batch(np.random.default_rng(0), 2))
    # Extending the dataset and bookkeeping are allowed, from any spelling of the directory.
    generate.check_out_dir(dataclasses.replace(cfg, segments=9, write=False))
    generate.check_out_dir(dataclasses.replace(cfg, out_dir=out + "/"))
    world = dataclasses.replace(cfg.env.world, sparsity=15.0)
    other = dataclasses.replace(cfg, seed=3, segments=9, env=dataclasses.replace(cfg.env, world=world))
    with pytest.raises(generate.OutDirMismatch) as err:
        generate.main(other)
    msg = str(err.value)
    assert out in msg and "another --out_dir" in msg and "delete" in msg
    assert "seed: 0 -> 3" in msg and "env.world.sparsity: 10.0 -> 15.0" in msg
    assert "segments" not in msg
    assert os.listdir(out) == [mcap_shards.shard_name(0, 0)]  # nothing was added
    with pytest.raises(generate.OutDirMismatch, match="chunk_steps: 13 -> 26"):
        generate.check_out_dir(dataclasses.replace(cfg, chunk_steps=26))


def test_config_changes_names_absent_fields():
    old = {"a": 1, "env": {"b": [1, 2], "gone": True}, "segments": 1}
    new = {"a": 1, "env": {"b": [1, 3], "new": 0.5}, "segments": 4}
    assert generate.config_changes(old, new) == [
        "env.b: [1, 2] -> [1, 3]",
        "env.gone: true -> (absent)",
        "env.new: (absent) -> 0.5",
    ]


def test_fields_added_later_read_as_the_value_old_shards_were_written_with():
    new = json.loads(generate.config_json(generate.PRESETS["quick"]))
    old = json.loads(generate.config_json(generate.PRESETS["quick"]))
    for key in ("sensing_limited", "near_m"):
        del old["expert"][key]
    del old["write_procs"]
    assert generate.config_changes(generate.with_added_fields(old, new), new) == []
    new["expert"]["sensing_limited"] = True  # a teacher that writes other data than the old shards'
    new["write_procs"] = 4
    assert generate.config_changes(generate.with_added_fields(old, new), new) == [
        "expert.sensing_limited: false -> true",
        "write_procs: 1 -> 4",
    ]
    # A field the new side lacks stays a change: nothing says what the old value wrote.
    old["retired"] = 2
    assert (
        generate.config_changes(generate.with_added_fields(old, new), new)[0]
        == "expert.sensing_limited: false -> true"
    )
    assert "retired: 2 -> (absent)" in generate.config_changes(generate.with_added_fields(old, new), new)


def test_bad_config_names_the_field():
    with pytest.raises(ValueError, match="worlds"):
        generate.GenerateConfig(worlds=0)
    # Level-1 frames must share the sim camera's geometry (the same native image resized).
    level1 = dataclasses.replace(CFG, level=1, stereo=True)
    square = dataclasses.replace(CFG.env, camera=dataclasses.replace(CFG.env.camera, resized_from_hw=None))
    with pytest.raises(ValueError, match=r"resized_from_hw None\) must describe one camera"):
        dataclasses.replace(level1, env=square)


@pytest.mark.slow  # renders and matches IR pairs: about 40 s on 2 cores
@pytest.mark.parametrize("matcher", ["sgbm", "jax"])
def test_level_one_writes_stereo_depth_with_the_truth_alongside(tmp_path, matcher):
    from envs import stereo

    d455 = stereo.StereoConfig(width=212, height=120, supersample=1, num_disparities=32, tiles=(1, 4),
                               matcher=matcher, jax_batch=8)  # fmt: skip
    cfg = dataclasses.replace(CFG, out_dir=str(tmp_path / "l1"), segments=1, level=1, stereo=True, d455=d455)
    summary = generate.main(cfg)
    (path,) = mcap_shards.list_complete_shards(cfg.out_dir, 0)
    frames, idx, fields = mcap_shards.read_shard_frames(path)
    truth, idx_t, _ = mcap_shards.read_shard_frames(path, true_depth=True)
    np.testing.assert_array_equal(idx, idx_t)  # one numbering for both images
    assert summary["samples"] == len(idx) > 0 and np.all(fields["level"] == 1)
    both = (frames > 0) & (truth > 0)
    assert both.sum() > 0.6 * (truth > 0).sum()  # the stereo image fills most of the truth
    rel = np.abs(frames[both] - truth[both]) / truth[both]
    assert np.median(rel) < 0.03 and not np.array_equal(frames, truth)  # measured, not copied
    if matcher == "sgbm":  # writer processes carry both images: the same clips, split by world slot
        split = dataclasses.replace(cfg, out_dir=str(tmp_path / "l1p"), write_procs=2)
        generate.main(split)

        def clips(out, true_depth):
            parts = [
                mcap_shards.read_shard_frames(q, true_depth) for q in mcap_shards.list_complete_shards(out, 0)
            ]
            ep = np.concatenate([f["episode_id"] for _, _, f in parts])
            return np.concatenate([fr[ix] for fr, ix, _ in parts])[np.argsort(ep, kind="stable")]

        for true_depth in (False, True):
            np.testing.assert_array_equal(clips(split.out_dir, true_depth), clips(cfg.out_dir, true_depth))
    # The truth is the stereo camera's geometry resized as real bags are, not the sim camera's render.
    sim = dataclasses.replace(CFG, out_dir=str(tmp_path / "l0"), segments=1)
    generate.main(sim)
    (p0,) = mcap_shards.list_complete_shards(sim.out_dir, 0)
    assert not np.allclose(mcap_shards.read_shard_frames(p0)[0], truth)
    with pytest.raises(ValueError, match=r"level=1, stereo=False: level-1 data are the stereo model's"):
        dataclasses.replace(CFG, level=1)
    with pytest.raises(ValueError, match="true_depth is missing"):
        w = mcap_shards.ShardWriter(str(tmp_path / "w"), 10, META, with_true_depth=True)
        w.add(episode_batch(np.random.default_rng(0), 2))


def test_rich_forests_reach_the_written_frames(tmp_path):
    """A generation in envs.scenery's rich forests writes whole episodes whose frames are not the
    plain forests' of the same seed, and records the scene in its config."""
    from envs import scenery

    rich_env = dataclasses.replace(CFG.env, world=forest.WorldConfig(**scenery.scene("rich")))
    frames = {}
    for name, env in (("plain", CFG.env), ("rich", rich_env)):
        cfg = dataclasses.replace(CFG, out_dir=str(tmp_path / name), segments=1, env=env)
        summary = generate.main(cfg)
        (path,) = mcap_shards.list_complete_shards(cfg.out_dir, 0)
        frames[name], idx, fields = mcap_shards.read_shard_frames(path)
        assert summary["samples"] == len(idx) > 0 and np.isfinite(frames[name]).all()
    assert frames["rich"].shape == frames["plain"].shape and not np.allclose(frames["rich"], frames["plain"])
    assert '"lean_max_deg": 15.0' in generate.config_json(dataclasses.replace(CFG, env=rich_env))


def test_expert_flies_closed_loop():
    cfg = envlib.EnvConfig(world=forest.WorldConfig(sparsity=10.0))
    keys = jax.random.split(jax.random.key(5), 4)
    speeds = jnp.array([3.0, 5.0, 7.0, 8.0])
    planner = closed_loop.expert_planner(generate.GenerateConfig().expert)
    final, trace = jax.jit(lambda s, k: closed_loop.run(planner, s, k, 160, record=True))(
        closed_loop.reset_episodes(keys, speeds, cfg), jax.random.key(0)
    )
    summary = closed_loop.summarize(final, speeds)
    assert summary["success_rate"] == 1.0, summary
    # The flown path keeps the collision radius from every trunk (checked against the world data).
    world = jax.device_get(final.world)
    pos = np.asarray(trace["pos"])
    for b in range(4):
        trees = world.trees_Nx3[b][world.tree_valid_N[b]]
        d = np.hypot(pos[:, b, None, 0] - trees[:, 0], pos[:, b, None, 1] - trees[:, 1]) - trees[:, 2]
        assert d.min() > cfg.drone_radius


def _rows_by_episode(out):
    """Every sample of out_dir's shards, stably sorted by episode (each shard is in time order)."""
    parts = [mcap_shards.read_shard(p) for p in mcap_shards.list_complete_shards(out, 0)]
    rows = {k: np.concatenate([r[k] for r in parts]) for k in parts[0]}
    order = np.argsort(rows["episode_id"], kind="stable")
    return {k: v[order] for k, v in rows.items()}


def test_writer_processes_write_the_same_samples_split_by_world_and_resume(tmp_path):
    one = dataclasses.replace(CFG, out_dir=str(tmp_path / "one"))
    two = dataclasses.replace(CFG, out_dir=str(tmp_path / "two"), write_procs=2)
    s1, s2 = generate.main(one), generate.main(two)
    assert s1["samples"] == s2["samples"] > 0
    shards = mcap_shards.list_complete_shards(two.out_dir, 0)
    assert [mcap_shards.shard_index_of(p) for p in shards] == [0, 1, 2, 3]
    for i, path in enumerate(shards):  # shard 2j + p: segment j's world slot p (2 slots, 2 processes)
        got = mcap_shards.read_shard(path)
        assert len(got["level"]) and np.all((got["world_id"] % CFG.worlds) == i % 2)
    a, b = _rows_by_episode(one.out_dir), _rows_by_episode(two.out_dir)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    # A segment with one of its two shards missing is flown again, both shards identical.
    before = mcap_shards.read_shard(shards[3])
    segment_1 = len(mcap_shards.read_shard(shards[2])["level"]) + len(before["level"])
    os.remove(shards[3])
    assert generate.segments_written(two.out_dir, 0, 2) == [0]
    assert generate.main(two)["samples"] == segment_1
    assert mcap_shards.list_complete_shards(two.out_dir, 0) == shards
    again = mcap_shards.read_shard(shards[3])
    for k in before:
        np.testing.assert_array_equal(again[k], before[k], err_msg=k)
    with pytest.raises(generate.OutDirMismatch, match="write_procs: 2 -> 1"):
        generate.main(dataclasses.replace(two, write_procs=1, segments=3))


def test_bench_writer_rows_write_the_same_samples(tmp_path):
    from envs import bench_writer

    # CFG's rollout (2 worlds, 13-step chunks): its compilation is cached by the tests above.
    cfg = bench_writer.BenchWriterConfig(procs=(2,), worlds=CFG.worlds, steps=CFG.segment_steps,
                                         chunk_steps=CFG.chunk_steps, sample_every=CFG.sample_every,
                                         out_dir=str(tmp_path))  # fmt: skip
    rows = bench_writer.main(cfg)
    assert [r["writer"] for r in rows] == ["in process", "in process, frames", "2 processes"]
    assert all(r["wall_s"] > 0 and r["flight_h_per_min"] > 0 for r in rows)
    a = _rows_by_episode(str(tmp_path / "in_process"))
    assert len(mcap_shards.list_complete_shards(str(tmp_path / "procs2"), 0)) == 2
    for other in ("in_process_frames", "procs2"):
        b = _rows_by_episode(str(tmp_path / other))
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{other}: {k}")


def test_shard_id_bases_are_apart_across_seeds_levels_processes_and_segments():
    """Datasets from other seeds (the pipeline's rich data, a second seed's data) or levels never share
    world ids: the validation split holds out whole ids, so a shared id would tie two worlds together."""
    cfg = dataclasses.replace(CFG, seed=0)
    bases = {
        (seed, level, proc, seg): generate.shard_id_base(
            dataclasses.replace(cfg, seed=seed, level=level, stereo=level == 1), proc, seg
        )
        for seed in (0, 1, 2, 7)
        for level in (0, 1)
        for proc in (0, 1, 3)
        for seg in (0, 1, 2)
    }
    values = np.array(list(bases.values()), np.int64)
    assert len(np.unique(values)) == len(values)
    assert np.all(values % (1 << 32) == 0)  # bits 0-31 are the episode x world count
    assert np.all(values >> 62 == 0) and np.all(values > 0)  # bit 62 is train.dagger's
    # The same shard gets the same base in every run (a resumed run's ids stay those of its first).
    assert generate.shard_id_base(cfg, 1, 2) == bases[(0, 0, 1, 2)]
