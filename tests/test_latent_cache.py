"""train.latent_cache: reuse, a corrupt cache rebuilt with a note, temporaries of killed builds removed.
The frozen VAE is replaced by a cheap deterministic encoder (strided pixels), which is all `build` needs."""

import json
import os
import signal
import subprocess
import sys
import types

import numpy as np
import pytest

from fpjax import vae as fvae
from tests.test_data import dead_pid, sim_config
from train import data as td
from train import latent_cache as lc


def fake_encode(params, cfg, stats, depth_BxTxHxW):
    return depth_BxTxHxW[:, ::4, ::24, ::40, None] * stats["scale"]  # (B, 3, 4, 4, 1)


@pytest.fixture
def setup(tmp_path, monkeypatch):
    monkeypatch.setattr(lc.common, "encode_clip", fake_encode)
    ds = td.PyramidDataset(sim_config(tmp_path, n=8), 2)
    frozen = types.SimpleNamespace(
        params={}, stats={"scale": np.float32(2.0)}, cfg=fvae.VAEConfig(), run_dir="vae", step=1
    )
    want = ds.gather(np.arange(len(ds)))["depth"][:, ::4, ::24, ::40, None] * 2
    paths = lc.cache_files(ds, frozen, ds.cfg.cache_dir)  # one cache per input file
    assert len(set(paths)) == len(paths) == len(ds.paths) > 1
    return ds, frozen, paths[0], want  # the tests damage (or leave temporaries of) the first


def build(ds, frozen, path):
    table = lc.build(ds, frozen, os.path.dirname(path), batch=3)
    return table[np.arange(len(table))]


def test_cache_is_built_with_a_sidecar_and_reused(setup):
    ds, frozen, path, want = setup
    np.testing.assert_array_equal(build(ds, frozen, path), want)
    with open(lc.sidecar(path)) as f:
        assert json.load(f) == td.npy_digest(path)
    mtime = os.stat(path).st_mtime_ns
    np.testing.assert_array_equal(build(ds, frozen, path), want)
    assert os.stat(path).st_mtime_ns == mtime
    os.remove(lc.sidecar(path))  # an older version's cache: the size and header check still apply
    build(ds, frozen, path)
    assert os.stat(path).st_mtime_ns == mtime


@pytest.mark.parametrize("damage", ["flip", "truncate", "sidecar"])
def test_a_corrupt_cache_is_rebuilt_with_a_note_naming_it(setup, capsys, damage):
    ds, frozen, path, want = setup
    build(ds, frozen, path)
    if damage == "sidecar":
        with open(lc.sidecar(path), "w") as f:
            f.write("{not json")
    else:
        with open(path, "r+b") as f:
            if damage == "flip":  # same size, some of the latents changed
                f.seek(os.path.getsize(path) - 100)
                f.write(b"\x7f" * 16)
            else:
                f.truncate(os.path.getsize(path) - 64)
    capsys.readouterr()
    np.testing.assert_array_equal(build(ds, frozen, path), want)
    err = capsys.readouterr().err
    assert f"latent cache: {lc.sidecar(path) if damage == 'sidecar' else path}: " in err
    assert f"rebuilding {path}" in err
    with open(lc.sidecar(path)) as f:
        assert json.load(f) == td.npy_digest(path)


def test_temporaries_of_killed_builds_are_removed_on_start(setup, capsys):
    ds, frozen, path, want = setup
    # A build killed with SIGKILL while writing its temporary, as `kill -9` would.
    script = (
        "import os, signal, sys, numpy as np\n"
        "p = f'{sys.argv[1]}.{sys.argv[2]}.{os.getpid()}.tmp.npy'\n"
        "np.lib.format.open_memmap(p, 'w+', np.float32, (1000, 64))[:] = 1\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    child = subprocess.run([sys.executable, "-c", script, path, td.HOST])
    assert child.returncode == -signal.SIGKILL
    legacy = f"{path}.{dead_pid()}.tmp.npy"  # an older version's name, without a host
    other_host = f"{path}.elsewhere.{dead_pid()}.tmp.npy"  # its pid says nothing about this host
    writer = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    live = f"{path}.{td.HOST}.{writer.pid}.tmp.npy"  # another build, still running
    try:
        for p in (legacy, live, other_host):
            open(p, "wb").close()
        d = os.path.dirname(path)
        assert sum(n.endswith(".tmp.npy") for n in os.listdir(d)) == 4
        capsys.readouterr()
        np.testing.assert_array_equal(build(ds, frozen, path), want)
    finally:
        writer.kill()
        writer.wait()
    assert capsys.readouterr().err.count("removing stale temporary") == 2
    left = sorted(n for n in os.listdir(d) if n.startswith("latents-"))
    caches = [os.path.basename(p) + ext for p in lc.cache_files(ds, frozen, d) for ext in ("", ".json")]
    assert left == sorted(caches + [os.path.basename(live), os.path.basename(other_host)])
