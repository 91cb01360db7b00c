"""Three disjoint scene sets: every world comes from the key tree of exactly one of them.

  train  the worlds training data are flown in: envs.generate (the expert's flights) and the
         on-policy aggregation rounds of train.dagger (one sub-stream per round)
  val    scenes for choosing checkpoints and recipes (train.evaluate --scene_set=val)
  test   the headline grid (train.evaluate's default)

A set's root key is ``fold_in(key(seed), TAG[set])``; every world key of the set derives from that
root by further fold_in / split, so two sets share a world only if threefry collides. The same seed
therefore never gives a test scene that training saw, and choosing on val never touches test.
"""

from __future__ import annotations

import jax

SCENE_SETS = ("train", "val", "test")
# Far apart from the small integers the consumers fold in next (process, segment, sparsity, trial).
TAG = {"train": 0x7A1_0000, "val": 0x7A1_0001, "test": 0x7A1_0002}


def check(scene_set: str, field: str = "scene_set") -> str:
    if scene_set not in SCENE_SETS:
        raise ValueError(f"{field}={scene_set!r} must be one of {SCENE_SETS}")
    return scene_set


def root_key(seed: int, scene_set: str):
    """The root of one scene set's key tree for this seed."""
    return jax.random.fold_in(jax.random.key(seed), TAG[check(scene_set)])


def stream_key(seed: int, scene_set: str, *path: int):
    """``root_key`` folded with each integer of ``path`` in turn (a sub-stream of the set)."""
    key = root_key(seed, scene_set)
    for i in path:
        key = jax.random.fold_in(key, i)
    return key
