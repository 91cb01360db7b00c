"""Depth renderer against MuJoCo's C ray caster, closed-form geometry and its own culling."""

import dataclasses
import functools
import math

import cv2
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from envs import bench, camera, depth, forest

CAM = camera.CameraConfig()
SMALL = camera.CameraConfig(width=40, height=24)  # the same angular tiles at a sixteenth of the pixels
_render1 = jax.jit(depth.render, static_argnums=3)


@functools.cache
def _renderer(cfg: camera.CameraConfig):
    return jax.jit(jax.vmap(lambda w, p, r: depth.render_with_stats(w, p, r, cfg), (None, 0, 0)))


def _poses(rng, world, n, tilt, z=(0.3, 4.0)):
    """Collision-free camera poses: any yaw, roll and pitch within +-tilt (rad)."""
    pos, rot = [], []
    while len(pos) < n:
        p = np.array([rng.uniform(3, 47), rng.uniform(-8, 8), rng.uniform(*z)])
        if float(forest.clearance(world, jnp.asarray(p))) < 0.3:
            continue
        eul = [rng.uniform(-np.pi, np.pi), rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt)]
        pos.append(p)
        rot.append(Rotation.from_euler("ZYX", eul).as_matrix())
    return np.asarray(pos, np.float32), np.asarray(rot, np.float32)


def _mj_depth(model, data, p, r, cfg):
    """Reference z-depth from mj_multiRay: rays have forward component 1, so distance = z-depth."""
    dirs = camera.pixel_dirs(cfg).reshape(-1, 3).astype(np.float64) @ r.astype(np.float64).T
    n = dirs.shape[0]
    gid, dist = np.zeros(n, np.int32), np.zeros(n)
    mujoco.mj_multiRay(model, data, p.astype(np.float64), dirs.ravel(), None, 1, -1, gid, dist, None, n, 1e6)
    hit = (dist >= 0) & (dist <= cfg.max_range)
    return np.where(hit, dist, 0.0).reshape(cfg.height, cfg.width), gid.reshape(cfg.height, cfg.width)


def _compare(world, pos, rot, cfg=CAM):
    model = mujoco.MjModel.from_xml_string(forest.to_mjcf(world))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    ours = np.asarray(_renderer(cfg)(world, jnp.asarray(pos), jnp.asarray(rot))[0])
    refs, gids = zip(*(_mj_depth(model, data, p, r, cfg) for p, r in zip(pos, rot, strict=True)), strict=True)
    ref, gid = np.stack(refs), np.stack(gids)
    agree = np.mean((ours > 0) == (ref > 0))
    both = (ours > 0) & (ref > 0)
    return agree, np.abs(ours - ref)[both].max(), ref, gid


PALLAS = dataclasses.replace(CAM, backend="pallas")  # envs.depth_pallas, interpreted off a GPU


@pytest.mark.parametrize("cam", [CAM, PALLAS], ids=["xla", "pallas"])
@pytest.mark.parametrize(
    "kwargs", [{"sparsity": 10.0}, {"sparsity": 15.0}, {"layout": "indoor"}], ids=["s10", "s15", "indoor"]
)
def test_matches_mujoco_ray_caster(kwargs, cam):
    world = forest.generate(jax.random.PRNGKey(7), forest.WorldConfig(**kwargs))
    pos, rot = _poses(np.random.default_rng(0), world, 8, tilt=0.5)
    agree, err, ref, gid = _compare(world, pos, rot, cam)
    assert agree >= 0.999
    assert err < 1e-3
    obstacle_px = (ref > 0) & (gid > 0)  # geom 0 is the ground: the scenes really contain obstacles
    assert obstacle_px.mean() > 0.05 and (ref == 0).mean() > 0.05


@pytest.mark.parametrize("cam", [CAM, PALLAS], ids=["xla", "pallas"])
def test_tree_tops_from_above_match_mujoco(cam):
    world = forest.generate(jax.random.PRNGKey(3), forest.WorldConfig(tree_height=3.0))
    rng = np.random.default_rng(1)
    pos = np.column_stack([rng.uniform(10, 40, 6), rng.uniform(-5, 5, 6), np.full(6, 5.0)])
    rot = [Rotation.from_euler("ZYX", [rng.uniform(-3, 3), 1.1, 0.0]).as_matrix() for _ in range(6)]
    agree, err, ref, gid = _compare(world, pos.astype(np.float32), np.asarray(rot, np.float32), cam)
    assert agree >= 0.999 and err < 1e-3
    assert ((gid > 0) & (ref > 0)).any()  # caps seen


