"""fpjax.checkpoint: bitwise round trips, crash safety, mismatch errors, run dirs, numpy-only reads."""

import dataclasses
import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fpjax import checkpoint as ckpt
from fpjax import optim

REPO = Path(__file__).resolve().parents[1]


def make_tree(seed=0):
    rng = np.random.default_rng(seed)
    w = rng.standard_normal((3, 4)).astype(np.float32)
    w[0, 0] = np.frombuffer(np.uint32(0x7FC00123).tobytes(), np.float32)[0]  # NaN with payload
    params = {
        "dense": {"w": jnp.asarray(w), "b": jnp.asarray(rng.standard_normal(4), jnp.float32)},
        "blocks": [
            {"w": jnp.asarray(rng.standard_normal((2, 2)), jnp.bfloat16)},
            {"w": jnp.arange(6, dtype=jnp.int32).reshape(2, 3), "on": jnp.array([True, False])},
        ],
        "pair": (jnp.float32(1.5), np.arange(3, dtype=np.int64)),
        "none": None,
    }
    return {"params": params, "opt": optim.init(params, optim.OptimConfig()), "key": jax.random.key(3)}


def bits(tree):
    """Leaf bytes and dtypes, typed keys through their data: equal means bitwise equal."""

    def leaf(x):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        x = np.asarray(x)
        return (str(x.dtype), x.shape, x.tobytes())

    return jax.tree.map(leaf, tree)


def test_round_trip_is_bitwise_with_meta(tmp_path):
    tree = make_tree()
    cfg = optim.OptimConfig(lr=1e-3)
    extra = {
        "sampler": {"epoch": 2, "position": 12345},
        "rng": jax.random.PRNGKey(7),
        "typed_rng": jax.random.key(9),
        "hist": np.arange(6, dtype=np.int16).reshape(2, 3),
    }
    path = ckpt.save(tmp_path, 1000, tree, config=cfg, extra=extra)
    assert path == tmp_path / "ckpt" / "step_00001000"
    template = make_tree(seed=1)  # same structure, different values
    restored = ckpt.load(path, template)
    assert bits(restored) == bits(tree)
    assert isinstance(restored["opt"], optim.OptState)
    assert isinstance(restored["params"]["pair"], tuple) and restored["params"]["none"] is None
    assert restored["params"]["blocks"][0]["w"].dtype == jnp.bfloat16

    meta = ckpt.load_meta(path)
    assert meta.step == 1000 and meta.config == dataclasses.asdict(cfg)
    assert meta.extra["sampler"] == {"epoch": 2, "position": 12345}
    np.testing.assert_array_equal(meta.extra["rng"], np.asarray(jax.random.PRNGKey(7)))
    assert meta.extra["rng"].dtype == np.uint32
    assert meta.extra["hist"].dtype == np.int16 and meta.extra["hist"].shape == (2, 3)
    np.testing.assert_array_equal(
        jax.random.key_data(meta.extra["typed_rng"]), jax.random.key_data(jax.random.key(9))
    )
    # Restored keys draw the same numbers.
    assert jax.random.uniform(restored["key"]) == jax.random.uniform(tree["key"])


def test_shape_only_template(tmp_path):
    tree = make_tree()
    path = ckpt.save(tmp_path, 5, tree)
    # Built by hand: eval_shape would canonicalize the int64 numpy leaf to int32.
    shapes = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), tree)
    restored = ckpt.load(path, shapes)
    assert bits(restored) == bits(tree)


