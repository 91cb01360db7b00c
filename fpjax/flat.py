"""A pytree of arrays carried as one flat 1-D buffer per dtype, for the training state.

The base model's parameters are ~200 arrays, so params, two moments and the EMA are ~830 arrays
that every train step takes in and gives back: host work per argument buffer at each dispatch, and
one small element-wise optimizer kernel per array. Carried flat, the optimizer is one pass over a
few long vectors and the step has a handful of arguments. `Layout.of(tree)` fixes the order once:
leaves grouped by dtype, within a group those that take weight decay first, so a buffer's decay
mask is `arange(size) < n_decay`, made inside the kernel instead of stored. The layout is static
(hashable), `ravel` and `unravel` work on jax arrays inside jit and on numpy arrays on the host
(checkpoints keep the tree form, so a flat run and a tree run read each other's checkpoints).

Shape legend: N_b elements of buffer b (the sum of its leaves' sizes).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class LeafSlot(NamedTuple):
    buffer: int  # which buffer holds the leaf
    offset: int  # first element in that buffer
    shape: tuple[int, ...]


class Layout(NamedTuple):
    """Where each leaf of a tree lives in the flat buffers; static, so usable as a jit constant."""

    treedef: Any
    slots: tuple[LeafSlot, ...]  # in the tree's leaf order
    dtypes: tuple[str, ...]  # one per buffer
    sizes: tuple[int, ...]  # N_b
    n_decay: tuple[int, ...]  # the first n_decay[b] elements of buffer b take weight decay

    @classmethod
    def of(cls, tree, decayed=lambda leaf: np.ndim(leaf) >= 2) -> Layout:
        """The layout of `tree` (arrays or shape-dtype structs); `decayed(leaf)` says which leaves take
        weight decay (default: optim.decay_mask's rule, matrices and up)."""
        leaves, treedef = jax.tree.flatten(tree)
        dtypes = sorted({np.dtype(x.dtype).name for x in leaves})
        order = sorted(
            range(len(leaves)),
            key=lambda i: (dtypes.index(np.dtype(leaves[i].dtype).name), not decayed(leaves[i]), i),
        )
        slots: list[LeafSlot | None] = [None] * len(leaves)
        sizes, n_decay = [0] * len(dtypes), [0] * len(dtypes)
        for i in order:
            b = dtypes.index(np.dtype(leaves[i].dtype).name)
            shape = tuple(int(d) for d in np.shape(leaves[i]))
            slots[i] = LeafSlot(b, sizes[b], shape)
            sizes[b] += math.prod(shape)
            if decayed(leaves[i]):
                n_decay[b] = sizes[b]
        return cls(treedef, tuple(slots), tuple(dtypes), tuple(sizes), tuple(n_decay))

    def ravel(self, tree, dtype=None) -> tuple:
        """Tree (of this layout's structure) -> one 1-D buffer per dtype group, cast to `dtype` if given
        (the moments are float32 whatever the parameters' dtype). jax arrays, or numpy on the host."""
        leaves = self.treedef.flatten_up_to(tree)
        host = all(isinstance(x, np.ndarray | np.generic) for x in leaves)
        xp = np if host else jnp
        parts: list[list] = [[] for _ in self.dtypes]
        for slot, x in sorted(zip(self.slots, leaves, strict=True), key=lambda s: (s[0].buffer, s[0].offset)):
            parts[slot.buffer].append(xp.reshape(xp.asarray(x), (-1,)))
        out = []
        for b, name in enumerate(self.dtypes):
            dt = np.dtype(dtype or name)
            if not parts[b]:
                out.append(xp.zeros((0,), dt))
                continue
            out.append(xp.concatenate([p.astype(dt) for p in parts[b]]))
        return tuple(out)

    def unravel(self, buffers) -> Any:
        """Flat buffers -> the tree, by static slices (fused into their consumers inside jit)."""
        if len(buffers) != len(self.sizes):
            raise ValueError(f"flat.Layout.unravel: {len(buffers)} buffers for a layout of {len(self.sizes)}")
        for b, (buf, n) in enumerate(zip(buffers, self.sizes, strict=True)):
            if tuple(np.shape(buf)) != (n,):
                raise ValueError(
                    f"flat.Layout.unravel: buffer {b} has shape {np.shape(buf)}, expected ({n},)"
                )
        leaves = [
            buffers[s.buffer][s.offset : s.offset + math.prod(s.shape)].reshape(s.shape) for s in self.slots
        ]
        return self.treedef.unflatten(leaves)

    def decay_masks(self) -> tuple:
        """One bool vector per buffer, True where weight decay applies (inside jit: an iota compare)."""
        return tuple(
            jnp.arange(n, dtype=jnp.int32) < k for n, k in zip(self.sizes, self.n_decay, strict=True)
        )
