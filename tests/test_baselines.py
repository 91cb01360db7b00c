"""envs.baselines: YOPO-style depth-image collision scoring and EGO-style map fusion, distance field
and closed loop, each against an independent float64 numpy or scipy reference."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from envs import camera, closed_loop, depth, forest
from envs import env as envlib
from envs.baselines import ego, yopo
from fpjax import statevec as sv

CAM = camera.CameraConfig()
YCFG = yopo.YopoConfig()
ECFG = ego.EgoConfig()
LEVEL = jnp.array([1.0, 0.0, 0.0, 0.0])  # level attitude: ego frame = world frame shifted to the drone
_render = jax.jit(lambda w, p, q: depth.render_body(w, p, q, CAM))


def _cam_rays():
    """Pixel-centre rays (forward component 1) in the camera frame from the intrinsics alone, float64."""
    f = 0.5 * CAM.width / math.tan(math.radians(CAM.hfov_deg) / 2)
    h0, w0 = CAM.resized_from_hw  # the D455's native image, resized to 160x96 without a crop
    fy = f * (CAM.height / h0) / (CAM.width / w0)
    u = (np.arange(CAM.width) + 0.5 - CAM.width / 2) / f
    v = (np.arange(CAM.height) + 0.5 - CAM.height / 2) / fy
    uu, vv = np.meshgrid(u, v)
    return np.stack([np.ones_like(uu), -uu, -vv], -1).reshape(-1, 3)


def _classify(img, pts, radius):
    table = yopo.min_table(jnp.asarray(img, jnp.float32), YCFG.max_window)
    cam_pos, cam_r = yopo.camera_in_ego(LEVEL, CAM)
    out = jax.jit(lambda t, p: yopo.classify(t, p, cam_pos, cam_r, radius, YCFG, CAM))(
        table, jnp.asarray(pts, jnp.float32)
    )
    return tuple(np.asarray(x) for x in out)


def _in_image(pts):
    c = pts - np.asarray(CAM.mount_pos)
    col = -c[:, 1] / c[:, 0] * CAM.focal + CAM.width / 2
    row = -c[:, 2] / c[:, 0] * CAM.focal_y + CAM.height / 2
    return (c[:, 0] > 0) & (col >= 0) & (col < CAM.width) & (row >= 0) & (row < CAM.height)


def _carve_hit(img, p, radius):
    """Exact: some pixel ray passes through the sphere and its observed surface lies before the ray
    leaves the sphere (the sphere reaches space behind what the camera saw)."""
    rays = _cam_rays()
    n = np.linalg.norm(rays, axis=1)
    rel = p - np.asarray(CAM.mount_pos)
    s = rays @ rel / n
    perp2 = rel @ rel - s * s
    t_far = (s + np.sqrt(np.maximum(radius**2 - perp2, 0.0))) / n  # in z-depth units
    d = img.reshape(-1).astype(np.float64)
    return bool(np.any((perp2 < radius**2) & (d > 0) & (d < t_far)))


def test_min_table_window_matches_bruteforce():
    rng = np.random.default_rng(0)
    img = rng.uniform(0.3, 6.0, (CAM.height, CAM.width)) * (rng.uniform(size=(CAM.height, CAM.width)) > 0.1)
    table = yopo.min_table(jnp.asarray(img, jnp.float32), YCFG.max_window)
    row, col = rng.integers(0, CAM.height, 300), rng.integers(0, CAM.width, 300)
    k = rng.integers(0, YCFG.max_window + 1, 300)
    got = np.asarray(
        yopo.window_min(table, jnp.asarray(row), jnp.asarray(col), jnp.asarray(k), YCFG.max_window)
    )
    padded = np.pad(np.where(img > 0, img, yopo.FREE), YCFG.max_window, constant_values=yopo.FREE)
    m = YCFG.max_window
    ref = [
        padded[r - q + m : r + q + m + 1, c - q + m : c + q + m + 1].min()
        for r, c, q in zip(row, col, k, strict=True)
    ]
    np.testing.assert_array_equal(got, np.asarray(ref, np.float32))


def test_yopo_wall_matches_plane_geometry():
    # A wall across the view 3.9 m ahead (face at x = 3.9), much wider and taller than the footprints.
    wall = ([[4.0, 0.0, 1.5]], [[0.1, 8.0, 3.0]], [0.0])
    world = forest.from_arrays([0, 0, 1.5], [40, 0, 1.5], boxes=wall)
    img = np.asarray(_render(world, jnp.array([0.0, 0.0, 1.5]), LEVEL))
    rng = np.random.default_rng(1)
    pts = rng.uniform([0.8, -2.0, -0.5], [5.0, 2.0, 0.8], (3000, 3))
    r = 0.3
    hit, unknown = _classify(img, pts, r)
    gap = 3.9 - pts[:, 0]  # distance to the wall plane
    clear = np.abs(gap - r) > 1e-3
    keep = _in_image(pts) & clear
    np.testing.assert_array_equal(hit[keep], (gap < r)[keep])
    assert not unknown[keep].any()


def test_yopo_cylinder_matches_exact_carving():
    trunk = np.array([3.0, 0.4, 0.25])  # drone at the origin, 1.5 m up
    world = forest.from_arrays([0, 0, 1.5], [40, 0, 1.5], trees_Nx3=[trunk])
    img = np.asarray(_render(world, jnp.array([0.0, 0.0, 1.5]), LEVEL))
    rng = np.random.default_rng(2)
    pts = rng.uniform([1.0, -2.5, -1.0], [5.5, 2.5, 1.0], (1500, 3))
    pts = pts[_in_image(pts)]
    r = 0.3
    hit, _ = _classify(img, pts, r)
    exact = np.array([_carve_hit(img, p, r) for p in pts])
    # Sound: every sphere that truly reaches behind the observed surface is flagged ...
    assert exact.sum() > 50 and not (exact & ~hit).any()
    # ... and every sphere touching the trunk (true geometry, float64) is among them.
    touching = np.hypot(pts[:, 0] - trunk[0], pts[:, 1] - trunk[1]) - trunk[2] < r
    assert touching.sum() > 20 and not (touching & ~hit).any()
    # Conservative within a bounded radius: the square window reaches sqrt(2) k off centre with k up to
    # rho + 1.5 px, and every ray in it is held to depth z + r, so r' = r sqrt(1 + 2 (k / rho)^2) < 2.5 r
    # for rho >= 4 px (every point here).
    loose = np.array([_carve_hit(img, p, 2.5 * r) for p in pts[hit]])
    assert loose.all()


def test_yopo_unknown_outside_view_and_range():
    img = np.zeros((CAM.height, CAM.width), np.float32)  # nothing within range
    pts = np.array([[2.0, 0.0, 0.0], [2.0, 3.0, 0.0], [7.0, 0.0, 0.0], [0.2, 0.5, 0.0], [-1.0, 0.0, 0.0]])
    hit, unknown = _classify(img, pts, 0.3)
    assert not hit.any()
    np.testing.assert_array_equal(unknown, [False, True, True, False, False])  # the last two: too near


SCENE = forest.from_arrays(
    [0, 0, 1.5],
    [40, 0, 1.5],
    trees_Nx3=[[8.0, 1.0, 0.25], [9.5, -1.2, 0.2], [7.0, -0.3, 0.15], [11.0, 0.5, 0.3]],
    boxes=([[10.0, 2.8, 1.0], [8.5, -2.5, 0.1]], [[0.3, 0.6, 1.0], [0.4, 0.4, 0.1]], [0.3, 0.0]),
)  # the second box is a 0.2 m slab on the ground: it fills the lowest layer only


def _ref_voxels(img, pos, yaw, origin):
    """Voxels holding a return: float64 back-projection from the intrinsics."""
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # level body: camera = body axes
    cam = np.asarray(pos, np.float64) + rot @ np.asarray(CAM.mount_pos)
    d = img.reshape(-1).astype(np.float64)
    pts = cam + (d[:, None] * _cam_rays()) @ rot.T
    ixy = np.floor(pts[:, :2] / ECFG.cell).astype(int) - origin
    iz = np.floor((pts[:, 2] - ECFG.z0) / ECFG.layer_h).astype(int)
    idx = np.concatenate([ixy, iz[:, None]], 1)[d > 0]
    idx = idx[np.all((idx >= 0) & (idx < [ECFG.cells, ECFG.cells, ECFG.layers]), 1)]
    return {tuple(i) for i in idx}


def _voxel_centres(idx_Px3, origin, cfg=ECFG):
    xy = (idx_Px3[:, :2] + np.asarray(origin) + 0.5) * cfg.cell
    return np.concatenate([xy, cfg.z0 + (idx_Px3[:, 2:] + 0.5) * cfg.layer_h], 1)


def test_ego_fusion_marks_the_obstacles_seen():
    poses = [(np.array([4.0, 0.3, 1.5]), 0.15), (np.array([5.3, -0.4, 1.6]), -0.25)]
    m = ego.empty_map(jnp.asarray(poses[0][0], jnp.float32), ECFG)
    ref, prev_origin = set(), None
    fuse = jax.jit(lambda m, img, p, q: ego.fuse(m, img, p, q, CAM, ECFG))
    for pos, yaw in poses:
        p, q = jnp.asarray(pos, jnp.float32), sv.yaw_quat(jnp.float32(yaw))
        img = _render(SCENE, p, q)
        m = fuse(m, img, p, q)
        origin = np.floor(pos[:2] / ECFG.cell).astype(int) - ECFG.cells // 2
        np.testing.assert_array_equal(np.asarray(m.origin_x2), origin)
        # Earlier voxels move with the re-centred grid: re-index the reference the same way.
        shift = origin - (origin if prev_origin is None else prev_origin)
        ref = {(i - shift[0], j - shift[1], k) for i, j, k in ref} | _ref_voxels(
            np.asarray(img), pos, yaw, origin
        )
        ref = {c for c in ref if 0 <= c[0] < ECFG.cells and 0 <= c[1] < ECFG.cells}
        prev_origin = origin
    occ = np.asarray(ego.occupied(m, ECFG))
    assert occ.shape == (ECFG.cells, ECFG.cells, ECFG.layers)
    got = {tuple(i) for i in np.argwhere(occ)}
    # float32 vs float64 back-projection may put a return on the other side of a voxel face.
    assert len(got ^ ref) <= max(1, 0.02 * len(ref)) and len(ref) > 100
    # Geometry: every marked voxel centre lies within half a voxel diagonal of an obstacle's surface.
    centres = _voxel_centres(np.argwhere(occ), origin)
    clear = jax.vmap(lambda p: forest.clearance(SCENE, p))(jnp.asarray(centres, jnp.float32))
    half_diag = 0.5 * math.sqrt(2 * ECFG.cell**2 + ECFG.layer_h**2)
    assert np.all(np.asarray(clear) <= half_diag + 1e-3)
    # Every trunk in view has its front voxel at flight height marked; the ground slab only its layer.
    layer = int((1.5 - ECFG.z0) // ECFG.layer_h)
    for x, y, r in [(8.0, 1.0, 0.25), (9.5, -1.2, 0.2), (7.0, -0.3, 0.15)]:
        front = np.floor(np.array([x - r + 0.02, y]) / ECFG.cell).astype(int) - origin
        assert occ[front[0], front[1], layer]
    low = np.floor(np.array([8.5, -2.5]) / ECFG.cell).astype(int) - origin
    assert occ[low[0], low[1], 0] and not occ[low[0], low[1], 1:].any()


def test_distance_field_matches_scipy():
    """Against scipy's exact EDT on the anisotropic voxels, wherever it is within the truncation."""
    cfg = dataclasses.replace(ECFG, cells=40)
    rng = np.random.default_rng(3)
    occ = rng.uniform(size=(cfg.cells, cfg.cells, cfg.layers)) < 0.004
    occ[18:26, 20:23, 3:9] = True  # a solid block, so the inside distances exceed one voxel
    got = np.asarray(ego.distance_field(jnp.asarray(occ), cfg))
    spacing = (cfg.cell, cfg.cell, cfg.layer_h)
    ref = np.minimum(ndimage.distance_transform_edt(~occ, sampling=spacing), cfg.trunc_m) - np.minimum(
        ndimage.distance_transform_edt(occ, sampling=spacing), cfg.trunc_m
    )
    np.testing.assert_allclose(got, ref, atol=1e-4)
    assert (ref >= cfg.trunc_m).mean() > 0.1 and (ref < 0).any()  # the case covers far, near and inside
    empty = np.asarray(ego.distance_field(jnp.zeros((cfg.cells, cfg.cells, cfg.layers), bool), cfg))
    np.testing.assert_allclose(empty, cfg.trunc_m)


