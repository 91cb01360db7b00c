"""Checkpoints: one directory per step, made visible by an atomic rename.

Layout of ``run_dir/ckpt/step_00001000/``:

- ``arrays.npz``: every leaf under its '/'-joined key path (``params/enc/w``, ``opt/mu/enc/w``),
  readable with ``np.load`` alone (``torch.from_numpy(np.load(f)[key])`` for torch). Dtypes
  numpy lacks (bfloat16) are stored as same-width unsigned ints; the manifest names the real one.
- ``manifest.json``: format, step and the tree structure (dict / list / tuple / namedtuple
  nodes, leaves with key, shape and dtype). Written last, so a directory without it is partial.
- ``config.json`` and ``extra.json``: the run config and free JSON state (sampler position,
  RNG keys); arrays inside them are tagged ``{"__ndarray__": ...}`` and come back as arrays.

A save is written to ``ckpt/.tmp-*`` and renamed into place, so a crash mid-save leaves the
previous checkpoint intact and no half-written step is ever listed. A file damaged later (a
truncated copy, a full disk) raises CheckpointCorruptError naming it; ``restore_latest`` then falls
back to the newest intact step.

One run per run directory: ``RunLock`` holds an exclusive ``flock`` on ``run_dir/.lock`` for the
whole run, and sweeps the temporaries of killed writers when taken.
"""

from __future__ import annotations

import dataclasses
import datetime
import fcntl
import json
import os
import re
import shutil
import socket
import sys
import uuid
import zipfile
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

PyTree = Any
CKPT_SUBDIR = "ckpt"
ARRAYS, MANIFEST, CONFIG, EXTRA = "arrays.npz", "manifest.json", "config.json", "extra.json"
FORMAT, VERSION = "fpjax-ckpt", 1
_STEP_RE = re.compile(r"^step_(\d{8,})$")
_TMP = ".tmp-"
LOCK_FILE = ".lock"


class CheckpointMismatchError(ValueError):
    """The template tree does not match the checkpoint's structure, shapes or dtypes."""


class CheckpointCorruptError(ValueError):
    """A checkpoint file is unreadable: truncated, garbled or missing."""


class RunDirLockedError(RuntimeError):
    """Another live process holds the run directory's lock."""


class Meta(NamedTuple):
    """What a checkpoint holds besides its arrays."""

    path: Path
    step: int
    config: dict
    extra: dict


# ------------------------------------------------------------------ tree <-> flat arrays
def _is_namedtuple(x) -> bool:
    return isinstance(x, tuple) and hasattr(type(x), "_fields")


def _is_prng_key(x) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _child_key(parts: tuple, name) -> tuple:
    name = str(name)
    if not name or "/" in name:
        raise ValueError(f"key {name!r} under {'/'.join(parts) or '<root>'!r} can't be stored")
    return (*parts, name)


def _flatten(tree, parts=()) -> tuple[dict, dict[str, np.ndarray]]:
    """(structure node, {key: array as stored}) for a tree of dicts, lists, tuples, arrays."""
    if tree is None:
        return {"type": "none"}, {}
    if isinstance(tree, dict) or _is_namedtuple(tree):
        items = tree.items() if isinstance(tree, dict) else zip(tree._fields, tree, strict=True)
    elif isinstance(tree, list | tuple):
        items = enumerate(tree)
    else:
        return _flatten_leaf(tree, "/".join(parts) or "_")
    children, arrays = {}, {}
    for name, child in items:
        children[str(name)], sub = _flatten(child, _child_key(parts, name))
        arrays.update(sub)
    if isinstance(tree, dict):
        return {"type": "dict", "children": children}, arrays
    if _is_namedtuple(tree):
        return {"type": "namedtuple", "name": type(tree).__name__, "children": children}, arrays
    kind = "list" if isinstance(tree, list) else "tuple"
    return {"type": kind, "children": list(children.values())}, arrays


