"""The three-level data pyramid (paper Sec. III-D), read from MCAP, for training.

Sources are our simulation shards (fpjax.base.mcap_shards) and recorded ROS 2 bags (train.rosbag), each
tagged with a pyramid level (0 sim, 1 photoreal, 2 real). Every file is decoded once into a cache
entry of .npy arrays (unique depth frames, per-sample frame indices, the other DESIGN fields), keyed
by the file's absolute path, size and mtime plus the reader config, built under a temp name and
renamed into place; later runs memory-map it. Batches are gathered with numpy fancy indexing (one
vectorized gather per file a batch touches, never a per-sample loop).

Sampling: step `k` draws its global batch from `default_rng([seed, k])`: each row picks a level with
probability `level_weights` (renormalized over levels that have data), then a uniform training row of
that level, with replacement. A batch is a pure function of (seed, step), so a resumed run sees exactly
the data order it would have seen, and `batch_at(step)` returns this process's slice of it.

Validation split: whole worlds (`world_id`; a world's episodes with it) are held out, those whose
hash falls below `val_frac`, so training and validation share no world, episode or frame. Training
batches never draw a validation row; `val_batch(i)` walks the validation rows in a fixed order.

Bad files (truncated/corrupt MCAP, missing topic, wrong encoding or size, a non-finite value or a
negative depth: mcap_shards.value_problem) raise a DataError naming the file and topic while the index
is built, before training starts; with `skip_bad` they are skipped with a warning and listed in
`bad_files` (`skipped_files` for a run's summary.json), so nothing can fail in the middle of an epoch.

A cache entry's fault is never its file's: `complete.json` records each array's digest (`npy_digest`:
header, size and a hash of strided blocks), checked on every load; an entry that fails it is rebuilt
from its file with a note on stderr, and a cache that cannot be written raises CacheError, which
`skip_bad` does not skip. Temporaries of killed writers (their pid gone) are removed on start.
"""

from __future__ import annotations

import errno
import glob
import hashlib
import json
import math
import os
import queue
import re
import resource
import shutil
import sys
import threading
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from fpjax.base.mcap_shards import SAMPLE_SPEC, ShardError, read_shard_frames, value_problem
from fpjax.base.stale import HOST, remove_stale_temps
from train.rosbag import BagConfig, DataError, read_bag

__all__ = ["BagConfig", "CacheError", "DataError", "PyramidConfig", "PyramidDataset", "Prefetcher", "Source"]

CACHE_VERSION = "3"  # 2: only files whose values value_problem passes; 3: float16 frames
# Frames are cached as float16: half the disk and page cache of float32 (17 flight-h of base data
# is 31 GB in float32), at most 4 mm of rounding within the camera's 6 m range.
FRAME_DTYPE = np.float16
NUM_LEVELS = 3
_FIELDS = [k for k in SAMPLE_SPEC if k != "depth"]
_ARRAYS = ["frames", "depth_idx", *_FIELDS]  # the .npy files of a cache entry
# Temp names carry host and pid so that a later start can tell a dead writer's leftovers apart
# from a live one's, also where several hosts share the cache directory.
_ENTRY_TMP = re.compile(r"^[0-9a-f]{24}\.tmp-(?:(?P<host>.+)-)?(?P<pid>\d+)-\d+$")
_HASH_BLOCK, _HASH_BLOCKS = 1 << 16, 32  # at most 2 MiB read per array, however large
_FULL_DISK = {errno.ENOSPC, errno.EDQUOT, errno.EROFS}


class CacheError(RuntimeError):
    """The cache, not the input, is at fault (unwritable, or corrupt again right after a rebuild)."""


@dataclass(frozen=True)
class Source:
    """Files of one kind at one level: paths are files, directories (their *.mcap) or globs."""

    paths: tuple[str, ...]
    level: int
    kind: str = "shard"  # "shard" (fpjax.base.mcap_shards) | "bag" (ROS 2 recording)
    bag: BagConfig = field(default_factory=BagConfig)

    def __post_init__(self):
        if isinstance(self.paths, str):  # a bare string would be read as a tuple of characters
            object.__setattr__(self, "paths", (self.paths,))