def test_sample_field_is_trilinear():
    n, nz = ECFG.cells, ECFG.layers
    origin = jnp.array([-50, 7], jnp.int32)
    i, j, k = np.meshgrid(np.arange(n), np.arange(n), np.arange(nz), indexing="ij")
    cx, cy = (i + origin[0] + 0.5) * ECFG.cell, (j + origin[1] + 0.5) * ECFG.cell
    cz = ECFG.z0 + (k + 0.5) * ECFG.layer_h

    def f(x, y, z):  # trilinear: interpolation is exact
        return 0.3 * x - 0.7 * y + 0.1 * x * y + 0.5 * z - 0.2 * x * z + 0.05 * x * y * z

    rng = np.random.default_rng(4)
    pts = rng.uniform([cx.min(), cy.min(), cz.min()], [cx.max(), cy.max(), cz.max()], (200, 3))
    field = jnp.asarray(f(cx, cy, cz), jnp.float32)
    got = np.asarray(ego.sample_field(field, origin, jnp.asarray(pts, jnp.float32), ECFG))
    np.testing.assert_allclose(got, f(*pts.T), atol=2e-3)
    # Above the top slab's centre: the top slab's value; outside the columns: the truncation (free).
    top = pts.copy()
    top[:, 2] = 9.0
    got_top = np.asarray(ego.sample_field(field, origin, jnp.asarray(top, jnp.float32), ECFG))
    np.testing.assert_allclose(got_top, f(top[:, 0], top[:, 1], cz.max()), atol=2e-3)
    out = np.asarray(ego.sample_field(field, origin, jnp.array([[1e3, 0.0, 1.5]]), ECFG))
    assert out[0] == ECFG.trunc_m