def _flatten_leaf(leaf, key: str) -> tuple[dict, dict[str, np.ndarray]]:
    node = {"type": "array", "key": key}
    if _is_prng_key(leaf):
        node["prng_impl"] = str(jax.random.key_impl(leaf))
        leaf = jax.random.key_data(leaf)
    arr = np.asarray(jax.device_get(leaf))
    if arr.dtype.isbuiltin == 0 or arr.dtype.hasobject:
        raise TypeError(f"leaf {key!r} of type {type(leaf).__name__} is not an array")
    node.update(shape=list(arr.shape), dtype=jnp.dtype(arr.dtype).name)
    if arr.dtype.isbuiltin == 2:
        # ml_dtypes (bfloat16, float8): keep the bits, under a dtype every reader knows.
        node["stored_as"] = f"uint{arr.dtype.itemsize * 8}"
        arr = arr.view(node["stored_as"])
    return node, {key: arr}


def _shallow(t) -> dict:
    """A template value as a manifest node, children left out (for kinds and messages)."""
    if t is None:
        return {"type": "none"}
    if isinstance(t, dict):
        return {"type": "dict", "children": dict.fromkeys(map(str, t))}
    if _is_namedtuple(t):
        return {"type": "namedtuple", "name": type(t).__name__, "children": dict.fromkeys(t._fields)}
    if isinstance(t, list | tuple):
        return {"type": "list" if isinstance(t, list) else "tuple", "children": [None] * len(t)}
    return {"type": "array", "shape": list(np.shape(t))}


def _describe_node(node: dict) -> str:
    kind = node["type"]
    if kind == "array":
        return f"an array of shape {tuple(node['shape'])}"
    if kind == "none":
        return "None"
    if kind in ("dict", "namedtuple"):
        name = node.get("name", "dict")
        return f"a {name} with {'keys' if kind == 'dict' else 'fields'} {list(node['children'])}"
    return f"a {kind} of {len(node['children'])} items"


def _restore(t, node: dict, z, parts: tuple):
    key = "/".join(parts) or "<root>"
    kind = _shallow(t)["type"]
    if kind != node["type"] or (kind == "namedtuple" and node["name"] != type(t).__name__):
        raise CheckpointMismatchError(
            f"structure mismatch at key {key!r}: checkpoint has {_describe_node(node)}, "
            f"template has {_describe_node(_shallow(t))}"
        )
    if kind == "none":
        return None
    if kind == "array":
        return _restore_leaf(t, node, z, key)
    if kind == "dict":
        keys, values = list(t), list(t.values())
    else:  # namedtuple fields or list/tuple indices
        keys, values = list(getattr(t, "_fields", range(len(t)))), list(t)
    names = [str(k) for k in keys]
    stored = node["children"]
    if isinstance(stored, list):
        stored = {str(i): v for i, v in enumerate(stored)}
    out = []
    for name, value in zip(names, values, strict=True):
        if name not in stored:
            raise CheckpointMismatchError(
                f"key {'/'.join((*parts, name))!r} is in the template "
                f"({_describe_node(_shallow(value))}) but not in the checkpoint"
            )
        out.append(_restore(value, stored[name], z, (*parts, name)))
    unknown = [n for n in stored if n not in set(names)]
    if unknown:
        raise CheckpointMismatchError(
            f"key {'/'.join((*parts, unknown[0]))!r} is in the checkpoint "
            f"({_describe_node(stored[unknown[0]])}) but not in the template"
        )
    if kind == "dict":
        return type(t)(zip(keys, out, strict=True))
    return type(t)(*out) if kind == "namedtuple" else type(t)(out)


