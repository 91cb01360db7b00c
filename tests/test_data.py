"""train.data: the pyramid over shards and bags, the cache, mixing, deterministic sampling, prefetch and
skipping bad files."""

import dataclasses
import os

import numpy as np
import pytest

from envs import mcap_shards as ms
from tests.test_mcap_shards import concat, episode_batch
from tests.test_rosbag import bag_config, write_bag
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
    for key, (shape, dtype) in ms.SAMPLE_SPEC.items():
        assert got[key].dtype == dtype and got[key].shape == (len(ds), *shape)
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)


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
    for step in range(20):  # a whole "epoch" of batches from the good shard
        assert ds.batch_at(step)["depth"].shape == (2, 9, 96, 160)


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