def test_planar_z_depth_and_range_limit():
    # A wall 4 m ahead: every wall pixel reads 4 m (z-depth), though the ray lengths differ by 30%.
    wall = forest.from_arrays([0, 0, 1.5], [1, 0, 1.5], boxes=([[4.5, 0.0, 3.0]], [[0.5, 20.0, 3.0]], [0.0]))
    cam_pos = jnp.array([0.0, 0.0, 1.5])
    img = np.asarray(_render1(wall, cam_pos, jnp.eye(3), CAM))
    on_wall = img[: CAM.height // 2]  # upper half: the wall (6 m high, the camera at 1.5 m)
    np.testing.assert_allclose(on_wall, 4.0, atol=1e-5)
    # Open ground: a row reads ground iff its ground hit is within max_range, else 0.0.
    empty = forest.from_arrays([0, 0, 1.5], [1, 0, 1.5])
    img = np.asarray(_render1(empty, cam_pos, jnp.eye(3), CAM))
    dz = camera.pixel_dirs(CAM)[:, 0, 2]
    expect = np.where(dz < 0, 1.5 / np.where(dz < 0, -dz, 1), np.inf)
    expect = np.where(expect <= CAM.max_range, expect, 0.0)
    np.testing.assert_allclose(img, np.broadcast_to(expect[:, None], img.shape), rtol=1e-5)
    assert (img == 0).any() and (img > 0).any()


def test_pixel_rays_are_the_native_d455_image_resized_as_real_bags_are():
    """Each simulated pixel looks where a real bag's resized pixel does: the native 424x240 image's
    ray slopes (square pixels), resized to 160x96 by OpenCV's bilinear resize, which is exact on a
    quantity linear in the pixel position."""
    h0, w0 = CAM.resized_from_hw
    f0 = 0.5 * w0 / math.tan(math.radians(CAM.hfov_deg) / 2)
    u0 = np.broadcast_to((np.arange(w0) + 0.5 - w0 / 2) / f0, (h0, w0))
    v0 = np.broadcast_to(((np.arange(h0) + 0.5 - h0 / 2) / f0)[:, None], (h0, w0))
    size = (CAM.width, CAM.height)
    u = cv2.resize(np.ascontiguousarray(u0), size, interpolation=cv2.INTER_LINEAR)
    v = cv2.resize(np.ascontiguousarray(v0), size, interpolation=cv2.INTER_LINEAR)
    d = camera.pixel_dirs(CAM).astype(np.float64)
    np.testing.assert_allclose(-d[..., 1], u, atol=1e-6)
    np.testing.assert_allclose(-d[..., 2], v, atol=1e-6)
    square = camera.pixel_dirs(camera.CameraConfig(resized_from_hw=None))
    assert abs(square[0, 0, 2] - d[0, 0, 2]) > 0.02  # square pixels would look elsewhere


def test_intrinsics_and_bad_config():
    assert CAM.width == 160 and CAM.height == 96
    d = camera.pixel_dirs(CAM)
    edge = math.degrees(math.atan(CAM.width / 2 / CAM.focal))
    assert edge == pytest.approx(43.5)
    # The D455's 424x240 at hfov 87 resized to 160x96 with no crop spans 2 atan(120 tan(43.5) / 212).
    native_vfov = math.degrees(2 * math.atan(120 * math.tan(math.radians(43.5)) / 212))
    assert CAM.vfov_deg == pytest.approx(native_vfov)
    assert 56 < CAM.vfov_deg < 57
    assert np.all(d[..., 0] == 1) and d[0, 0, 1] > 0 and d[0, 0, 2] > 0  # top-left looks left and up
    for kwargs, msg in [
        ({"width": 0}, "width=0"),
        ({"height": 0}, "height=0"),
        ({"tiles": (1, 7)}, r"tiles=\(1, 7\)"),
        ({"backend": "cuda"}, "backend='cuda'"),
        ({"resized_from_hw": (0, 424)}, r"resized_from_hw=\(0, 424\)"),
    ]:
        with pytest.raises(ValueError, match=msg):
            camera.CameraConfig(**kwargs)


@pytest.mark.parametrize(
    "kwargs", [{"sparsity": 10.0}, {"sparsity": 15.0}, {"layout": "indoor"}], ids=["s10", "s15", "indoor"]
)
def test_k_nearest_cover_every_tile_at_flight_attitudes(kwargs):
    cfg = SMALL  # culling is per tile, and SMALL has the default camera's tiles
    wcfg = forest.WorldConfig(**kwargs)
    rng = np.random.default_rng(2)
    worst_t, worst_b = 0, 0
    for seed in range(4):
        world = forest.generate(jax.random.PRNGKey(seed), wcfg)
        pos, rot = _poses(rng, world, 64, tilt=0.45)
        _, n_t, n_b, _ = _renderer(cfg)(world, jnp.asarray(pos), jnp.asarray(rot))
        worst_t, worst_b = max(worst_t, int(n_t.max())), max(worst_b, int(n_b.max()))
    assert worst_t <= cfg.k_trees and worst_b <= cfg.k_boxes
    assert worst_t + worst_b > 3  # the scenes are not trivially empty


def test_fallback_chunks_keep_every_obstacle():
    """With K = 2 per tile the while-loop fallback must cast all survivors: still MuJoCo's image."""
    world = forest.generate(jax.random.PRNGKey(5), forest.WorldConfig(sparsity=5.0))
    pos, rot = _poses(np.random.default_rng(3), world, 8, tilt=0.7)
    small = camera.CameraConfig(width=40, height=24, k_trees=2)
    _, n_t, _, _ = _renderer(small)(world, jnp.asarray(pos), jnp.asarray(rot))
    assert int(n_t.max()) > 3 * small.k_trees  # several extra chunks were needed
    agree, err, _, _ = _compare(world, pos, rot, small)
    assert agree >= 0.999 and err < 1e-3


def test_pallas_casts_every_survivor_of_a_dense_tile():
    """envs.depth_pallas has no K: one tile over the whole image, seeing 12 m, holds more trunks than
    the XLA path's K = 16 slots, and its image is still MuJoCo's and the XLA renderer's."""
    one_tile = camera.CameraConfig(width=40, height=24, tiles=(1, 1), max_range=12.0)
    pallas = dataclasses.replace(one_tile, backend="pallas")
    world = forest.generate(jax.random.PRNGKey(5), forest.WorldConfig(sparsity=5.0))
    pos, rot = _poses(np.random.default_rng(3), world, 8, tilt=0.7)
    _, n_t, _, _ = _renderer(pallas)(world, jnp.asarray(pos), jnp.asarray(rot))
    assert int(n_t.max()) > one_tile.k_trees
    agree, err, _, _ = _compare(world, pos, rot, pallas)
    assert agree >= 0.999 and err < 2e-3  # float32 at 12 m: the XLA path's error is the same 1.02 mm
    run = (_renderer(c)(world, jnp.asarray(pos), jnp.asarray(rot))[0] for c in (pallas, one_tile))
    ours, xla = (np.asarray(x) for x in run)
    assert np.mean((ours > 0) == (xla > 0)) >= 0.9999
    assert np.abs(ours - xla)[(ours > 0) & (xla > 0)].max() < 1e-4


@pytest.mark.slow
def test_bench_baseline_is_a_valid_renderer():
    """The brute-force mjx.ray baseline (capsules) sees the same scene where capsule tops are out of view."""
    cfg = SMALL
    world = forest.generate(jax.random.PRNGKey(1), forest.WorldConfig())
    base, _ = bench.baseline_renderer(world, cfg)
    pos = jnp.array([[12.0, 0.5, 1.5], [25.0, -1.0, 1.2]])
    quat = jnp.array([[1.0, 0, 0, 0], [0.9801, 0.0, 0.0, 0.1987]])
    ours = jax.vmap(lambda p, q: depth.render_body(world, p, q, cfg))(pos, quat)
    ref = np.asarray(base(pos, quat))
    assert np.mean((np.asarray(ours) > 0) == (ref > 0)) >= 0.999
    both = (np.asarray(ours) > 0) & (ref > 0)
    assert np.abs(np.asarray(ours) - ref)[both].max() < 1e-3


def test_pallas_kernel_lowers_to_triton_for_a_gpu():
    """The kernel lowers for CUDA through Triton on this CPU-only machine, vmapped as the env uses it.
    Without Triton's compiler parameters Pallas would pick its Mosaic GPU backend, which rejects
    vmapped grids: this catches that, and any op Triton cannot lower, before a GPU run."""
    from envs import depth_pallas

    world = forest.generate(jax.random.PRNGKey(0), forest.WorldConfig())
    worlds = jax.tree.map(lambda x: jnp.stack([x, x]), world)
    pos, rot = _poses(np.random.default_rng(4), world, 2, tilt=0.3)

    def render(w, p, r):
        return depth_pallas.render_with_stats(w, p, r, SMALL, interpret=False)[0]

    lowered = jax.jit(jax.vmap(render)).trace(worlds, jnp.asarray(pos), jnp.asarray(rot))
    text = lowered.lower(lowering_platforms=("cuda",)).as_text()
    assert "__gpu$xla.gpu.triton" in text