def _restore_leaf(t, node: dict, z, key: str):
    arr = z[node["key"]]
    if "stored_as" in node:
        arr = arr.view(jnp.dtype(node["dtype"]))
    if list(arr.shape) != node["shape"]:
        raise CheckpointCorruptError(
            f"{z.path}: array {key!r} has shape {arr.shape}, the manifest says {node['shape']}"
        )
    want_key = _is_prng_key(t)
    # eval_shape, so ShapeDtypeStruct templates of typed keys work too.
    t_shape = tuple(jax.eval_shape(jax.random.key_data, t).shape if want_key else np.shape(t))
    t_dtype = (
        "prng_key" if want_key else jnp.dtype(t.dtype if hasattr(t, "dtype") else np.result_type(t)).name
    )
    c_dtype = "prng_key" if "prng_impl" in node else node["dtype"]
    if t_shape != arr.shape or t_dtype != c_dtype:
        raise CheckpointMismatchError(
            f"mismatch at key {key!r}: checkpoint has shape {tuple(arr.shape)} {c_dtype}, "
            f"template has shape {t_shape} {t_dtype}"
        )
    if want_key:
        return jax.random.wrap_key_data(jnp.asarray(arr), impl=node["prng_impl"])
    # numpy stays numpy, and so does a dtype JAX would silently narrow (int64 without x64).
    if isinstance(t, np.ndarray | np.generic) or jax.dtypes.canonicalize_dtype(arr.dtype) != arr.dtype:
        return arr
    sharding = getattr(t, "sharding", None)
    return jax.device_put(arr, sharding) if sharding is not None else jnp.asarray(arr)