@dataclass(frozen=True)
class PyramidConfig:
    sources: tuple[Source, ...] = ()
    # Default mix: the paper's hours per level (16 h sim, 8 h photoreal, 2 h real).
    level_weights: tuple[float, float, float] = (16 / 26, 8 / 26, 2 / 26)
    cache_dir: str = "data/cache"
    seed: int = 0
    skip_bad: bool = False
    prefetch: int = 2
    val_frac: float = 0.0  # fraction of worlds held out for validation (at least one when > 0)

    def __post_init__(self):
        if not 0.0 <= self.val_frac < 1.0:
            raise ValueError(f"val_frac={self.val_frac!r} must be in [0, 1)")


def world_hash(world_id: np.ndarray) -> np.ndarray:
    """A uniform number in [0, 1) per world id (splitmix64): the validation split's coin, stable
    across runs, file orders and machines."""
    z = np.asarray(world_id).astype(np.uint64) + np.uint64(0x9E3779B97F4A7C15)
    with np.errstate(over="ignore"):
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def validation_worlds(world_id: np.ndarray, val_frac: float) -> np.ndarray:
    """The world ids held out: hash below val_frac; with val_frac > 0 at least one world, and never
    every world (one with the largest hash stays for training)."""
    worlds = np.unique(world_id)
    if val_frac <= 0 or len(worlds) < 2:
        return worlds[:0]
    u = world_hash(worlds)
    held = u < val_frac
    if not held.any():
        held[np.argmin(u)] = True
    if held.all():
        held[np.argmax(u)] = False
    return worlds[held]


def _resolve(source: Source) -> list[str]:
    out = []
    for p in source.paths:
        if os.path.isdir(p):
            out += sorted(glob.glob(os.path.join(glob.escape(p), "*.mcap")))
        elif os.path.isfile(p):
            out.append(p)
        else:
            out += sorted(glob.glob(p)) or [p]  # a missing path fails (or is skipped) on read
    return out


def _cache_key(path: str, source: Source) -> str:
    st = os.stat(path)
    reader = repr(source.bag) if source.kind == "bag" else "shard"
    ident = [CACHE_VERSION, os.path.abspath(path), st.st_size, st.st_mtime_ns, source.level, reader]
    return hashlib.sha1(json.dumps(ident).encode()).hexdigest()[:24]


def _npy_layout(path: str) -> tuple[tuple, np.dtype, int]:
    """(shape, dtype, data offset) from a .npy header; ValueError if it is none."""
    with open(path, "rb") as f:
        major, _ = np.lib.format.read_magic(f)
        read = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
        shape, _, dtype = read(f)
        return shape, dtype, f.tell()


def _block_offsets(size: int) -> list[int]:
    if size <= _HASH_BLOCK * _HASH_BLOCKS:
        return list(range(0, size, _HASH_BLOCK))
    return np.linspace(0, size - _HASH_BLOCK, _HASH_BLOCKS).astype(np.int64).tolist()


def npy_digest(path: str) -> dict:
    """Identity of a complete .npy, cheap for a large memory-mapped one: its shape, dtype, size and a
    hash of the whole file up to 2 MiB, else of 32 strided 64 KiB blocks (first and last included)."""
    shape, dtype, _ = _npy_layout(path)
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        for off in _block_offsets(size):
            f.seek(off)
            h.update(f.read(_HASH_BLOCK))
    return {"shape": list(shape), "dtype": dtype.str, "bytes": size, "blake2b": h.hexdigest()}


def npy_problem(path: str, want: dict | None = None) -> str | None:
    """Why `path` is not a complete .npy (with the digest `want`, if given), or None. Names the file."""
    try:
        shape, dtype, offset = _npy_layout(path)
        size = os.path.getsize(path)
    except (OSError, ValueError) as e:
        return f"{path}: no readable .npy header ({type(e).__name__}: {e})"
    need = offset + math.prod(shape) * dtype.itemsize
    if size != need:
        return f"{path}: {size} bytes, its header ({shape}, {dtype}) needs {need}"
    if want is not None:
        got = npy_digest(path)
        if got != want:
            keys = [k for k in sorted(set(got) | set(want)) if got.get(k) != want.get(k)]
            return f"{path}: {', '.join(keys)} differ from the digest recorded when it was written"
    return None


def _tmp_name(final: str) -> str:
    return f"{final}.tmp-{HOST}-{os.getpid()}-{threading.get_ident()}"


