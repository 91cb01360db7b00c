"""A pytree of many small arrays carried as a few stacked ones, so jit takes a few arguments.

Every argument buffer of a jitted call costs the runtime some host work at each call. A tree of
hundreds of tiny leaves (the sampler's folded AdaLN modulations: 300 arrays of (1, D) for base)
then costs more to pass than its kernels take to read. `Packed.pack(tree)` stacks the leaves of
equal shape and dtype into one array per group; the layout (tree structure, group and row of each
leaf) is static pytree metadata, so inside jit `unpack()` is static slices that XLA fuses into
their consumers. Only for leaves read by element-wise code: a matmul operand sliced from a stack
may be copied out first.

Shape legend: G groups, L_g leaves in group g.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp


@jax.tree_util.register_pytree_node_class
class Packed:
    """`stacks`: one (L_g, *shape_g) array per group; `layout`: (treedef, ((group, row), ...))."""

    def __init__(self, stacks: tuple, layout: tuple):
        self.stacks, self.layout = tuple(stacks), layout

    @classmethod
    def pack(cls, tree: Any) -> Packed:
        leaves, treedef = jax.tree.flatten(tree)
        groups: dict[tuple, tuple[int, list]] = {}  # (shape, dtype) -> (group index, members)
        where = []
        for leaf in leaves:
            leaf = jnp.asarray(leaf)
            g, members = groups.setdefault((leaf.shape, leaf.dtype), (len(groups), []))
            where.append((g, len(members)))
            members.append(leaf)
        stacks = tuple(jnp.stack(members) for _, members in groups.values())
        return cls(stacks, (treedef, tuple(where)))

    def unpack(self) -> Any:
        treedef, where = self.layout
        return treedef.unflatten([self.stacks[g][i] for g, i in where])

    def tree_flatten(self):
        return self.stacks, self.layout

    @classmethod
    def tree_unflatten(cls, layout, stacks):
        return cls(stacks, layout)


def unpacked(tree: Any) -> Any:
    """`tree.unpack()` for a Packed, else the tree itself."""
    return tree.unpack() if isinstance(tree, Packed) else tree
