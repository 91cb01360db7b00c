"""The frozen VAE's latents of every training sample, computed once and memory-mapped.

Phase 1 and Phase 2 see the depth clips only through the frozen VAE's posterior mean
(train.common.encode_clip), which is deterministic, and nothing (no augmentation) comes before it. So
encoding each sample once gives exactly the latents the loss would compute at every visit, and a
training step then moves 3 latent frames instead of 9 depth frames and skips the encoder's
convolutions. The cache is one float32 array (N, Tz, h, w, C) in `cache_dir`, named by a hash of the
dataset's files and of the VAE checkpoint, written to a temporary name and renamed when complete, so
an interrupted build is redone and a finished one is reused by every later run (and every phase).

Each process encodes all N rows on its first local device: simple, and N is small (a few GB at most).
Shapes: N rows, B batch.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from train import common
from train.data import PyramidDataset

LATENT_KEY = "latent"  # batch key of the cached clip latents (B, Tz, h, w, C), standardised


def cache_file(ds: PyramidDataset, frozen: common.FrozenVAE, cache_dir: str) -> str:
    ident = [ds.fingerprint(), os.path.abspath(frozen.run_dir), frozen.step, repr(frozen.cfg)]
    key = hashlib.sha1(json.dumps(ident).encode()).hexdigest()[:24]
    return os.path.join(cache_dir, f"latents-{key}.npy")


def build(ds: PyramidDataset, frozen: common.FrozenVAE, path: str, batch: int = 128) -> np.ndarray:
    """Encode every row of `ds` (or reuse a complete cache at `path`) -> read-only memmap (N, ...)."""
    if os.path.isfile(path):
        return np.load(path, mmap_mode="r")
    # Weights and statistics as arguments: closed over, jit would bake them in as constants.
    enc = jax.jit(lambda p, s, d: common.encode_clip(p, frozen.cfg, s, d))
    n = len(ds)
    clip = jax.ShapeDtypeStruct((batch, 9, 96, 160), jnp.float32)
    shape = jax.eval_shape(enc, frozen.params, frozen.stats, clip).shape[1:]
    tmp = f"{path}.{os.getpid()}.tmp.npy"
    out = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float32, shape=(n, *shape))
    t0 = time.perf_counter()
    for start in range(0, n, batch):
        rows = np.arange(start, min(start + batch, n))
        depth = ds.gather(rows)["depth"]
        if len(rows) < batch:  # one compiled shape: pad the last batch
            depth = np.concatenate([depth, np.zeros((batch - len(rows), *depth.shape[1:]), depth.dtype)])
        out[rows] = np.asarray(enc(frozen.params, frozen.stats, depth))[: len(rows)]
        done = rows[-1] + 1
        rate = done / max(time.perf_counter() - t0, 1e-9)
        print(f"\rlatent cache: {done}/{n} samples encoded, {rate:,.0f}/s", end="", file=sys.stderr)
    print(file=sys.stderr)
    out.flush()
    del out
    os.replace(tmp, path)
    return np.load(path, mmap_mode="r")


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