def test_latest_keep_last_n_and_resave(tmp_path):
    assert ckpt.latest_step(tmp_path) is None and ckpt.restore_latest(tmp_path, {}) is None
    tree = {"w": jnp.zeros((2, 2))}
    for step in range(1, 6):
        ckpt.save(tmp_path, step * 10, {"w": tree["w"] + step}, keep=2)
    assert ckpt.list_steps(tmp_path) == [40, 50] and ckpt.latest_step(tmp_path) == 50
    restored, meta = ckpt.restore_latest(tmp_path, tree)
    assert meta.step == 50 and float(restored["w"][0, 0]) == 5.0
    ckpt.save(tmp_path, 50, {"w": tree["w"] - 1}, keep=None)  # re-save the same step
    assert ckpt.list_steps(tmp_path) == [40, 50]
    assert float(ckpt.load(ckpt.step_dir(tmp_path, 50), tree)["w"][0, 0]) == -1.0
    for step in (60, 70, 80):
        ckpt.save(tmp_path, step, tree, keep=None)
    assert ckpt.list_steps(tmp_path) == [40, 50, 60, 70, 80]
    assert not [p for p in (tmp_path / "ckpt").iterdir() if p.name.startswith(".")]


def test_exception_mid_save_keeps_previous(tmp_path, monkeypatch):
    tree = make_tree()
    ckpt.save(tmp_path, 10, tree)
    real_writer = ckpt._write_arrays

    def half_writer(path, arrays):
        keys = list(arrays)
        real_writer(path, {k: arrays[k] for k in keys[: len(keys) // 2]})
        raise OSError("disk full")

    monkeypatch.setattr(ckpt, "_write_arrays", half_writer)
    with pytest.raises(OSError, match="disk full"):
        ckpt.save(tmp_path, 20, make_tree(seed=2))
    assert ckpt.latest_step(tmp_path) == 10 and ckpt.list_steps(tmp_path) == [10]
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == ["step_00000010"]
    assert bits(ckpt.load(ckpt.step_dir(tmp_path, 10), make_tree(1))) == bits(tree)


def test_killed_mid_save_keeps_previous(tmp_path):
    """A process that dies without cleaning up leaves only an invisible .tmp- directory."""
    ckpt.save(tmp_path, 10, {"w": jnp.ones(3)})
    script = textwrap.dedent(f"""
        import os, jax.numpy as jnp
        from fpjax import checkpoint as ckpt
        def dying_writer(path, arrays):
            with open(path, "wb") as f:
                f.write(b"PK\\x03\\x04 half an npz")
            os._exit(3)
        ckpt._write_arrays = dying_writer
        ckpt.save({str(tmp_path)!r}, 20, {{"w": jnp.zeros(3)}})
    """)
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, timeout=120)
    assert proc.returncode == 3, proc.stderr.decode()
    leftovers = [p.name for p in (tmp_path / "ckpt").iterdir() if p.name.startswith(".tmp-")]
    assert len(leftovers) == 1
    # A step directory copied in by hand without a manifest is not complete either.
    (tmp_path / "ckpt" / "step_00000030").mkdir()
    assert ckpt.latest_step(tmp_path) == 10
    np.testing.assert_array_equal(ckpt.load(ckpt.step_dir(tmp_path, 10), {"w": jnp.zeros(3)})["w"], 1.0)
    ckpt.save(tmp_path, 40, {"w": jnp.zeros(3)}, keep=None)  # the next save sweeps leftovers
    assert not [p for p in (tmp_path / "ckpt").iterdir() if p.name.startswith(".tmp-")]


@pytest.mark.parametrize(
    ("edit", "pattern"),
    [
        (lambda t: t["params"]["dense"].update(w=jnp.zeros((4, 3))), r"'params/dense/w'.*\(3, 4\).*\(4, 3\)"),
        (lambda t: t["params"]["dense"].pop("b"), r"'params/dense/b' is in the checkpoint"),
        (lambda t: t["params"]["dense"].update(c=jnp.zeros(2)), r"'params/dense/c' is in the template"),
        (lambda t: t["params"]["blocks"].pop(), r"'params/blocks/1' is in the checkpoint"),
        (lambda t: t["params"].update(none=jnp.zeros(1)), r"'params/none'.*None.*shape \(1,\)"),
        (
            lambda t: t["params"]["dense"].update(b=jnp.zeros(4, jnp.int32)),
            r"'params/dense/b'.*float32.*int32",
        ),
        (lambda t: t.update(opt=tuple(t["opt"])), r"'opt'.*OptState.*tuple"),
        (lambda t: t.update(key=jnp.zeros(2, jnp.uint32)), r"'key'.*prng_key.*uint32"),
    ],
)
def test_mismatch_names_first_key_and_shapes(tmp_path, edit, pattern):
    path = ckpt.save(tmp_path, 1, make_tree())
    template = make_tree(1)
    edit(template)
    with pytest.raises(ckpt.CheckpointMismatchError, match=pattern):
        ckpt.load(path, template)


def test_bad_trees_fail_before_writing(tmp_path):
    with pytest.raises(ValueError, match="a/b"):
        ckpt.save(tmp_path, 1, {"a/b": jnp.zeros(1)})
    with pytest.raises(TypeError, match="'x'"):
        ckpt.save(tmp_path, 1, {"x": "not an array"})
    assert ckpt.list_steps(tmp_path) == [] and not (tmp_path / "ckpt" / "step_00000001").exists()
    with pytest.raises(FileNotFoundError, match="manifest"):
        ckpt.load(tmp_path / "ckpt" / "step_00000001", {})


def test_prepare_run_dir(tmp_path):
    run = tmp_path / "runs" / "a"
    assert ckpt.prepare_run_dir(run) == run and run.is_dir()
    ckpt.prepare_run_dir(run)  # empty: still a fresh run
    ckpt.save(run, 7, {"w": jnp.ones(2)})
    with pytest.raises(
        FileExistsError, match=r"already exists \(latest checkpoint: step 7\).*resume.*overwrite"
    ):
        ckpt.prepare_run_dir(run)
    assert ckpt.prepare_run_dir(run, resume=True) == run and ckpt.latest_step(run) == 7
    ckpt.prepare_run_dir(run, overwrite=True)
    assert run.is_dir() and not any(run.iterdir())
    with pytest.raises(ValueError, match="at most one"):
        ckpt.prepare_run_dir(run, resume=True, overwrite=True)
    (run / "notes.txt").write_text("x")
    with pytest.raises(FileExistsError, match="no checkpoints"):
        ckpt.prepare_run_dir(run)
    repo_like = tmp_path / "repo"
    (repo_like / ".git").mkdir(parents=True)
    with pytest.raises(ValueError, match="git checkout"):
        ckpt.prepare_run_dir(repo_like, overwrite=True)
    assert (repo_like / ".git").is_dir()


def test_numpy_and_torch_read_without_jax(tmp_path):
    w = jnp.arange(12, dtype=jnp.float32).reshape(3, 4)
    tree = {"params": {"w": w, "h": w.astype(jnp.bfloat16)}, "opt": optim.init({"w": w}, optim.OptimConfig())}
    path = ckpt.save(tmp_path, 3, tree)
    script = textwrap.dedent(f"""
        import json, sys
        sys.modules["jax"] = None  # any import of jax now fails
        import numpy as np
        d = {str(path)!r}
        manifest = json.load(open(d + "/manifest.json"))
        leaves = {{}}
        def walk(node):
            if node["type"] == "array":
                leaves[node["key"]] = node
            elif node["type"] in ("dict", "namedtuple"):
                [walk(c) for c in node["children"].values()]
            elif node["type"] in ("list", "tuple"):
                [walk(c) for c in node["children"]]
        walk(manifest["tree"])
        z = np.load(d + "/arrays.npz", allow_pickle=False)
        assert sorted(z.files) == sorted(leaves), (z.files, leaves)
        assert manifest["step"] == 3 and manifest["tree"]["children"]["opt"]["name"] == "OptState"
        np.testing.assert_array_equal(z["params/w"], np.arange(12, dtype=np.float32).reshape(3, 4))
        np.testing.assert_array_equal(z["opt/ema/w"], z["params/w"])
        h = leaves["params/h"]
        assert h["dtype"] == "bfloat16" and z["params/h"].dtype == np.uint16
        # bfloat16 is the top half of a float32.
        f = (z["params/h"].astype(np.uint32) << 16).view(np.float32)
        np.testing.assert_array_equal(f, z["params/w"])
        try:
            import torch
        except ImportError:
            print("ok numpy")
        else:
            t = torch.from_numpy(z["params/w"])
            assert t.shape == (3, 4) and float(t.sum()) == 66.0
            print("ok numpy torch")
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr.decode()
    assert proc.stdout.decode().startswith("ok numpy")


# ------------------------------------------------------------------ corrupt checkpoints
def _two_steps(run):
    ckpt.save(run, 10, {"w": jnp.full(3, 1.0)}, config={"a": 1})
    ckpt.save(run, 20, {"w": jnp.full(3, 2.0)}, config={"a": 1})
    return ckpt.step_dir(run, 20)


def test_truncated_arrays_fall_back_to_the_older_step(tmp_path, capsys):
    newest = _two_steps(tmp_path)
    arrays = newest / "arrays.npz"
    arrays.write_bytes(arrays.read_bytes()[:100])
    with pytest.raises(ckpt.CheckpointCorruptError, match=f"{arrays}.*corrupt, truncated"):
        ckpt.load(newest, {"w": jnp.zeros(3)})
    tree, meta = ckpt.restore_latest(tmp_path, {"w": jnp.zeros(3)})
    assert meta.step == 10 and float(tree["w"][0]) == 1.0
    err = capsys.readouterr().err
    assert f"step 20 in {newest} is corrupt" in err and "resuming from step 10" in err
    # The intact step survives the next saves: pruning does not count the corrupt newer one.
    ckpt.save(tmp_path, 11, {"w": jnp.zeros(3)}, keep=1)
    assert ckpt.list_steps(tmp_path) == [11, 20]
    ckpt.save(tmp_path, 20, {"w": jnp.zeros(3)}, keep=1)  # reaching it again replaces it
    assert ckpt.list_steps(tmp_path) == [20] and ckpt.load(newest, {"w": jnp.zeros(3)})["w"][0] == 0.0


def _flip_a_data_byte(step):
    blob = bytearray((step / "arrays.npz").read_bytes())
    blob[blob.index(b"\x93NUMPY") + 128] ^= 0xFF  # the first byte after the 128-byte .npy header
    (step / "arrays.npz").write_bytes(bytes(blob))


@pytest.mark.parametrize(
    ("damage", "pattern"),
    [
        (
            lambda d: (d / "manifest.json").write_text('{"format": "fpjax-ckpt", "ver'),
            r"manifest.json is corrupt",
        ),
        (lambda d: (d / "config.json").write_bytes(b"\xff\xfe{"), r"config.json is corrupt"),
        (lambda d: (d / "extra.json").unlink(), r"extra.json is missing"),
        (lambda d: (d / "arrays.npz").unlink(), r"arrays.npz is missing"),
        (lambda d: (d / "arrays.npz").write_bytes(b""), r"arrays.npz is corrupt"),
        (_flip_a_data_byte, r"arrays.npz: array 'w' is unreadable.*CRC"),
        (lambda d: ckpt._write_arrays(d / "arrays.npz", {"v": np.zeros(3)}), r"arrays.npz has no array 'w'"),
    ],
)
def test_each_kind_of_damage_names_the_file(tmp_path, damage, pattern):
    newest = _two_steps(tmp_path)
    damage(newest)
    with pytest.raises(ckpt.CheckpointCorruptError, match=pattern):
        ckpt.load_meta(newest)
        ckpt.load(newest, {"w": jnp.zeros(3)})
    assert ckpt.restore_latest(tmp_path, {"w": jnp.zeros(3)})[1].step == 10


def test_every_step_corrupt_raises_rather_than_starting_over(tmp_path):
    newest = _two_steps(tmp_path)
    for d in (newest, ckpt.step_dir(tmp_path, 10)):
        (d / "arrays.npz").write_bytes(b"PK")
    with pytest.raises(ckpt.CheckpointCorruptError, match="every checkpoint"):
        ckpt.restore_latest(tmp_path, {"w": jnp.zeros(3)})


def test_restore_latest_checks_meta_before_the_arrays(tmp_path):
    _two_steps(tmp_path)
    seen = []

    def check(meta):
        seen.append(meta.step)
        raise ValueError("config changed")

    with pytest.raises(ValueError, match="config changed"):
        ckpt.restore_latest(tmp_path, {"wrong": jnp.zeros(1)}, check=check)  # no array mismatch first
    assert seen == [20]


# ------------------------------------------------------------------ run lock, leftovers, config drift
def test_run_lock_refuses_a_second_holder_and_releases(tmp_path):
    run = tmp_path / "run"
    with ckpt.RunLock(run) as held:
        assert json.loads(held.path.read_text())["pid"] == os.getpid()
        with pytest.raises(
            ckpt.RunDirLockedError, match=rf"pid {os.getpid()}@{socket.gethostname()} since .*\.lock"
        ):
            ckpt.RunLock(run).acquire()
        ckpt.prepare_run_dir(run)  # the lock file alone does not make the directory taken
    assert not (run / ".lock").exists()
    with pytest.raises(RuntimeError, match="boom"), ckpt.RunLock(run):
        raise RuntimeError("boom")
    ckpt.RunLock(run).acquire().release()  # released on the exception too


LOCK_SCRIPT = """
import sys, time
from fpjax import checkpoint as ckpt
lock = ckpt.RunLock(sys.argv[1]).acquire()
print("held", flush=True)
time.sleep(60)
"""


def test_run_lock_across_processes_and_after_kill_9(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", LOCK_SCRIPT, str(tmp_path)], cwd=REPO,
                            stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert proc.stdout.readline().strip() == "held"
        with pytest.raises(ckpt.RunDirLockedError, match=f"pid {proc.pid}@"):
            ckpt.RunLock(tmp_path).acquire()
    finally:
        proc.kill()
        proc.wait()
    (tmp_path / "ckpt" / ".tmp-step_00000060-123-abcd").mkdir(parents=True)
    with ckpt.RunLock(tmp_path):  # the dead holder's lock file is left, its lock is not
        assert not list((tmp_path / "ckpt").iterdir())  # a killed save's leftover is swept


def test_prepare_run_dir_names_the_flags(tmp_path):
    ckpt.save(tmp_path, 1, {"w": jnp.ones(1)})
    with pytest.raises(FileExistsError, match=r"--wam\.loop\.resume=true .*--wam\.loop\.overwrite=true"):
        ckpt.prepare_run_dir(tmp_path, flag_prefix="wam.loop.")


def test_config_changes_lists_dotted_paths(tmp_path):
    @dataclasses.dataclass(frozen=True)
    class Loop:
        steps: int = 10
        batch_size: int = 8

    @dataclasses.dataclass(frozen=True)
    class Cfg:
        loop: Loop = Loop()
        paths: tuple = ("a", "b")
        lr: float = float("nan")

    ckpt.save(tmp_path, 1, {"w": jnp.ones(1)}, config=Cfg())
    saved = ckpt.load_meta(ckpt.step_dir(tmp_path, 1)).config  # tuples come back as lists
    assert ckpt.config_changes(saved, dataclasses.asdict(Cfg())) == []
    new = dataclasses.asdict(Cfg(loop=Loop(steps=20, batch_size=16), paths=("a",)))
    new["extra"] = 1
    assert ckpt.config_changes(saved, new, allowed={"loop.steps"}) == [
        ("loop.batch_size", 8, 16),
        ("paths", ["a", "b"], ["a"]),
        ("extra", ckpt.ABSENT, 1),
    ]