def _straight_context(speed=4.0):
    """A hover-free straight flight along +x at exactly representable, evenly spaced control points:
    every sampled acceleration is exactly zero (what TF32 rounding on a GPU produced in flight)."""
    T = ECFG.horizon_s
    v0, a0 = jnp.array([7.0 / T, 0.0, 0.0]), jnp.zeros(3)
    free = jnp.array([[float(k), 0.0, 0.0] for k in range(3, 8)])
    field = jnp.full((ECFG.cells, ECFG.cells, ECFG.layers), ECFG.trunc_m)  # free everywhere
    origin, pos = jnp.array([-50, -50], jnp.int32), jnp.array([0.0, 0.0, 1.5])
    goal = jnp.array([30.0, 0.0, 0.0])
    ctx = ego.Context(field, origin, pos, jnp.float32(0.0), v0, a0, goal, jnp.float32(speed))
    return free, ctx


def test_ego_cost_gradient_is_finite_where_acceleration_is_zero():
    free, ctx = _straight_context()
    ctrl = jnp.concatenate([jnp.zeros((1, 3)), jnp.array([[1.0, 0, 0], [2.0, 0, 0]]), free])
    acc = np.asarray(ego.bz.acceleration(ctrl, jnp.linspace(0.1, ECFG.horizon_s, 8), ECFG.horizon_s))
    assert np.all(acc == 0.0)  # the case itself
    f = jax.jit(lambda x: ego.cost(x, ctx, ECFG)[0])
    g = np.asarray(jax.grad(lambda x: ego.cost(x, ctx, ECFG)[0])(free))
    assert np.isfinite(g).all()
    # Against central differences (the hinges are inactive here, so the cost is smooth).
    h, fd = 1e-2, np.zeros_like(g)
    for idx in np.ndindex(*g.shape):
        e = jnp.zeros_like(free).at[idx].set(h)
        fd[idx] = (float(f(free + e)) - float(f(free - e))) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=0.05, atol=2e-3 * np.abs(fd).max())