def _disk_full(e: BaseException | None) -> bool:
    """Whether `e` (or what caused it) is the cache's disk refusing a write, not a fault of the input."""
    for _ in range(8):  # the cause chain is short; bounded in case it loops
        if e is None:
            return False
        if isinstance(e, OSError) and e.errno in _FULL_DISK:
            return True
        e = e.__cause__ or e.__context__
    return False


def _build_entry(path: str, source: Source, out_dir: str):
    frames_path = os.path.join(out_dir, "frames.npy")
    if source.kind == "shard":
        frames, depth_idx, fields = read_shard_frames(path)
        np.save(frames_path, frames.astype(FRAME_DTYPE))
        if np.any(fields["level"] != source.level):
            raise DataError(f"{path}: holds level {np.unique(fields['level'])}, source says {source.level}")
    elif source.kind == "bag":
        frames, depth_idx, fields = read_bag(path, source.bag, source.level, frames_path, FRAME_DTYPE)
        for arrays, row in [({"depth": frames}, "frame"), (fields, "sample")]:
            problem = value_problem(arrays, row)  # odometry with NaN poisons every batch that draws it
            if problem:
                raise DataError(f"{path}: {problem}")
    else:
        raise ValueError(f"source kind must be 'shard' or 'bag', got {source.kind!r}")
    np.save(os.path.join(out_dir, "depth_idx.npy"), depth_idx)
    for key in _FIELDS:
        np.save(os.path.join(out_dir, f"{key}.npy"), fields[key])
    digests = {f"{k}.npy": npy_digest(os.path.join(out_dir, f"{k}.npy")) for k in _ARRAYS}
    with open(os.path.join(out_dir, "complete.json"), "w") as f:
        json.dump({"path": os.path.abspath(path), "samples": len(depth_idx), "files": digests}, f)


def _build_into(final: str, path: str, source: Source):
    """Build the entry of `path` under a temp name and rename it to `final` (or keep a rival's)."""
    shutil.rmtree(final, ignore_errors=True)  # a copied or foreign partial entry
    tmp = _tmp_name(final)
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        os.makedirs(tmp)
    except OSError as e:
        raise CacheError(f"cannot create the cache entry {tmp} for {path}: {e}") from e
    try:
        _build_entry(path, source, tmp)
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)
        if _disk_full(e):
            raise CacheError(f"cannot write the cache entry {tmp} for {path}: {e}") from e
        raise
    try:
        os.replace(tmp, final)
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)
        if not os.path.exists(os.path.join(final, "complete.json")):
            raise
        # else another process built the same entry first; use theirs


def _open_entry(final: str):
    """-> (arrays, None), or (None, why the entry at `final` is unusable, naming the cache file)."""
    marker = os.path.join(final, "complete.json")
    try:
        with open(marker) as f:
            digests = json.load(f).get("files", {})  # entries of older versions have none
    except (OSError, ValueError, AttributeError) as e:
        return None, f"{marker}: {type(e).__name__}: {e}"
    for k in _ARRAYS:
        why = npy_problem(os.path.join(final, f"{k}.npy"), digests.get(f"{k}.npy"))
        if why:
            return None, why
    try:  # only the frames are memory-mapped; the small per-sample arrays are concatenated into RAM
        out = {k: np.load(os.path.join(final, f"{k}.npy")) for k in ["depth_idx", *_FIELDS]}
        out["frames"] = np.load(os.path.join(final, "frames.npy"), mmap_mode="r")
    except (OSError, ValueError) as e:
        return None, f"{final}: {type(e).__name__}: {e}"
    idx, n = out["depth_idx"], len(out["depth_idx"])
    short = [k for k in _FIELDS if len(out[k]) != n]
    if short or idx.ndim != 2 or (n and not 0 <= idx.min() <= idx.max() < len(out["frames"])):
        return None, f"{final}: its arrays disagree (rows of {short or 'depth_idx'} vs the frames)"
    return out, None


def _discard(final: str):
    """Move a bad entry aside in one rename (no reader sees it half deleted), then delete it."""
    trash = _tmp_name(final)
    try:
        os.replace(final, trash)
    except FileNotFoundError:
        return  # another process discarded it first
    shutil.rmtree(trash, ignore_errors=True)


