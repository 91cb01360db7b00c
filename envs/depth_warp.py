"""Second depth backend: MuJoCo MJX's Warp batch renderer (`mjx.create_render_context`, impl='warp').

Optional: it needs warp-lang (`pip install -e '.[warp]'`; it runs on the CPU too). It renders the
same scenes as `envs.depth` (the reference backend, used by `envs.env`) and exists to cross-check it
against an independent ray tracer with a BVH (tests/test_depth_warp.py) and to be timed beside it
(`python -m envs.bench --warp=true`).

One MjModel serves a batch of B different worlds: a ground plane, `n_trees` cylinder slots and
`n_boxes` box slots of the WorldConfig, and one camera on a mocap body. Per world, the slots' poses go
in through `Data.geom_xpos`/`geom_xmat` and their sizes through a per-world `Model.geom_size`
(B, G, 3); the scene BVH is refit to them before each render. Padding slots sit far below the ground,
where no ray from above it reaches. The camera's intrinsics are `CameraConfig.focal` and `focal_y` in
pixels, so pixels are those of `envs.camera.pixel_dirs`. Output is planar z-depth, 0.0 beyond `max_range`,
exactly the convention of `envs.depth`.

Warp sizes its buffers for a fixed world count, so a renderer is built for B worlds and is not
vmapped; call it on (B, ...) arrays, inside or outside `jax.jit`. Shapes: B worlds, G geoms, H x W.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs import forest
from envs.camera import CameraConfig

_HI = jax.lax.Precision.HIGHEST  # true float32 dots: a GPU's default rounds them to TF32 (fpjax.bernstein)

_ZNEAR_M = 1.0e-3  # m, the renderer's near plane: below any camera-to-obstacle distance we fly at
_BURIED_Z = -1.0e3  # m, where padding slots go: below the ground plane, invisible from above it
# MuJoCo cameras look along their -z with +y up, so camera x = -left, y = up, z = -forward.
_OURS_TO_MJ = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]], np.float32).T


def available() -> bool:
    try:
        import warp  # noqa: F401
    except ImportError:
        return False
    return True


def _quiet_warp() -> None:
    """Warnings and errors only: warp's start-up banner and per-module 'load took N ms' lines are info."""
    import warp

    if hasattr(warp, "LOG_WARNING"):
        warp.config.log_level = max(warp.config.log_level, warp.LOG_WARNING)


def scene_xml(wcfg: forest.WorldConfig, cam: CameraConfig) -> str:
    """The shared MJCF: ground, tree and box slots (placeholder sizes), a mocap camera."""
    if wcfg.rich:  # its slots are cylinders and boxes only
        raise ValueError("envs.depth_warp renders trunk and box slots only: WorldConfig.rich worlds "
                         "(capsules) need envs.depth or envs.depth_pallas")  # fmt: skip
    geoms = ['<geom name="ground" type="plane" size="0 0 1"/>']
    geoms += [f'<geom name="tree{i}" type="cylinder" size="0.3 1" pos="0 0 {_BURIED_Z}"/>' for i in
              range(wcfg.n_trees)]  # fmt: skip
    geoms += [f'<geom name="box{i}" type="box" size="0.5 0.5 0.5" pos="0 0 {_BURIED_Z}"/>' for i in
              range(wcfg.n_boxes)]  # fmt: skip
    body = "\n    ".join(geoms)
    # The Warp renderer clips depth to [znear, zfar] * stat.extent, and the extent MuJoCo computes
    # here is set by the buried padding slots (about 1 km), which would hide everything nearer than
    # ~10 m: give it a unit extent and metric near/far planes instead.
    zfar = 4.0 * cam.max_range
    # A sensor one length unit per pixel with focal lengths in pixels: MuJoCo's intrinsic camera,
    # which (unlike fovy) allows the unequal focal lengths of a resized image.
    intrinsics = (
        f'resolution="{cam.width} {cam.height}" sensorsize="{cam.width} {cam.height}" '
        f'focalpixel="{cam.focal!r} {cam.focal_y!r}"'
    )
    return f"""<mujoco model="depth_warp">
  <statistic extent="1" center="0 0 0"/>
  <visual><map znear="{_ZNEAR_M!r}" zfar="{zfar!r}"/></visual>
  <worldbody>
    {body}
    <body name="camera" mocap="true">
      <camera name="depth" {intrinsics}/>
    </body>
  </worldbody>
</mujoco>
"""