def test_ego_optimize_never_returns_a_non_finite_start():
    free, ctx = _straight_context()
    x_ref, c_ref = ego.optimize(free[None], ctx, ECFG)
    nan_start = jnp.full_like(free, jnp.nan)
    x, c = ego.optimize(jnp.stack([nan_start, free]), ctx, ECFG)
    np.testing.assert_allclose(np.asarray(x), np.asarray(x_ref), rtol=1e-6)
    assert float(c) == pytest.approx(float(c_ref), rel=1e-6)


def _blind(state, odometry: bool):
    """The state with the world (and, unless odometry, the vehicle's physics state) set to NaN."""

    def nan(x):
        return jnp.full_like(x, jnp.nan) if jnp.issubdtype(x.dtype, jnp.floating) else x

    state = dataclasses.replace(state, world=jax.tree.map(nan, state.world))
    return state if odometry else dataclasses.replace(state, data=jax.tree.map(nan, state.data))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["yopo", "ego"])
def test_closed_loop_progress_from_onboard_sensing(name):
    p = yopo.planner() if name == "yopo" else ego.planner()
    odo = name == "ego"
    blind = closed_loop.Planner(
        lambda s: p.init(_blind(s, odo)), lambda m, s, k: p.plan(m, _blind(s, odo), k)
    )  # a planner that touched the world (or YOPO the physics state) would output NaN
    cfg = envlib.EnvConfig(world=forest.WorldConfig(sparsity=15.0))
    state = closed_loop.reset_episodes(jax.random.split(jax.random.key(5), 2), jnp.full((2,), 4.0), cfg)
    final, trace = jax.jit(lambda s, k: closed_loop.run(blind, s, k, 40, record=True))(
        state, jax.random.key(0)
    )
    assert np.isfinite(np.asarray(trace["ctrl_ego"])).all()
    assert not np.asarray(final.status.collision).any()
    assert np.all(np.asarray(final.metrics.progress) > 0.3)  # 40 replans = 4 s at up to 4 m/s of 40 m