def load_entry(path: str, source: Source, cache_dir: str) -> dict[str, np.ndarray]:
    """Memory-mapped cache entry of one file, built first if missing or stale, rebuilt if corrupt."""
    try:
        final = os.path.join(cache_dir, _cache_key(path, source))
    except OSError as e:
        raise DataError(f"{path}: cannot stat ({e})") from e
    marker = os.path.join(final, "complete.json")
    if os.path.exists(marker):
        entry, why = _open_entry(final)
        if entry is not None:
            return entry
        print(f"data cache: {why}; the cache is at fault, not {path}: rebuilding its entry", file=sys.stderr)
        _discard(final)
    if not os.path.exists(marker):  # (a rival process may have rebuilt it meanwhile)
        _build_into(final, path, source)
    entry, why = _open_entry(final)
    if entry is None:
        raise CacheError(f"cache entry {final} of {path} is unusable right after its build: {why}")
    return entry


def _open_cache(cfg: PyramidConfig) -> list[tuple[str, Source]]:
    """Create the cache directory, clear dead writers' temps, and list (file, source) of every input."""
    os.makedirs(cfg.cache_dir, exist_ok=True)
    remove_stale_temps(cfg.cache_dir, _ENTRY_TMP)
    return [(path, source) for source in cfg.sources for path in _resolve(source)]


def _build_one(path: str, source: Source, cache_dir: str) -> str | None:
    """A worker of prebuild_entries: None, or why `path` could not be built (told again by the dataset)."""
    try:
        load_entry(path, source, cache_dir)
    except CacheError:
        raise
    except Exception as e:
        return f"{type(e).__name__}: {e}"
    return None


def prebuild_entries(cfg: PyramidConfig, workers: int) -> dict:
    """Build the missing cache entries of every input file of `cfg` in `workers` processes at once.

    Decoding a shard is one core's work (the MCAP reader, zstd, the float16 cast), so the 17 flight-hours
    of the GPU recipe's base data decode about `workers` times faster than PyramidDataset's one file
    after the other. Entries are written as load_entry writes them (temp directory, then rename), so
    the dataset opened afterwards finds them built; a file that fails here is left to the dataset,
    which raises or skips it (skip_bad) with the same message."""
    import concurrent.futures
    import multiprocessing

    files = _open_cache(cfg)
    todo = []
    for path, source in files:
        try:
            final = os.path.join(cfg.cache_dir, _cache_key(path, source))
        except OSError:
            continue  # the dataset names the file it cannot stat
        if not os.path.exists(os.path.join(final, "complete.json")):
            todo.append((path, source))
    failed = {}
    if todo and workers > 1:
        # spawn, not fork: the parent may hold JAX's threads
        ctx = multiprocessing.get_context("spawn")
        n = min(workers, len(todo))
        with concurrent.futures.ProcessPoolExecutor(n, mp_context=ctx) as pool:
            jobs = {pool.submit(_build_one, path, source, cfg.cache_dir): path for path, source in todo}
            for job in concurrent.futures.as_completed(jobs):
                why = job.result()  # a CacheError re-raises here: the cache's fault stops the stage
                if why:
                    failed[jobs[job]] = why
    else:
        for path, source in todo:
            why = _build_one(path, source, cfg.cache_dir)
            if why:
                failed[path] = why
    return {"files": len(files), "built": len(todo) - len(failed), "failed": failed}


