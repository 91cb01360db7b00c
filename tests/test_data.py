"""train.data: the pyramid over shards and bags, the cache, mixing, deterministic sampling, prefetch and
skipping bad files."""

import dataclasses
import errno
import glob
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest

from fpjax.base import cli
from fpjax.base import mcap_shards as ms
from tests.test_mcap_shards import concat, episode_batch
from tests.test_rosbag import bag_config, write_bag
from train import common
from train import data as td
from train import rosbag as rb

# --- the pyramid dataset --------------------------------------------------------------------------

META = {"config": {}, "seed": 0}


def write_level(d, level, n, rng, shard_size=4):
    b = episode_batch(rng, n, world=level)
    b["level"][:] = level
    with ms.ShardWriter(str(d), shard_size, {**META, "level": level}) as w:
        w.add(b)
    return b


def test_dataset_reads_shards_and_bags_into_one_format(tmp_path):
    bag_path = str(tmp_path / "flight.mcap")
    write_bag(bag_path, duration=2.3, hw=(120, 212))  # small frames: this test is about the plumbing
    bag_cfg = bag_config(goal_ahead_s=0.5, expected_hw=None)
    frames, depth_idx, fields = rb.read_bag(bag_path, bag_cfg, 2, str(tmp_path / "f.npy"))
    bag_rows = {"depth": np.asarray(frames)[depth_idx], **fields}
    sim = write_level(tmp_path / "sim", 0, 6, np.random.default_rng(0))
    cfg = td.PyramidConfig(
        sources=(
            td.Source((str(tmp_path / "sim"),), 0),
            td.Source((bag_path,), 2, kind="bag", bag=bag_cfg),
        ),
        level_weights=(0.5, 0.0, 0.5),
        cache_dir=str(tmp_path / "cache"),
    )
    ds = td.PyramidDataset(cfg, batch_size=4)
    n_bag = len(bag_rows["level"])
    assert n_bag > 0 and len(ds) == 6 + n_bag and list(ds.level_counts) == [6, 0, n_bag]
    got = ds.gather(np.arange(len(ds)))
    want = concat([sim, bag_rows])
    # The cache stores frames as float16: the depth is the input's, rounded once, within 4 mm at 6 m.
    assert td.FRAME_DTYPE == np.float16
    err = np.abs(got["depth"] - want["depth"])
    assert 0 < err.max() <= 4e-3 and float(want["depth"].max()) <= 6.0
    assert np.all(err <= np.abs(want["depth"]) * 2.0**-11)  # half a float16 ulp: rounded, not truncated
    want["depth"] = want["depth"].astype(np.float16).astype(np.float32)
    for key, (shape, dtype) in ms.SAMPLE_SPEC.items():
        assert got[key].dtype == dtype and got[key].shape == (len(ds), *shape)
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)
    # As stored (float16, cast on the consumer's device): the same values, shuffled rows of both files.
    rows = np.random.default_rng(1).permutation(len(ds))
    half = ds.gather(rows, depth_dtype=td.FRAME_DTYPE)["depth"]
    assert half.dtype == np.float16
    np.testing.assert_array_equal(half.astype(np.float32), want["depth"][rows])
    with pytest.raises(ValueError, match="depth_dtype=int32 must be float32 or float16"):
        ds.gather(rows, depth_dtype=np.int32)


