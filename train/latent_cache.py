"""The frozen VAE's latents of every training sample, computed once and memory-mapped, per input file.

Phase 1 and Phase 2 see the depth clips only through the frozen VAE's posterior mean
(train.common.encode_clip), which is deterministic, and nothing (no augmentation) comes before it. So
encoding each sample once gives exactly the latents the loss would compute at every visit, and a
training step then moves 3 latent frames instead of 9 depth frames and skips the encoder's
convolutions.

One cache per input file of the dataset: a float32 array (n_f, Tz, h, w, C) in `cache_dir`, named by a
hash of the file (path, size, mtime, the clip indices of its rows) and of the VAE checkpoint (its run,
step and config, less `conv3d`, which says how and not what), written to a temporary name and moved
into place when done. So an interrupted build redoes only the file it was on, and a dataset that grows
(the aggregation rounds add shards to the base data) encodes only its new files: every later run, and
every phase, reuses the rest.

Beside each, `<cache>.json` holds its digest (train.data.npy_digest: shape, dtype, size, a hash of
strided blocks), written by the first writer once the file is in place; a cache that fails it (or
whose header does not match its size) is rebuilt with a note on stderr. Temporaries of killed builds
(`<cache>.<host>.<pid>.tmp.npy`, their pid gone) are removed when a build starts.

Each process encodes all N rows on its first local device: simple, and N is small (a few GB at most).
Shapes: N rows, n_f rows of file f, B batch.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from fpjax.base import cli
from train import common, data
from train.data import PyramidDataset

LATENT_KEY = "latent"  # batch key of the cached clip latents (B, Tz, h, w, C), standardised
# <cache>.<host>.<pid>.tmp.npy; older versions wrote <cache>.<pid>.tmp.npy (no host)
_TMP = re.compile(r"^latents-[0-9a-f]+\.npy\.(?:(?P<host>.+)\.)?(?P<pid>\d+)\.tmp\.npy$")


def cache_files(ds: PyramidDataset, frozen: common.FrozenVAE, cache_dir: str) -> list[str]:
    """The cache path of each input file of `ds`, in the dataset's order."""
    what = dataclasses.replace(frozen.cfg, conv3d="stacked")  # the impl changes no latent
    vae_id = [os.path.abspath(frozen.run_dir), frozen.step, repr(what)]
    out = []
    for path, rows in zip(ds.paths, _file_rows(ds), strict=True):
        st = os.stat(path)
        clips = hashlib.sha1(np.ascontiguousarray(ds.clip_index(rows)).tobytes()).hexdigest()
        ident = [data.CACHE_VERSION, os.path.abspath(path), st.st_size, st.st_mtime_ns, len(rows), clips]
        key = hashlib.sha1(json.dumps(ident + vae_id).encode()).hexdigest()[:24]
        out.append(os.path.join(cache_dir, f"latents-{key}.npy"))
    return out