def _allow_open_files(n: int):
    """Each memory map holds a file descriptor; lift the soft limit (up to the hard one) to fit n."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = n + 256
    if soft != resource.RLIM_INFINITY and soft < want:
        new = want if hard == resource.RLIM_INFINITY else min(want, hard)
        resource.setrlimit(resource.RLIMIT_NOFILE, (new, hard))


class PyramidDataset:
    """All sources of a PyramidConfig, indexed once; `batch_at(step)` gives this process's rows."""

    def __init__(self, cfg: PyramidConfig, batch_size: int, process_index=0, process_count=1):
        if batch_size % process_count:
            raise ValueError(f"batch_size {batch_size} not divisible by {process_count} processes")
        self.cfg, self.batch_size = cfg, batch_size
        self.process_index, self.process_count = process_index, process_count
        self.bad_files: list[tuple[str, str]] = []
        entries, paths = [], []
        files = _open_cache(cfg)
        _allow_open_files(len(files))
        for path, source in files:
            try:
                entries.append(load_entry(path, source, cfg.cache_dir))
                paths.append(path)
            except CacheError:
                raise  # the cache's fault is never a reason to skip its (intact) input
            except Exception as e:
                known = isinstance(e, DataError | ShardError)  # these already name file and topic
                err = e if known else DataError(f"{path}: {type(e).__name__}: {e}")
                if not cfg.skip_bad:
                    if known:
                        raise
                    raise err from e
                warnings.warn(f"skipping bad input: {err}", stacklevel=2)
                self.bad_files.append((path, str(err)))
        self.paths = paths
        if not entries:
            raise DataError(f"no readable samples in {[s.paths for s in cfg.sources]}")
        self._frames = [e["frames"] for e in entries]
        sizes = np.array([len(e["depth_idx"]) for e in entries])
        self.file_of_row = np.repeat(np.arange(len(entries)), sizes)
        self._depth_idx = np.concatenate([e["depth_idx"] for e in entries])
        self._fields = {k: np.concatenate([e[k] for e in entries]) for k in _FIELDS}
        level = self._fields["level"].astype(np.int64)
        if level.min() < 0 or level.max() >= NUM_LEVELS:
            raise DataError(f"levels {np.unique(level)} outside 0..{NUM_LEVELS - 1}")
        world = self._fields["world_id"]
        self.val_worlds = validation_worlds(world, cfg.val_frac)
        is_val = np.isin(world, self.val_worlds)
        order = np.lexsort((np.arange(len(world)), world_hash(world)))
        self.val_rows = order[is_val[order]]  # grouped by world, in the hash's order
        train_rows = np.flatnonzero(~is_val)
        self._rows_by_level = train_rows[np.argsort(level[train_rows], kind="stable")]
        self.level_counts = np.bincount(level[train_rows], minlength=NUM_LEVELS)
        self._level_start = np.concatenate([[0], np.cumsum(self.level_counts)[:-1]])
        w = np.asarray(cfg.level_weights, np.float64)
        if w.shape != (NUM_LEVELS,) or np.any(w < 0):
            raise ValueError(f"level_weights must be {NUM_LEVELS} non-negative numbers, got {w}")
        if np.any((w > 0) & (self.level_counts == 0)):
            empty = np.flatnonzero((w > 0) & (self.level_counts == 0)).tolist()
            warnings.warn(f"levels {empty} have weight but no data; renormalizing", stacklevel=2)
        w = np.where(self.level_counts > 0, w, 0.0)
        if w.sum() <= 0:
            raise ValueError("no level with data has a positive weight")
        self.level_probs = w / w.sum()

    def __len__(self) -> int:
        return len(self._depth_idx)

    @property
    def skipped_files(self) -> list[dict[str, str]]:
        """The files `skip_bad` left out, as [{path, reason}] for a run's summary.json."""
        return [{"path": p, "reason": r} for p, r in self.bad_files]

    def split_summary(self) -> dict:
        """Rows and worlds on each side of the validation split (for a run's summary.json)."""
        n_worlds = len(np.unique(self._fields["world_id"]))
        n_val = len(self.val_worlds)
        return {"train_rows": int(len(self) - len(self.val_rows)), "val_rows": int(len(self.val_rows)),
                "train_worlds": n_worlds - n_val, "val_worlds": n_val}  # fmt: skip

    def val_batch(self, i: int) -> dict[str, np.ndarray]:
        """This process's rows of validation batch i: rows i*B .. i*B + B - 1 of the validation rows
        (cycled when there are fewer). No training batch ever holds one of them."""
        n = len(self.val_rows)
        if n == 0:
            raise ValueError(
                "no validation rows: set --data.val_frac > 0 (whole worlds are held out; needs >= 2 worlds)"
            )
        rows = self.val_rows[(i * self.batch_size + np.arange(self.batch_size)) % n]
        per = self.batch_size // self.process_count
        return self.gather(rows[self.process_index * per : (self.process_index + 1) * per])

    def val_batches(self, n: int) -> list[dict[str, np.ndarray]]:
        """Validation batches 0..n-1; none (with a warning) when the split holds no world out."""
        if len(self.val_rows) == 0:
            warnings.warn(
                f"no validation worlds (val_frac={self.cfg.val_frac}, "
                f"{len(np.unique(self._fields['world_id']))} worlds): validation metrics are skipped",
                stacklevel=2,
            )
            return []
        return [self.val_batch(i) for i in range(n)]

    def sample_rows(self, step: int) -> np.ndarray:
        """Global batch of training row indices for `step`, a pure function of (seed, step)."""
        rng = np.random.default_rng([self.cfg.seed, step])
        u_level, u_row = rng.random(self.batch_size), rng.random(self.batch_size)
        level = np.searchsorted(np.cumsum(self.level_probs), u_level, side="right")
        level = np.minimum(level, NUM_LEVELS - 1)  # guards u == cumsum[-1] after rounding
        within = np.minimum((u_row * self.level_counts[level]).astype(np.int64), self.level_counts[level] - 1)
        return self._rows_by_level[self._level_start[level] + within]

    def clip_index(self, rows: np.ndarray) -> np.ndarray:
        """Each row's clip as indices of its file's frames (rows, 9): what the row's depth is."""
        return self._depth_idx[np.asarray(rows, np.int64)]

    def process_rows(self, step: int) -> np.ndarray:
        """This process's slice of the global batch of row indices for `step`."""
        n = self.batch_size // self.process_count
        return self.sample_rows(step)[self.process_index * n : (self.process_index + 1) * n]

    def gather(self, rows: np.ndarray, depth: bool = True, depth_dtype=np.float32) -> dict[str, np.ndarray]:
        """DESIGN arrays for the given rows (leading dim = len(rows)); depth=False leaves out the clips.
        depth_dtype=FRAME_DTYPE hands the clips over as the cache stores them: the same values, which a
        consumer casts on its device, without the host's float32 conversion (most of a gather's time: a
        float32 gather takes about 5x a float16 one, train.bench_vae) and at half the bytes to copy."""
        rows = np.asarray(rows, np.int64)
        out = {k: v[rows] for k, v in self._fields.items()}
        if not depth:
            return out
        if np.dtype(depth_dtype) not in (np.dtype(np.float32), np.dtype(FRAME_DTYPE)):
            want = f"float32 or {np.dtype(FRAME_DTYPE)}"
            raise ValueError(f"gather: depth_dtype={np.dtype(depth_dtype)} must be {want}")
        first = self._frames[0]
        depth = np.empty((len(rows), 9) + first.shape[1:], depth_dtype)
        fid = self.file_of_row[rows]
        order = np.argsort(fid, kind="stable")
        cuts = np.flatnonzero(np.diff(fid[order])) + 1
        for part in np.split(order, cuts):  # one vectorized gather per file touched
            depth[part] = self._frames[fid[part[0]]][self._depth_idx[rows[part]]]
        out["depth"] = depth
        return out

    def batch_at(self, step: int, depth_dtype=np.float32) -> dict[str, np.ndarray]:
        """This process's rows of the global batch for `step` (train.loop.run's batch_at)."""
        return self.gather(self.process_rows(step), depth_dtype=depth_dtype)

    def loader(self, batch_at: Callable[[int], dict] | None = None) -> Prefetcher:
        """`batch_at` (default: this dataset's) with batches built ahead in a background thread."""
        return Prefetcher(batch_at or self.batch_at, self.cfg.prefetch)