# ------------------------------------------------------------------ JSON with arrays
def _to_json(x):
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return _to_json(dataclasses.asdict(x))
    if isinstance(x, dict):
        return {str(k): _to_json(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_to_json(v) for v in x]
    if _is_prng_key(x):
        impl = str(jax.random.key_impl(x))
        return {"__prng_key__": {"impl": impl, "data": _to_json(jax.random.key_data(x))}}
    if isinstance(x, np.ndarray | jax.Array):
        arr = np.asarray(x)
        data = arr.astype(np.float64) if arr.dtype.isbuiltin == 2 else arr  # bfloat16 etc.
        return {"__ndarray__": {"dtype": arr.dtype.name, "shape": arr.shape, "data": data.tolist()}}
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    return x


def _from_json_hook(d: dict):
    if "__ndarray__" in d:
        a = d["__ndarray__"]
        return np.asarray(a["data"], dtype=jnp.dtype(a["dtype"])).reshape(a["shape"])
    if "__prng_key__" in d:
        k = d["__prng_key__"]
        return jax.random.wrap_key_data(jnp.asarray(k["data"]), impl=k["impl"])
    return d


# ------------------------------------------------------------------ files
def _write_arrays(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write an .npz by hand: np.savez would swallow a leaf named like one of its kwargs."""
    with open(path, "wb") as f:
        with zipfile.ZipFile(f, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
            for key, arr in arrays.items():
                with zf.open(key + ".npy", "w", force_zip64=True) as member:
                    # ascontiguousarray would turn a 0-d leaf into shape (1,)
                    np.lib.format.write_array(member, np.require(arr, requirements="C"), allow_pickle=False)
        f.flush()
        os.fsync(f.fileno())


def _write_json(path: Path, obj) -> None:
    with open(path, "w") as f:
        json.dump(obj, f, indent=1)
        f.flush()
        os.fsync(f.fileno())


def _read_json(path: Path):
    try:
        with open(path) as f:
            return json.load(f, object_hook=_from_json_hook)
    except FileNotFoundError:
        raise CheckpointCorruptError(f"{path} is missing") from None
    except (ValueError, KeyError, TypeError) as err:  # JSONDecodeError, bad UTF-8, a garbled array tag
        raise CheckpointCorruptError(f"{path} is corrupt ({type(err).__name__}: {err})") from None


class _Arrays:
    """The members of an open arrays.npz by key; an unreadable one raises CheckpointCorruptError."""

    def __init__(self, path: Path, npz):
        self.path, self._npz = path, npz

    def __getitem__(self, key: str) -> np.ndarray:
        try:
            return self._npz[key]
        except KeyError:
            raise CheckpointCorruptError(f"{self.path} has no array {key!r}") from None
        except (zipfile.BadZipFile, EOFError, ValueError, OSError) as err:  # bad CRC, short member
            raise CheckpointCorruptError(
                f"{self.path}: array {key!r} is unreadable ({type(err).__name__}: {err})"
            ) from None


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _remove(path: Path) -> None:
    """Rename out of sight first, so a crash mid-delete never leaves a partial valid-looking step."""
    hidden = path.with_name(f"{_TMP}del-{path.name}-{uuid.uuid4().hex[:8]}")
    os.rename(path, hidden)
    shutil.rmtree(hidden)


# ------------------------------------------------------------------ public API
def step_dir(run_dir, step: int) -> Path:
    return Path(run_dir) / CKPT_SUBDIR / f"step_{int(step):08d}"


def list_steps(run_dir) -> list[int]:
    """Steps of complete checkpoints, ascending; temporary and partial directories are ignored."""
    root = Path(run_dir) / CKPT_SUBDIR
    if not root.is_dir():
        return []
    steps = []
    for d in root.iterdir():
        m = _STEP_RE.match(d.name)
        if m and (d / MANIFEST).is_file():
            steps.append(int(m.group(1)))
    return sorted(steps)


def latest_step(run_dir) -> int | None:
    steps = list_steps(run_dir)
    return steps[-1] if steps else None


def save(run_dir, step: int, tree: PyTree, *, config=None, extra=None, keep: int | None = 3) -> Path:
    """Write ``tree`` (e.g. ``{"params": p, "opt": state}``) as step ``step``; keep the last
    ``keep`` checkpoints (None keeps all). Returns the step directory. One writer per run dir:
    a save sweeps the ``.tmp-*`` leftovers of earlier, killed saves."""
    if int(step) < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    if keep is not None and keep < 1:
        raise ValueError(f"keep must be >= 1 or None, got {keep}")
    structure, arrays = _flatten(tree)  # fails on a bad tree before anything touches the disk
    config_json, extra_json = _to_json(config or {}), _to_json(extra or {})
    manifest = {"format": FORMAT, "version": VERSION, "step": int(step), "tree": structure}
    final = step_dir(run_dir, step)
    root = final.parent
    root.mkdir(parents=True, exist_ok=True)
    tmp = root / f"{_TMP}{final.name}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        _write_arrays(tmp / ARRAYS, arrays)
        _write_json(tmp / CONFIG, config_json)
        _write_json(tmp / EXTRA, extra_json)
        _write_json(tmp / MANIFEST, manifest)
        _fsync_dir(tmp)
        if final.exists():  # re-saving a step after a resume: replace it
            _remove(final)
        os.rename(tmp, final)
        _fsync_dir(root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    for d in root.iterdir():  # leftovers of saves killed before they could clean up
        if d.name.startswith(_TMP) and d.is_dir():
            shutil.rmtree(d, ignore_errors=True)
    if keep is not None:
        # Steps past this one (a newer step found corrupt on resume, replaced once the run gets there)
        # neither count nor go: counting them would prune the intact steps, this one included.
        for old in [s for s in list_steps(run_dir) if s <= int(step)][:-keep]:
            _remove(step_dir(run_dir, old))
    return final


def _read_manifest(path: Path) -> dict:
    if not (path / MANIFEST).is_file():
        raise FileNotFoundError(f"{path} is not a complete checkpoint (no {MANIFEST})")
    manifest = _read_json(path / MANIFEST)
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ValueError(f"{path} is not a {FORMAT} checkpoint")
    if manifest.get("version") != VERSION:
        raise ValueError(f"{path} is a {FORMAT} v{manifest.get('version')} checkpoint, not v{VERSION}")
    if not isinstance(manifest.get("step"), int) or not isinstance(manifest.get("tree"), dict):
        raise CheckpointCorruptError(f"{path / MANIFEST} is corrupt: no step or tree")
    return manifest


def load_meta(path) -> Meta:
    """Step, config and extra state of the checkpoint directory ``path``."""
    path = Path(path)
    step = _read_manifest(path)["step"]
    return Meta(path, step, _read_json(path / CONFIG), _read_json(path / EXTRA))


def load(path, target_tree: PyTree) -> PyTree:
    """Arrays of checkpoint ``path`` in the structure of ``target_tree`` (arrays or
    ShapeDtypeStructs). Raises CheckpointMismatchError naming the first differing key, and
    CheckpointCorruptError naming the damaged file."""
    path = Path(path)
    manifest = _read_manifest(path)
    arrays = path / ARRAYS
    try:
        f = open(arrays, "rb")
    except FileNotFoundError:
        raise CheckpointCorruptError(f"{arrays} is missing") from None
    with f:
        try:
            npz = np.load(f, allow_pickle=False)
        except (zipfile.BadZipFile, EOFError, ValueError, OSError) as err:
            raise CheckpointCorruptError(
                f"{arrays} is corrupt, truncated or not an npz ({type(err).__name__}: {err})"
            ) from None
        with npz:
            return _restore(target_tree, manifest["tree"], _Arrays(arrays, npz), ())


def restore_latest(run_dir, target_tree: PyTree, check=None) -> tuple[PyTree, Meta] | None:
    """(tree, meta) of the newest intact checkpoint, or None when there is none.

    A corrupt step is reported on stderr and the next older one tried; when every step is corrupt,
    CheckpointCorruptError. ``check(meta)`` runs before any arrays are read, so a caller can refuse
    on the config before a changed model shows up as an array mismatch."""
    corrupt = []
    for step in reversed(list_steps(run_dir)):
        path = step_dir(run_dir, step)
        try:
            meta = load_meta(path)
            if check is not None:
                check(meta)
            tree = load(path, target_tree)
        except CheckpointCorruptError as err:
            print(f"checkpoint step {step} in {path} is corrupt, skipped: {err}", file=sys.stderr)
            corrupt.append(f"step {step}: {err}")
            continue
        if corrupt:
            print(f"resuming from step {step} ({path}), the newest intact checkpoint", file=sys.stderr)
        return tree, meta
    if corrupt:
        raise CheckpointCorruptError(
            f"every checkpoint in {Path(run_dir) / CKPT_SUBDIR} is corrupt: {corrupt}"
        )
    return None


def _rm(path: Path) -> None:
    """Delete a file or tree; one already gone (another process of the run was first) is fine."""
    try:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()
    except FileNotFoundError:
        pass


def _run_files(path: Path) -> list[Path]:
    """What a run directory holds besides the lock file (which the lock's holder keeps open)."""
    return [p for p in path.iterdir() if p.name != LOCK_FILE]


def _check_is_dir(path: Path) -> None:
    if path.exists() and not path.is_dir():
        raise FileExistsError(f"run directory {path} exists and is not a directory")


def prepare_run_dir(path, resume: bool = False, overwrite: bool = False, flag_prefix: str = "loop.") -> Path:
    """Create the run directory; an existing non-empty one needs ``resume`` or ``overwrite``.

    ``flag_prefix`` is the command-line section of those two fields (``wam.loop.`` for train.phase2),
    so the refusal names the flag to type."""
    if resume and overwrite:
        raise ValueError("pass at most one of resume and overwrite")
    path = Path(path)
    _check_is_dir(path)
    if path.is_dir() and _run_files(path):
        if resume:
            return path
        if not overwrite:
            last = latest_step(path)
            what = f"latest checkpoint: step {last}" if last is not None else "no checkpoints"
            raise FileExistsError(
                f"run directory {path} already exists ({what}); resume it with --{flag_prefix}resume=true "
                f"or delete it and start over with --{flag_prefix}overwrite=true"
            )
        resolved = path.resolve()
        # overwrite deletes a whole tree: never one that is clearly not a run directory.
        if resolved in (Path(resolved.anchor), Path.home().resolve(), Path.cwd().resolve()):
            raise ValueError(f"refusing to overwrite {resolved}")
        if (resolved / ".git").exists():
            raise ValueError(f"refusing to overwrite {resolved}: it is a git checkout")
        for p in _run_files(path):  # not the lock: this run holds it
            _rm(p)
    path.mkdir(parents=True, exist_ok=True)
    return path


# ------------------------------------------------------------------ one run per directory
def remove_checkpoint_temps(run_dir) -> list[Path]:
    """Remove every ``ckpt/.tmp-*`` (saves and deletes cut short). Only for the run lock's holder:
    it is the one writer, so none of them is in progress."""
    root = Path(run_dir) / CKPT_SUBDIR
    removed = [p for p in (root.iterdir() if root.is_dir() else []) if p.name.startswith(_TMP)]
    for p in removed:
        _rm(p)
    return removed


def _holder(fd: int) -> str:
    try:
        info = json.loads(os.pread(fd, 4096, 0) or b"null")
        return f"pid {info['pid']}@{info['host']} since {info['since']}"
    except (ValueError, TypeError, KeyError):
        return "a process that has not written its name yet"


class RunLock:
    """An exclusive, non-blocking ``flock`` on ``run_dir/.lock`` for the whole of a run (a context
    manager). A second run on the directory is refused at once, naming the holder. The kernel drops
    the lock when its holder dies, however it dies, so a leftover lock file never blocks a run.
    Taking it removes the checkpoint temporaries that killed writers left."""

    def __init__(self, run_dir):
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_FILE
        self._fd = None

    def acquire(self) -> RunLock:
        if self._fd is not None:
            raise RuntimeError(f"{self.path} is already held by this RunLock")
        _check_is_dir(self.run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        while self._fd is None:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _holder(fd)
                os.close(fd)
                raise RunDirLockedError(
                    f"run directory {self.run_dir} is in use by {holder} (lock file {self.path}); "
                    "wait for that run to end, or train in another run_dir"
                ) from None
            if self._same_file(fd):
                self._fd = fd
            else:  # locked a file its holder unlinked on release: it guards nothing, take the new one
                os.close(fd)
        try:
            since = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
            holder = {"pid": os.getpid(), "host": socket.gethostname(), "since": since}
            os.ftruncate(self._fd, 0)
            os.pwrite(self._fd, json.dumps(holder).encode(), 0)
            remove_checkpoint_temps(self.run_dir)
        except BaseException:
            self.release()
            raise
        return self

    def _same_file(self, fd: int) -> bool:
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            return False
        own = os.fstat(fd)
        return (st.st_dev, st.st_ino) == (own.st_dev, own.st_ino)

    def release(self) -> None:
        if self._fd is None:
            return
        # Unlink while still holding it: a waiter that opened this file sees it gone and retries.
        self.path.unlink(missing_ok=True)
        fcntl.flock(self._fd, fcntl.LOCK_UN)
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


# ------------------------------------------------------------------ config drift on resume
ABSENT = "<absent>"


def _plain(x):
    """JSON form, so a config in memory (tuples, arrays) compares equal to its saved copy."""
    return json.loads(json.dumps(_to_json(x)))


def _diff(old, new, parts: tuple, out: list) -> None:
    if isinstance(old, dict) and isinstance(new, dict):
        for k in {**old, **new}:
            _diff(old.get(k, ABSENT), new.get(k, ABSENT), (*parts, str(k)), out)
    elif not (old == new or (old != old and new != new)):  # NaN equals NaN here
        out.append((".".join(parts), old, new))


def config_changes(saved, current, allowed=frozenset()) -> list[tuple[str, Any, Any]]:
    """(dotted path, saved value, current value) of every differing field of two configs (dicts or
    dataclasses), fields in ``allowed`` left out; a field one side lacks has the value ABSENT there."""
    out = []
    _diff(_plain(saved), _plain(current), (), out)
    return [c for c in out if c[0] not in allowed]
