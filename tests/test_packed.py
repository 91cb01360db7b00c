"""fpjax.packed: a tree of small arrays passes jit as one stacked array per (shape, dtype)."""

import jax
import jax.numpy as jnp
import numpy as np

from fpjax.packed import Packed, unpacked


def _tree():
    rng = np.random.default_rng(0)
    return {
        "a": [rng.normal(size=(1, 4)).astype(np.float32) for _ in range(5)],
        "b": (rng.normal(size=(1, 3)).astype(np.float32), np.arange(6, dtype=np.int32).reshape(2, 3)),
        "c": {"z": rng.normal(size=(1, 4)).astype(np.float32)},
    }


def test_pack_groups_by_shape_and_dtype_and_round_trips():
    tree = _tree()
    packed = Packed.pack(tree)
    assert sorted(s.shape for s in jax.tree.leaves(packed)) == [(1, 1, 3), (1, 2, 3), (6, 1, 4)]
    back = packed.unpack()
    assert jax.tree.structure(back) == jax.tree.structure(tree)
    for got, want in zip(jax.tree.leaves(back), jax.tree.leaves(tree), strict=True):
        assert got.dtype == want.dtype
        np.testing.assert_array_equal(np.asarray(got), want)
    assert unpacked(tree) is tree


def test_packed_through_jit_takes_few_arguments():
    tree = _tree()
    packed = Packed.pack(tree)

    def total(t):
        t = unpacked(t)
        return sum(jnp.sum(x.astype(jnp.float32)) for x in jax.tree.leaves(t))

    hlo = jax.jit(total).lower(packed).as_text(dialect="hlo")
    entry = hlo[hlo.index("ENTRY") :]
    assert entry.count("parameter(") == 3  # one per group, not one per leaf (8)
    want = sum(float(np.sum(x)) for x in jax.tree.leaves(tree))
    np.testing.assert_allclose(float(jax.jit(total)(packed)), want, rtol=1e-6)