class Prefetcher:
    """Calls fn(step), fn(step + 1), ... ahead in a daemon thread; call it like fn. A request for a
    step other than the next one (a resume, a jump) restarts the thread at that step."""

    def __init__(self, fn: Callable[[int], dict], depth: int = 2):
        self.fn, self.depth = fn, max(1, depth)
        self._thread, self._stop, self._queue, self._next = None, None, None, None

    def _worker(self, start: int, q: queue.Queue, stop: threading.Event):
        step = start
        while not stop.is_set():
            try:
                item = (step, self.fn(step), None)
            except BaseException as e:  # re-raised in the caller's thread
                item = (step, None, e)
            while not stop.is_set():
                try:
                    q.put(item, timeout=0.1)
                    break
                except queue.Full:
                    continue
            if item[2] is not None:
                return
            step += 1

    def _start(self, step: int):
        self.close()
        self._stop, self._queue = threading.Event(), queue.Queue(self.depth)
        args = (step, self._queue, self._stop)
        self._thread = threading.Thread(target=self._worker, args=args, daemon=True)
        self._thread.start()
        self._next = step

    def __call__(self, step: int) -> dict:
        if self._thread is None or step != self._next:
            self._start(step)
        got, value, err = self._queue.get()
        self._next = step + 1
        if err is not None:
            self._thread = None  # the worker stopped; the next call restarts it
            raise err
        assert got == step
        return value

    def close(self):
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            self._thread = None