class WarpDepthRenderer:
    """`renderer(worlds_B, cam_pos_Bx3, cam_R_Bx3x3) -> depth (B, H, W)` through MJX's Warp renderer."""

    def __init__(self, wcfg: forest.WorldConfig, cam: CameraConfig, n_worlds: int):
        if not available():
            raise ImportError("envs.depth_warp needs warp-lang: pip install -e '.[warp]'")
        if n_worlds < 1:
            raise ValueError(f"WarpDepthRenderer n_worlds={n_worlds!r} must be >= 1")
        _quiet_warp()
        self.wcfg, self.cam, self.n_worlds = wcfg, cam, n_worlds
        self.mjm = mujoco.MjModel.from_xml_string(scene_xml(wcfg, cam))
        self.ctx = mjx.create_render_context(
            self.mjm,
            nworld=n_worlds,
            cam_res=(cam.width, cam.height),
            render_rgb=False,
            render_depth=True,
            use_textures=False,
            use_shadows=False,
        )
        self.model = mjx.put_model(self.mjm, impl="warp")
        data = mjx.make_data(self.mjm, impl="warp")
        self._data = jax.vmap(lambda _: data)(jnp.arange(n_worlds))  # one Data per world

    def _geoms(self, worlds: forest.World):
        """Per-world geom positions, rotations (as matrices and as quaternions) and sizes.

        Shapes (B, G, 3), (B, G, 3, 3), (B, G, 4), (B, G, 3). MuJoCo 4.1's renderer reads the
        orientation from the quaternion (`Data._impl.geom_xquat`); the matrix is kept consistent.
        """
        b = worlds.trees_Nx3.shape[0]
        h = jnp.broadcast_to(worlds.tree_h, (b,))
        half_h_BxN = jnp.broadcast_to(h[:, None] / 2, worlds.trees_Nx3.shape[:2])
        tree_pos = jnp.concatenate([worlds.trees_Nx3[..., :2], half_h_BxN[..., None]], -1)
        tree_pos = jnp.where(worlds.tree_valid_N[..., None], tree_pos, jnp.array([0.0, 0.0, _BURIED_Z]))
        tree_size = jnp.stack([worlds.trees_Nx3[..., 2], half_h_BxN, jnp.zeros_like(half_h_BxN)], -1)
        buried = jnp.array([0.0, 0.0, _BURIED_Z])
        box_pos = jnp.where(worlds.box_valid_M[..., None], worlds.box_center_Mx3, buried)
        c, s = jnp.cos(worlds.box_yaw_M), jnp.sin(worlds.box_yaw_M)
        z, o = jnp.zeros_like(c), jnp.ones_like(c)
        box_rot = jnp.stack(
            [jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1), jnp.stack([z, z, o], -1)], -2
        )
        n_tree = worlds.trees_Nx3.shape[1]
        eye = jnp.broadcast_to(jnp.eye(3), (b, 1 + n_tree, 3, 3))
        ground = jnp.zeros((b, 1, 3))
        plane_size = jnp.broadcast_to(jnp.asarray(self.mjm.geom_size[0], jnp.float32), (b, 1, 3))
        half = 0.5 * worlds.box_yaw_M
        box_quat = jnp.stack([jnp.cos(half), z, z, jnp.sin(half)], -1)  # (w, x, y, z), a yaw about z
        unit_quat = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0, 0.0]), (b, 1 + n_tree, 4))
        pos = jnp.concatenate([ground, tree_pos, box_pos], 1)
        rot = jnp.concatenate([eye, box_rot], 1)
        quat = jnp.concatenate([unit_quat, box_quat], 1)
        size = jnp.concatenate([plane_size, tree_size, worlds.box_half_Mx3], 1)
        f32 = jnp.float32
        return pos.astype(f32), rot.astype(f32), quat.astype(f32), size.astype(f32)

    def __call__(self, worlds: forest.World, cam_pos_Bx3, cam_R_Bx3x3):
        b = cam_pos_Bx3.shape[0]
        if b != self.n_worlds:
            raise ValueError(f"WarpDepthRenderer was built for {self.n_worlds} worlds, got a batch of {b}")
        pos, rot, quat, size = self._geoms(worlds)
        model = self.model.replace(geom_size=size)
        cam_xmat = jnp.einsum(
            "bij,jk->bik", cam_R_Bx3x3.astype(jnp.float32), jnp.asarray(_OURS_TO_MJ), precision=_HI
        )
        data = self._data.replace(
            geom_xpos=pos,
            geom_xmat=rot,
            cam_xpos=cam_pos_Bx3.astype(jnp.float32)[:, None],
            cam_xmat=cam_xmat[:, None],
        )
        if hasattr(data._impl, "geom_xquat"):  # MJX 4.1 renders from it; 3.x read geom_xmat
            data = data.tree_replace({"_impl.geom_xquat": quat})
        handle = self.ctx.pytree()
        data = mjx.refit_bvh(model, data, handle)
        _, depth, _ = mjx.render(model, data, handle)
        depth = depth.reshape(b, self.cam.height, self.cam.width)
        return jnp.where((depth > 0) & (depth <= self.cam.max_range), depth, 0.0)
