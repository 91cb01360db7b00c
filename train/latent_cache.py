"""The frozen VAE's latents of every training sample, computed once and memory-mapped.

Phase 1 and Phase 2 see the depth clips only through the frozen VAE's posterior mean
(train.common.encode_clip), which is deterministic, and nothing (no augmentation) comes before it. So
encoding each sample once gives exactly the latents the loss would compute at every visit, and a
training step then moves 3 latent frames instead of 9 depth frames and skips the encoder's
convolutions. The cache is one float32 array (N, Tz, h, w, C) in `cache_dir`, named by a hash of the
dataset's files and of the VAE checkpoint, written to a temporary name and moved into place when done, so
an interrupted build is redone and a finished one is reused by every later run (and every phase).

Beside it, `<cache>.json` holds its digest (train.data.npy_digest: shape, dtype, size, a hash of
strided blocks), written by the first writer once the file is in place; a cache that fails it (or
whose header does not match its size) is rebuilt with a note on stderr. Temporaries of killed builds
(`<cache>.<host>.<pid>.tmp.npy`, their pid gone) are removed when a build starts.

Each process encodes all N rows on its first local device: simple, and N is small (a few GB at most).
Shapes: N rows, B batch.
"""

from __future__ import annotations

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


def cache_file(ds: PyramidDataset, frozen: common.FrozenVAE, cache_dir: str) -> str:
    ident = [ds.fingerprint(), os.path.abspath(frozen.run_dir), frozen.step, repr(frozen.cfg)]
    key = hashlib.sha1(json.dumps(ident).encode()).hexdigest()[:24]
    return os.path.join(cache_dir, f"latents-{key}.npy")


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


def _encode(ds: PyramidDataset, frozen: common.FrozenVAE, out_path: str, batch: int):
    """Every row's latents into a new .npy at `out_path`."""
    # Weights and statistics as arguments: closed over, jit would bake them in as constants.
    enc = jax.jit(lambda p, s, d: common.encode_clip(p, frozen.cfg, s, d))
    n = len(ds)
    clip = jax.ShapeDtypeStruct((batch, 9, 96, 160), jnp.float32)
    shape = jax.eval_shape(enc, frozen.params, frozen.stats, clip).shape[1:]
    out = np.lib.format.open_memmap(out_path, mode="w+", dtype=np.float32, shape=(n, *shape))
    t0 = last_shown = time.perf_counter()
    tty = sys.stderr.isatty()
    for start in range(0, n, batch):
        rows = np.arange(start, min(start + batch, n))
        depth = ds.gather(rows)["depth"]
        if len(rows) < batch:  # one compiled shape: pad the last batch
            depth = np.concatenate([depth, np.zeros((batch - len(rows), *depth.shape[1:]), depth.dtype)])
        out[rows] = np.asarray(enc(frozen.params, frozen.stats, depth))[: len(rows)]
        done = rows[-1] + 1
        now = time.perf_counter()
        if tty or now - last_shown > 10.0 or done == n:  # a log file gets a line every 10 s at most
            last_shown, rate = now, done / max(now - t0, 1e-9)
            cli.progress_print(f"latent cache: {done}/{n} samples encoded, {rate:,.0f}/s")
    cli.progress_close()
    out.flush()


def build(ds: PyramidDataset, frozen: common.FrozenVAE, path: str, batch: int = 128) -> np.ndarray:
    """Encode every row of `ds` (or reuse a complete, intact cache at `path`) -> read-only memmap (N, ...)."""
    data.remove_stale_temps(os.path.dirname(os.path.abspath(path)), _TMP)
    if os.path.isfile(path):
        lat, why = _open(path, len(ds))
        if lat is not None:
            return lat
        print(f"latent cache: {why}; rebuilding {path}", file=sys.stderr)
        _remove(path)
    elif os.path.exists(sidecar(path)):
        _remove(path)  # a sidecar whose file was deleted would fail the file built next
    tmp = f"{path}.{data.HOST}.{os.getpid()}.tmp.npy"
    try:
        _encode(ds, frozen, tmp, batch)
        _publish(tmp, path)
    finally:
        if os.path.exists(tmp):  # an error (or Ctrl-C) mid-build: no full-size leftover
            os.remove(tmp)
    lat, why = _open(path, len(ds))
    if lat is None:
        raise data.CacheError(f"latent cache {path} is unusable right after its build: {why}")
    return lat


class LatentBatches:
    """`batch_at(step)`: the dataset's rows for `step` with their cached latents in place of depth."""

    def __init__(self, ds: PyramidDataset, latents_NxTxhxwxC: np.ndarray):
        if len(latents_NxTxhxwxC) != len(ds):
            raise ValueError(f"latent cache has {len(latents_NxTxhxwxC)} rows, the dataset {len(ds)}")
        self.ds, self.latents = ds, latents_NxTxhxwxC

    def batch_at(self, step: int) -> dict[str, np.ndarray]:
        rows = self.ds.process_rows(step)
        out = self.ds.gather(rows, depth=False)
        out[LATENT_KEY] = np.asarray(self.latents[rows])
        return out
