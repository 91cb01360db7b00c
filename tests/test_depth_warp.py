"""envs.depth_warp (MJX's Warp renderer) against envs.depth on the same random scenes.

Two independent ray casters, a BVH tracer and our culled analytic one, must agree: hit or miss on at
least 99.9% of pixels and within 1 mm where both hit. Skipped where warp-lang is not installed.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import bench, camera, depth, forest

depth_warp = pytest.importorskip("envs.depth_warp")
if not depth_warp.available():
    pytest.skip("warp-lang is not installed", allow_module_level=True)


@pytest.mark.parametrize(
    "wcfg", [forest.WorldConfig(sparsity=10.0), forest.WorldConfig(layout="indoor")], ids=["forest", "indoor"]
)
def test_warp_backend_matches_the_analytic_renderer(wcfg):
    cam = camera.CameraConfig()
    b = 4
    worlds = jax.vmap(lambda k: forest.generate(k, wcfg))(jax.random.split(jax.random.key(3), b))
    pos, quat = bench._poses(jax.random.key(4), worlds, wcfg)
    cam_pos, cam_r = jax.vmap(lambda p, q: camera.camera_pose(p, q, cam))(pos, quat)
    ours = np.asarray(jax.vmap(lambda w, p, r: depth.render(w, p, r, cam))(worlds, cam_pos, cam_r))
    warp = np.asarray(depth_warp.WarpDepthRenderer(wcfg, cam, b)(worlds, cam_pos, cam_r))
    assert warp.shape == ours.shape == (b, cam.height, cam.width)
    hit_ours, hit_warp = ours > 0, warp > 0
    assert hit_ours.mean() > 0.3 and (ours[hit_ours] < 0.9 * cam.max_range).mean() > 0.1  # scenes see things
    assert np.mean(hit_ours == hit_warp) >= 0.999
    both = hit_ours & hit_warp
    assert np.max(np.abs(ours[both] - warp[both])) < 1e-3


def test_wrong_batch_is_a_clear_error():
    wcfg, cam = forest.WorldConfig(), camera.CameraConfig()
    r = depth_warp.WarpDepthRenderer(wcfg, cam, 2)
    worlds = jax.vmap(lambda k: forest.generate(k, wcfg))(jax.random.split(jax.random.key(0), 3))
    with pytest.raises(ValueError, match="built for 2 worlds, got a batch of 3"):
        r(worlds, jnp.zeros((3, 3)), jnp.broadcast_to(jnp.eye(3), (3, 3, 3)))