def _file_rows(ds: PyramidDataset) -> list[np.ndarray]:
    """The dataset's rows of each input file (contiguous, in file order)."""
    bounds = np.searchsorted(ds.file_of_row, np.arange(len(ds.paths) + 1))
    return [np.arange(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


def sidecar(path: str) -> str:
    return path + ".json"


def _open(path: str, n: int):
    """-> (read-only memmap, None), or (None, why `path` is not a complete cache of n rows)."""
    want = None  # no sidecar: built by an older version, or its writer is about to write it
    if os.path.exists(sidecar(path)):
        try:
            with open(sidecar(path)) as f:
                want = json.load(f)
        except (OSError, ValueError) as e:
            return None, f"{sidecar(path)}: {type(e).__name__}: {e}"
    why = data.npy_problem(path, want)
    if why:
        return None, why
    lat = np.load(path, mmap_mode="r")
    if len(lat) != n or lat.dtype != np.float32:
        return None, f"{path}: {len(lat)} rows of {lat.dtype}, the dataset has {n} (float32)"
    return lat, None


def _remove(path: str):
    for p in (sidecar(path), path):  # sidecar first: a cache file in place never has a stale one
        try:
            os.remove(p)
        except FileNotFoundError:
            pass


def _publish(tmp: str, path: str):
    """Put the finished `tmp` at `path` with its sidecar. Every process builds the cache, and their
    bits may differ, so the first to finish wins (a hard link fails if `path` exists) and only it
    writes the sidecar: a sidecar then always describes the file beside it."""
    digest = data.npy_digest(tmp)
    try:
        os.link(tmp, path)
    except FileExistsError:
        os.remove(tmp)  # another process finished first; use its file
        return
    except OSError:  # a filesystem without hard links: last writer wins
        os.replace(tmp, path)
    else:
        os.remove(tmp)
    common.write_json_atomic(sidecar(path), digest)


def _encode(ds: PyramidDataset, frozen: common.FrozenVAE, enc, out_path: str, file_rows: np.ndarray,
            batch: int, progress: dict):  # fmt: skip
    """The latents of the dataset's `file_rows` (one file's) by the jitted `enc` into a new .npy."""
    n = len(file_rows)
    clip = jax.ShapeDtypeStruct((batch, 9, 96, 160), data.FRAME_DTYPE)
    shape = jax.eval_shape(enc, frozen.params, frozen.stats, clip).shape[1:]
    out = np.lib.format.open_memmap(out_path, mode="w+", dtype=np.float32, shape=(n, *shape))
    tty = sys.stderr.isatty()

    def store(start: int, size: int, lat):
        out[start : start + size] = np.asarray(lat)[:size]
        progress["done"] += size
        now, done, todo = time.perf_counter(), progress["done"], progress["todo"]
        if tty or now - progress["shown"] > 10.0 or done == todo:  # a log file: a line per 10 s at most
            progress["shown"], rate = now, done / max(now - progress["t0"], 1e-9)
            cli.progress_print(f"latent cache: {done}/{todo} samples encoded, {rate:,.0f}/s")

    pending = None  # the batch on the device: its result is fetched after the next one is gathered
    for start in range(0, n, batch):
        rows = file_rows[start : start + batch]
        depth = ds.gather(rows, depth_dtype=data.FRAME_DTYPE)["depth"]  # cast on the device
        if len(rows) < batch:  # one compiled shape: pad the last batch
            depth = np.concatenate([depth, np.zeros((batch - len(rows), *depth.shape[1:]), depth.dtype)])
        lat = enc(frozen.params, frozen.stats, depth)  # dispatched: the device encodes while we go on
        if pending is not None:
            store(*pending)
        pending = (start, len(rows), lat)
    if pending is not None:
        store(*pending)
    out.flush()


def _reuse(path: str, n: int) -> np.ndarray | None:
    """The complete, intact cache of n rows at `path`, or None (a broken one is removed, with a note)."""
    if os.path.isfile(path):
        lat, why = _open(path, n)
        if lat is not None:
            return lat
        print(f"latent cache: {why}; rebuilding {path}", file=sys.stderr)
        _remove(path)
    elif os.path.exists(sidecar(path)):
        _remove(path)  # a sidecar whose file was deleted would fail the file built next
    return None


def build(ds: PyramidDataset, frozen: common.FrozenVAE, cache_dir: str, batch: int = 128) -> LatentTable:
    """Every row's latents: each input file's cache reused when complete and intact, else encoded."""
    os.makedirs(cache_dir, exist_ok=True)
    data.remove_stale_temps(cache_dir, _TMP)
    paths, rows = cache_files(ds, frozen, cache_dir), _file_rows(ds)
    parts = [_reuse(p, len(r)) for p, r in zip(paths, rows, strict=True)]
    todo = sum(len(r) for part, r in zip(parts, rows, strict=True) if part is None)
    progress = {"done": 0, "todo": todo, "t0": time.perf_counter(), "shown": time.perf_counter()}
    # One compiled encoder for every file. Weights and statistics as arguments: closed over, jit would
    # bake them in as constants.
    enc = jax.jit(lambda p, s, d: common.encode_clip(p, frozen.cfg, s, d.astype(jnp.float32)))
    for i, (path, file_rows) in enumerate(zip(paths, rows, strict=True)):
        if parts[i] is not None:
            continue
        tmp = f"{path}.{data.HOST}.{os.getpid()}.tmp.npy"
        try:
            _encode(ds, frozen, enc, tmp, file_rows, batch, progress)
            _publish(tmp, path)
        finally:
            if os.path.exists(tmp):  # an error (or Ctrl-C) mid-build: no full-size leftover
                os.remove(tmp)
        parts[i], why = _open(path, len(file_rows))
        if parts[i] is None:
            raise data.CacheError(f"latent cache {path} is unusable right after its build: {why}")
    if todo:
        cli.progress_close()
    return LatentTable(parts, ds.file_of_row)


class LatentTable:
    """The per-file caches as one table: `table[rows]` gathers global dataset rows (N, Tz, h, w, C)."""

    def __init__(self, parts: list[np.ndarray], file_of_row: np.ndarray):
        self.parts, self.file_of_row = parts, file_of_row
        self.offsets = np.concatenate([[0], np.cumsum([len(p) for p in parts])])
        if self.offsets[-1] != len(file_of_row):
            raise ValueError(f"latent caches hold {self.offsets[-1]} rows, the dataset {len(file_of_row)}")

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def __getitem__(self, rows) -> np.ndarray:
        rows = np.asarray(rows, np.int64)
        out = np.empty((len(rows), *self.parts[0].shape[1:]), np.float32)
        fid = self.file_of_row[rows]
        for f in np.unique(fid):  # one gather per file touched
            sel = np.flatnonzero(fid == f)
            out[sel] = self.parts[f][rows[sel] - self.offsets[f]]
        return out


class LatentBatches:
    """`batch_at(step)`: the dataset's rows for `step` with their cached latents in place of depth."""

    def __init__(self, ds: PyramidDataset, latents_NxTxhxwxC: LatentTable | np.ndarray):
        if len(latents_NxTxhxwxC) != len(ds):
            raise ValueError(f"latent cache has {len(latents_NxTxhxwxC)} rows, the dataset {len(ds)}")
        self.ds, self.latents = ds, latents_NxTxhxwxC

    def batch_at(self, step: int) -> dict[str, np.ndarray]:
        rows = self.ds.process_rows(step)
        out = self.ds.gather(rows, depth=False)
        out[LATENT_KEY] = np.asarray(self.latents[rows])
        return out