def test_ego_flies_over_low_obstacles_and_sees_branches_at_its_height():
    """A rock whose top is 1.1 m below the drone fills low voxels only (the field at flight height
    above it stays clear); a branch across the route at flight height blocks its own layer."""
    world = forest.from_arrays(
        [0, 0, 1.5], [40, 0, 1.5], boxes=([[4.0, 0.8, 0.2]], [[0.4, 0.4, 0.2]], [0.0]),
        caps=([[5.0, -1.5, 1.5]], [[5.0, -0.3, 1.5]], [0.05]),
    )  # fmt: skip
    p, q = jnp.array([0.0, 0.0, 1.5], jnp.float32), sv.yaw_quat(jnp.float32(0.0))
    m = ego.fuse(ego.empty_map(p, ECFG), _render(world, p, q), p, q, CAM, ECFG)
    occ = np.argwhere(np.asarray(ego.occupied(m, ECFG)))
    c = _voxel_centres(occ, np.asarray(m.origin_x2))
    rock, branch = np.abs(c[:, 1] - 0.8) < 0.45, c[:, 1] < -0.2
    assert rock.sum() > 3 and c[rock, 2].max() < 0.4 + 0.5 * ECFG.layer_h
    assert branch.sum() > 3 and np.all(np.abs(c[branch, 2] - 1.5) < 0.1 + ECFG.layer_h)
    field = ego.distance_field(ego.occupied(m, ECFG), ECFG)
    probe = jnp.array([[4.0, 0.8, 1.5], [5.0, -0.9, 1.5], [5.0, -0.9, 2.3]], jnp.float32)
    above_rock, on_branch, over_branch = np.asarray(ego.sample_field(field, m.origin_x2, probe, ECFG))
    assert above_rock > 0.9 and on_branch < 0.2 and over_branch > 0.6