def test_cache_is_built_once_and_keyed_by_mtime(tmp_path, monkeypatch):
    write_level(tmp_path / "sim", 0, 5, np.random.default_rng(1))
    src = (td.Source((str(tmp_path / "sim"),), 0),)
    cfg = td.PyramidConfig(sources=src, level_weights=(1, 0, 0), cache_dir=str(tmp_path / "c"))
    calls = []
    real = td.read_shard_frames
    monkeypatch.setattr(td, "read_shard_frames", lambda p: calls.append(p) or real(p))
    first = td.PyramidDataset(cfg, 2).gather(np.arange(5))
    assert len(calls) == 2  # two shards
    again = td.PyramidDataset(cfg, 2).gather(np.arange(5))
    assert len(calls) == 2
    for k in first:
        np.testing.assert_array_equal(first[k], again[k])
    shard = ms.list_complete_shards(str(tmp_path / "sim"))[0]
    st = os.stat(shard)
    os.utime(shard, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    td.PyramidDataset(cfg, 2)
    assert calls[2:] == [shard]
    assert all(".tmp-" not in n for n in os.listdir(tmp_path / "c"))


def test_parallel_prebuild_writes_the_entries_the_dataset_then_reads_without_decoding(tmp_path, monkeypatch):
    write_level(tmp_path / "sim", 0, 10, np.random.default_rng(5), shard_size=3)  # 4 shards
    shards = ms.list_complete_shards(str(tmp_path / "sim"))
    with open(shards[2], "r+b") as f:  # one bad file: reported, left to the dataset to raise or skip
        f.truncate(os.path.getsize(shards[2]) // 2)
    src = (td.Source((str(tmp_path / "sim"),), 0),)
    seq = td.PyramidConfig(
        sources=src, level_weights=(1, 0, 0), cache_dir=str(tmp_path / "seq"), skip_bad=True
    )
    par = dataclasses.replace(seq, cache_dir=str(tmp_path / "par"))
    out = td.prebuild_entries(par, workers=2)  # two spawned processes
    assert out["files"] == 4 and out["built"] == 3 and list(out["failed"]) == [shards[2]]
    assert "ShardError" in out["failed"][shards[2]]
    assert len(os.listdir(tmp_path / "par")) == 3 and all(
        ".tmp-" not in n for n in os.listdir(tmp_path / "par")
    )
    with pytest.warns(UserWarning, match="skipping bad input"):
        want = td.PyramidDataset(seq, 2)  # one file after the other, in this process
    calls = []
    real = td.read_shard_frames
    monkeypatch.setattr(td, "read_shard_frames", lambda p: calls.append(p) or real(p))
    with pytest.warns(UserWarning, match="skipping bad input"):
        got = td.PyramidDataset(par, 2)
    assert calls == [shards[2]]  # only the bad file is read again: the built entries are used as they are
    a, b = got.gather(np.arange(len(got))), want.gather(np.arange(len(want)))
    assert len(got) == len(want) == 7
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert td.prebuild_entries(par, workers=2)["built"] == 0  # nothing left to build


def test_skip_bad_warns_counts_and_keeps_the_rest(tmp_path):
    write_level(tmp_path / "sim", 0, 8, np.random.default_rng(2))
    shards = ms.list_complete_shards(str(tmp_path / "sim"))
    with open(shards[1], "r+b") as f:
        f.truncate(os.path.getsize(shards[1]) // 2)
    src = (td.Source((str(tmp_path / "sim"),), 0),)
    cfg = td.PyramidConfig(sources=src, level_weights=(1, 0, 0), cache_dir=str(tmp_path / "c"))
    with pytest.raises(ms.ShardError, match=os.path.basename(shards[1])):
        td.PyramidDataset(cfg, 2)
    with pytest.warns(UserWarning, match=os.path.basename(shards[1])):
        ds = td.PyramidDataset(dataclasses.replace(cfg, skip_bad=True), 2)
    assert len(ds.bad_files) == 1 and len(ds) == 4
    assert ds.skipped_files == [{"path": shards[1], "reason": ds.bad_files[0][1]}]
    assert os.path.basename(shards[1]) in ds.skipped_files[0]["reason"]
    for step in range(20):  # a whole "epoch" of batches from the good shard
        assert ds.batch_at(step)["depth"].shape == (2, 9, 96, 160)


def test_a_shard_with_a_nan_pixel_is_refused_or_skipped_by_name(tmp_path, monkeypatch):
    rng = np.random.default_rng(3)
    write_level(tmp_path / "sim", 0, 4, rng)
    bad = episode_batch(rng, 4, world=1, episode=12)
    bad["depth"][3, 8, 0, 0] = np.nan
    monkeypatch.setattr(ms, "_check_frames", lambda *a, **k: None)  # as an older writer wrote it
    with ms.ShardWriter(str(tmp_path / "sim"), 4, {**META, "level": 0}, process_index=1) as w:
        w.add(bad)
    monkeypatch.undo()
    bad_path = ms.list_complete_shards(str(tmp_path / "sim"), 1)[0]
    src = (td.Source((str(tmp_path / "sim"),), 0),)
    cfg = td.PyramidConfig(sources=src, level_weights=(1, 0, 0), cache_dir=str(tmp_path / "c"))
    with pytest.raises(ms.ShardError, match=rf"{os.path.basename(bad_path)}: topic /flowpilot/depth"):
        td.PyramidDataset(cfg, 2)
    with pytest.warns(UserWarning, match="non-finite"):
        ds = td.PyramidDataset(dataclasses.replace(cfg, skip_bad=True), 2)
    assert [p for p, _ in ds.bad_files] == [bad_path] and len(ds) == 4
    assert all(np.isfinite(ds.batch_at(s)["depth"]).all() for s in range(8))


def sim_config(tmp_path, n=12):
    write_level(tmp_path / "sim", 0, n, np.random.default_rng(4))
    src = (td.Source((str(tmp_path / "sim"),), 0),)
    return td.PyramidConfig(
        sources=src, level_weights=(1, 0, 0), cache_dir=str(tmp_path / "c"), skip_bad=True
    )


def test_a_corrupt_cache_entry_is_rebuilt_and_never_blamed_on_its_file(tmp_path, monkeypatch, capsys):
    cfg = sim_config(tmp_path)  # 3 shards of 4 samples
    want = td.PyramidDataset(cfg, 2).gather(np.arange(12))
    entries = sorted(os.path.dirname(p) for p in glob.glob(str(tmp_path / "c" / "*" / "complete.json")))
    assert len(entries) == 3
    flipped, cut, garbled = (
        os.path.join(e, f)
        for e, f in zip(entries, ["frames.npy", "state_goal.npy", "depth_idx.npy"], strict=True)
    )
    with open(flipped, "r+b") as f:  # same size, a few bytes of the data changed
        f.seek(os.path.getsize(flipped) // 2)
        f.write(b"\xff" * 8)
    with open(cut, "r+b") as f:
        f.truncate(os.path.getsize(cut) - 4)
    with open(garbled, "r+b") as f:
        f.write(b"garbage!")
    calls = []
    real = td.read_shard_frames
    monkeypatch.setattr(td, "read_shard_frames", lambda p: calls.append(p) or real(p))
    capsys.readouterr()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "skipping bad input" warning
        ds = td.PyramidDataset(cfg, 2)
    err = capsys.readouterr().err
    assert ds.bad_files == [] and len(ds) == 12 and len(calls) == 3
    for path in (flipped, cut, garbled):
        assert f"data cache: {path}: " in err
    assert err.count("the cache is at fault") == 3
    got = ds.gather(np.arange(12))
    for k in want:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    td.PyramidDataset(cfg, 2)  # the rebuilt entries pass
    assert len(calls) == 3 and "data cache" not in capsys.readouterr().err


def test_a_cache_that_cannot_be_written_is_an_error_even_with_skip_bad(tmp_path, monkeypatch):
    cfg = sim_config(tmp_path, n=4)

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(td.np, "save", full)
    with pytest.raises(td.CacheError, match="cannot write the cache entry .*No space left"):
        td.PyramidDataset(cfg, 2)
    assert os.listdir(tmp_path / "c") == []


def dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_stale_temporaries_of_dead_writers_are_removed_on_start(tmp_path):
    cfg = sim_config(tmp_path, n=4)
    os.makedirs(cfg.cache_dir)
    dead, key = dead_pid(), "0" * 24
    names = {
        f"{key}.tmp-{td.HOST}-{dead}-7": False,  # this host, writer gone
        f"{key}.tmp-{dead}-7": False,  # an older version's name (no host)
        f"{key}.tmp-{td.HOST}-{os.getpid()}-7": True,  # a live writer
        f"{key}.tmp-other-host-{dead}-7": True,  # another host's: its pid says nothing here
    }
    for name in names:
        os.makedirs(os.path.join(cfg.cache_dir, name, "sub"))
    td.PyramidDataset(cfg, 2)
    left = set(os.listdir(cfg.cache_dir))
    assert {n for n in names if names[n]} <= left
    assert not {n for n in names if not names[n]} & left


def test_bag_fields_from_the_command_line(tmp_path):
    bag = str(tmp_path / "cam.mcap")
    write_bag(bag, hw=(120, 212))  # not the D455's 480x848
    args = [("real", bag), ("depth_topic", "/camera/depth"), ("odom_topic", "/vins/odometry")]
    args += [("level_weights", "0,0,1"), ("cache_dir", str(tmp_path / "c"))]
    base = cli.apply_overrides(common.DataConfig(), args)
    with pytest.raises(rb.DataError, match=r"cam.mcap: .*image 120x212, want 480x848 .*--data.image_hw"):
        common.build_dataset(base, 2, 0)
    ds = common.build_dataset(cli.apply_overrides(base, [("image_hw", "120,212")]), 2, 0)
    assert len(ds) > 0 and ds.level_counts[2] == len(ds)
    assert len(common.build_dataset(cli.apply_overrides(base, [("image_hw", "")]), 2, 0)) == len(ds)
    metres = cli.apply_overrides(base, [("image_hw", ""), ("depth_scale", "1")])  # mm counts read as m
    with pytest.raises(rb.DataError, match="cam.mcap: .*looks like millimetres: set --data.depth_scale="):
        common.build_dataset(metres, 2, 0)
    missing = str(tmp_path / "missing.mcap")
    skip = cli.apply_overrides(base, [("image_hw", ""), ("real", f"{bag},{missing}"), ("skip_bad", "true")])
    with pytest.warns(UserWarning, match="missing.mcap"):
        ds = common.build_dataset(skip, 2, 0)
    (skipped,) = ds.skipped_files
    assert skipped["path"] == missing and "missing.mcap" in skipped["reason"]


def mixed_dataset(tmp_path, weights, levels=(0, 1, 2), batch=64):
    rng = np.random.default_rng(3)
    for lv in levels:
        write_level(tmp_path / f"l{lv}", lv, 3 + lv, rng)
    src = tuple(td.Source((str(tmp_path / f"l{lv}"),), lv) for lv in levels)
    cfg = td.PyramidConfig(sources=src, level_weights=weights, cache_dir=str(tmp_path / "c"))
    return td.PyramidDataset(cfg, batch)


def test_mixing_weights_give_the_requested_level_proportions(tmp_path):
    weights = (0.5, 0.3, 0.2)
    ds = mixed_dataset(tmp_path, weights)
    n_steps = 200
    level_of_row = ds.gather(np.arange(len(ds)))["level"]
    rows = np.concatenate([ds.sample_rows(k) for k in range(n_steps)])
    levels, n = level_of_row[rows], len(rows)
    for lv, p in enumerate(weights):
        frac = np.mean(levels == lv)
        assert abs(frac - p) < 4 * np.sqrt(p * (1 - p) / n), (lv, frac)  # 4 sigma binomial
    per_row = np.bincount(rows, minlength=len(ds))
    assert per_row.min() > 0  # every row of every level is reachable
    with pytest.warns(UserWarning, match="no data"):
        ds2 = mixed_dataset(tmp_path / "b", weights, levels=(0, 1))
    np.testing.assert_allclose(ds2.level_probs, [0.625, 0.375, 0.0])


def test_sampler_is_a_pure_function_of_seed_and_step_and_prefetch_resumes(tmp_path):
    ds = mixed_dataset(tmp_path, (0.4, 0.4, 0.2), batch=8)
    ds_again = td.PyramidDataset(ds.cfg, 8)  # a fresh run from the (now cached) index
    np.testing.assert_array_equal(ds.sample_rows(7), ds_again.sample_rows(7))
    assert not np.array_equal(ds.sample_rows(7), ds.sample_rows(8))
    other = td.PyramidDataset(dataclasses.replace(ds.cfg, seed=1), 8)
    assert not np.array_equal(ds.sample_rows(7), other.sample_rows(7))
    halves = [
        td.PyramidDataset(ds.cfg, 8, process_index=p, process_count=2).batch_at(3)["state_goal"]
        for p in (0, 1)
    ]
    np.testing.assert_array_equal(np.concatenate(halves), ds.batch_at(3)["state_goal"])
    loader = ds.loader()
    direct = {k: ds.batch_at(k) for k in range(6)}
    # steps 0..3, then a "resume" from step 2, then continue
    for k in [0, 1, 2, 3, 2, 3, 4, 5]:
        got = loader(k)
        for key in got:
            np.testing.assert_array_equal(got[key], direct[k][key])
    loader.close()


def test_prefetch_passes_errors_to_the_caller():
    def fn(step):
        if step == 2:
            raise RuntimeError("boom at 2")
        return {"step": step}

    p = td.Prefetcher(fn, depth=2)
    assert p(0) == {"step": 0} and p(1) == {"step": 1}
    with pytest.raises(RuntimeError, match="boom at 2"):
        p(2)
    assert p(3) == {"step": 3}
    p.close()


def test_npy_digest_of_a_large_file_sees_lost_pages(tmp_path):
    path = str(tmp_path / "big.npy")
    np.save(path, np.random.default_rng(5).random((1 << 20,)))  # 8 MiB: strided blocks, not the whole file
    digest = td.npy_digest(path)
    assert td.npy_problem(path, digest) is None
    with open(path, "r+b") as f:  # a 512 KiB run of zeros, as pages lost in a crash read
        f.seek(3 << 20)
        f.write(bytes(1 << 19))
    assert "blake2b differ" in td.npy_problem(path, digest)
    with open(path, "r+b") as f:
        f.truncate(5 << 20)
    assert "its header ((1048576,), float64) needs" in td.npy_problem(path)


# --- the validation split ---------------------------------------------------------------------------


def test_validation_holds_out_whole_worlds_that_training_never_draws(tmp_path):
    rng = np.random.default_rng(4)
    batches = [episode_batch(rng, 5, world=w, episode=100 + w) for w in range(20)]
    with ms.ShardWriter(str(tmp_path / "sim"), 1 << 30, {**META, "level": 0}) as w:
        for b in batches:
            w.add(b)
    cfg = td.PyramidConfig(sources=(td.Source((str(tmp_path / "sim"),), 0),), level_weights=(1.0, 0.0, 0.0),
                           cache_dir=str(tmp_path / "cache"), val_frac=0.25)  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # levels 1, 2 have weight 0 here: no warning expected anyway
        ds = td.PyramidDataset(cfg, batch_size=6)
    world_of_row = ds.gather(np.arange(len(ds)), depth=False)["world_id"]
    val_worlds = set(ds.val_worlds.tolist())
    # The split is the hash's: world w is held out iff splitmix64(w) / 2^64 < val_frac (float64 here).
    want = {w for w in range(20) if _splitmix_unit(w) < 0.25}
    assert val_worlds == want and 0 < len(want) < 20
    train_rows = np.concatenate([ds.sample_rows(k) for k in range(300)])
    assert not val_worlds & set(world_of_row[train_rows].tolist())  # training never draws a held-out world
    assert set(world_of_row[train_rows].tolist()) == set(range(20)) - val_worlds  # and reaches the others
    val = ds.val_batches(3)
    seen = np.concatenate([b["world_id"] for b in val])
    assert set(seen.tolist()) <= val_worlds and len(seen) == 18
    np.testing.assert_array_equal(val[1]["state_goal"], ds.val_batch(1)["state_goal"])  # fixed order
    halves = [td.PyramidDataset(cfg, 6, process_index=p, process_count=2).val_batch(2)["episode_id"]
              for p in (0, 1)]  # fmt: skip
    np.testing.assert_array_equal(np.concatenate(halves), ds.val_batch(2)["episode_id"])
    s = ds.split_summary()
    assert s["val_worlds"] == len(want) and s["train_worlds"] + s["val_worlds"] == 20
    assert s["val_rows"] == 5 * len(want) and s["train_rows"] + s["val_rows"] == len(ds) == 100


def _splitmix_unit(w: int) -> float:
    """splitmix64 of w in Python integers (the reference for train.data.world_hash)."""
    m = (1 << 64) - 1
    z = (w + 0x9E3779B97F4A7C15) & m
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & m
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & m
    z ^= z >> 31
    return (z >> 11) / float(1 << 53)


def test_validation_worlds_edge_cases():
    ids = np.arange(10, dtype=np.int64)
    assert len(td.validation_worlds(ids, 0.0)) == 0
    assert len(td.validation_worlds(ids[:1], 0.5)) == 0  # one world: it trains, nothing to hold out
    assert len(td.validation_worlds(ids, 1e-9)) == 1  # at least one world when val_frac > 0
    assert len(td.validation_worlds(ids, 0.999999)) == 9  # never every world
    with pytest.raises(ValueError, match="val_frac"):
        td.PyramidConfig(val_frac=1.0)
