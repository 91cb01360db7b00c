"""Rich forests (envs.scenery) and the capsule primitive: MuJoCo's ray caster, float64 geometry, the
generator's promises, and the closed loop (collisions, the expert flying around a branch)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import closed_loop, depth, forest, scenery
from envs import env as envlib
from envs import expert as expertlib
from tests.test_closed_loop import _straight
from tests.test_depth import SMALL, _compare, _poses

RICH = forest.WorldConfig(sparsity=12.0, **scenery.scene("rich"))


@pytest.fixture(scope="module")
def rich_world():
    return jax.jit(forest.generate, static_argnums=1)(jax.random.PRNGKey(0), RICH)


@pytest.mark.parametrize("backend", ["xla", "pallas"])
def test_rich_forest_renders_as_mujoco_sees_it(rich_world, backend):
    """Leaning and forked trunks, branches, bushes, rocks and mounds, against mj_multiRay on the
    MJCF of the same world (capsule, sphere and box geoms); pallas runs interpreted here."""
    pos, rot = _poses(np.random.default_rng(0), rich_world, 6, tilt=0.4, z=(0.8, 3.0))
    cfg = dataclasses.replace(SMALL, backend=backend, k_caps=8)  # small K: the fallback loop runs too
    agree, err, ref, gid = _compare(rich_world, pos, rot, cfg)
    assert agree >= 0.999 and err < 2e-3  # float32; mounds are 3-8 m spheres
    # The images show capsule and sphere geoms, not only the ground and the rocks.
    import mujoco

    model = mujoco.MjModel.from_xml_string(forest.to_mjcf(rich_world))
    types = model.geom_type[gid[(ref > 0) & (gid >= 0)]]
    assert (types == mujoco.mjtGeom.mjGEOM_CAPSULE).mean() > 0.1
    assert (types == mujoco.mjtGeom.mjGEOM_SPHERE).any()


def test_ray_capsules_against_float64_geometry():
    """Hits from inside the body, on an end cap, on a sphere (a == b) and a miss, each against the
    float64 root of |o + t d - closest(o + t d)| = r found by bisection on the distance function."""
    a = np.array([[3.0, -1.0, 1.0], [5.0, 0.5, 0.2], [4.0, 0.0, 2.0]])
    b = np.array([[3.5, 1.0, 1.8], [5.0, 0.5, 0.2], [6.0, 0.0, 2.0]])
    r = np.array([0.1, 0.6, 0.3])
    rng = np.random.default_rng(1)
    # Rays aimed near each capsule (its segment jittered by 1.5 r): hits, grazes and misses.
    o = np.array([0.0, 0.0, 1.3])
    s_ = rng.uniform(-0.2, 1.2, (3, 60, 1))
    aim = a[:, None] + s_ * (b - a)[:, None] + rng.normal(0, 1.5 * r[:, None, None], (3, 60, 3))
    d = (aim - o).reshape(-1, 3)
    d = (d / d[:, :1]).astype(np.float32).astype(np.float64)  # forward 1; the reference sees our rays
    t = np.asarray(depth.ray_capsules(jnp.asarray(o, jnp.float32), tuple(jnp.asarray(d.T, jnp.float32)),
                                      jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32),
                                      jnp.asarray(r, jnp.float32)))  # fmt: skip

    def dist(p_Sx3, k):
        ab = b[k] - a[k]
        s = np.clip((p_Sx3 - a[k]) @ ab / max(np.dot(ab, ab), 1e-300), 0, 1)
        return np.linalg.norm(p_Sx3 - a[k] - s[:, None] * ab, axis=-1) - r[k]

    ts = np.linspace(0, 12, 24001)
    n_hit = 0
    for i in range(len(d)):
        for k in range(3):
            inside = np.flatnonzero(dist(o + ts[:, None] * d[i], k) < 0)
            if not inside.size:
                assert np.isinf(t[i, k]), (i, k)
                continue
            lo, hi = ts[inside[0] - 1], ts[inside[0]]
            for _ in range(50):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if dist((o + mid * d[i])[None], k)[0] > 0 else (lo, mid)
            assert t[i, k] == pytest.approx(lo, abs=1e-4), (i, k)  # float32 near grazing rays
            n_hit += 1
    assert 40 < n_hit < 170  # hits and misses both


def test_capsule_clearance_against_dense_sampling(rich_world):
    """forest.clearance over capsules, boxes and trunks against float64 brute force."""
    w = jax.tree.map(np.asarray, rich_world)
    rng = np.random.default_rng(2)
    pts = rng.uniform([5, -8, 0.2], [45, 8, 3.5], (60, 3))
    ours = np.asarray(jax.vmap(lambda p: forest.clearance(rich_world, p))(jnp.asarray(pts, jnp.float32)))
    s = np.linspace(0, 1, 2001)
    a, b = w.cap_a_Kx3[w.cap_valid_K].astype(np.float64), w.cap_b_Kx3[w.cap_valid_K].astype(np.float64)
    seg = a[:, None] + s[None, :, None] * (b - a)[:, None]  # (K, S, 3)
    for p, got in zip(pts, ours, strict=True):
        cap = (np.linalg.norm(seg - p, axis=-1).min(1) - w.cap_r_K[w.cap_valid_K]).min()
        c, h, yaw = w.box_center_Mx3[w.box_valid_M], w.box_half_Mx3[w.box_valid_M], w.box_yaw_M[w.box_valid_M]
        rel = p - c
        loc = np.stack([np.cos(yaw) * rel[:, 0] + np.sin(yaw) * rel[:, 1],
                        -np.sin(yaw) * rel[:, 0] + np.cos(yaw) * rel[:, 1], rel[:, 2]], -1)  # fmt: skip
        q = np.abs(loc) - h
        box = (np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)).min()
        ref = min(cap, box)
        step = np.linalg.norm(b - a, axis=-1).max() / 2000  # the sampling's worst overestimate
        assert ref - step - 1e-4 <= got <= ref + 1e-4


def test_rich_forest_keeps_its_promises():
    keys = jax.random.split(jax.random.PRNGKey(3), 6)
    worlds = jax.jit(jax.vmap(lambda k: forest.generate(k, RICH)))(keys)
    w = jax.tree.map(np.asarray, worlds)
    n, per = RICH.n_slot_trees, RICH.caps_per_tree
    assert w.cap_r_K.shape == (6, RICH.n_caps) and RICH.n_caps == n * per + RICH.n_bushes + RICH.n_mounds
    assert not w.tree_valid_N.any() and RICH.n_trees == 1  # every trunk is a capsule
    stems = slice(0, 3 * n, 3)
    a, b, valid = w.cap_a_Kx3[:, stems], w.cap_b_Kx3[:, stems], w.cap_valid_K[:, stems]
    axis = (b - a) / np.linalg.norm(b - a, axis=-1, keepdims=True)
    lean = np.degrees(np.arccos(axis[..., 2]))[valid]
    assert lean.max() <= RICH.lean_max_deg + 1e-3 and lean.max() > 0.6 * RICH.lean_max_deg
    assert np.all(a[..., 2][valid] < 0)  # trunks reach into the ground
    forks = w.cap_valid_K[:, 1 : 3 * n : 3][valid]
    assert 0.15 < forks.mean() < 0.45  # fork_fraction 0.3
    limb_a = w.cap_a_Kx3[:, 1 : 3 * n : 3][valid][forks]
    np.testing.assert_allclose(limb_a, b[valid][forks], atol=1e-5)  # limbs leave the stem's end
    # Branches leave their own stem's axis, inside the configured height band.
    br = w.cap_a_Kx3[:, 3 * n : n * per].reshape(6, n, RICH.branches_per_tree, 3)
    br_ok = w.cap_valid_K[:, 3 * n : n * per].reshape(6, n, -1)
    t = np.sum((br - a[:, :, None]) * axis[:, :, None], -1)
    off = br - (a[:, :, None] + t[..., None] * axis[:, :, None])
    assert np.abs(off[br_ok]).max() < 1e-4
    lo, hi = RICH.branch_height
    assert lo - 0.01 < br[..., 2][br_ok].min() and br[..., 2][br_ok].max() < hi + 0.01
    assert br_ok.sum() > 0.8 * valid.sum() * RICH.branches_per_tree  # few dropped near the ends
    # Mounds: caps between the configured heights above the ground.
    mounds = slice(RICH.n_caps - RICH.n_mounds, RICH.n_caps)
    top = (w.cap_a_Kx3[:, mounds, 2] + w.cap_r_K[:, mounds])[w.cap_valid_K[:, mounds]]
    assert RICH.mound_height[0] - 1e-4 <= top.min() and top.max() <= RICH.mound_height[1] + 1e-4
    # Nothing within the keep-out of the start or goal; padding lives far away with no size.
    keep = min(RICH.clearance, 0.6 * RICH.altitude)
    for bw in range(6):
        wb = jax.tree.map(lambda x, bw=bw: x[bw], worlds)
        for end in (wb.start_x3, wb.goal_x3):
            assert float(forest.clearance(wb, end)) >= keep - 1e-4
    assert np.all(w.cap_r_K[~w.cap_valid_K] == 0) and np.all(w.cap_a_Kx3[~w.cap_valid_K] == forest.FAR)
    assert w.box_valid_M.sum() > 0  # rocks
    again = forest.generate(keys[0], RICH)
    np.testing.assert_allclose(np.asarray(again.cap_a_Kx3), w.cap_a_Kx3[0], rtol=1e-6)  # jit vs eager


def test_rich_config_errors_name_the_field():
    for kwargs, msg in [
        ({"fork_fraction": 1.5}, "fork_fraction=1.5"),
        ({"branches_per_tree": -1}, "branches_per_tree=-1"),
        ({"branch_radius": (0.1, 0.05)}, "branch_radius"),
        ({"layout": "indoor", "lean_max_deg": 10.0}, "layout='forest'"),
    ]:
        with pytest.raises(ValueError, match=msg):
            forest.WorldConfig(**kwargs)
    with pytest.raises(ValueError, match="scene='jungle'"):
        scenery.scene("jungle")


BRANCH = forest.from_arrays(
    [2.0, 0.0, 1.5], [22.0, 0.0, 1.5], caps=([[10.0, -4.0, 1.5]], [[10.0, 4.0, 1.6]], [0.05])
)  # one thin branch across the route at flight height


def _fly(planner, speed=4.0, steps=90):
    ecfg = envlib.EnvConfig(world=forest.WorldConfig(length=24.0, route_length=20.0), max_time=steps / 10)
    state = jax.vmap(lambda k: envlib.reset(k, ecfg, world=BRANCH))(jax.random.split(jax.random.key(0), 1))
    state = dataclasses.replace(state, speed_cmd=jnp.full((1,), speed), obs=state.obs._replace(
        speed_cmd=jnp.full((1,), speed)))  # fmt: skip
    final, _ = jax.jit(lambda s, k: closed_loop.run(planner, s, k, steps))(state, jax.random.key(1))
    return closed_loop.episode_metrics(final, np.full(1, speed))


def test_a_branch_is_a_collision_and_the_expert_flies_around_it():
    blind = _fly(closed_loop.stateless(_straight))
    assert blind["collision"][0] and not blind["success"][0]
    seeing = _fly(closed_loop.expert_planner(expertlib.ExpertConfig()))
    assert seeing["success"][0] and not seeing["collision"][0]
