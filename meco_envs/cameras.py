"""Lazy offscreen rendering and pinhole camera parameters.

GL contexts are created on the first render call, never in a constructor, so
envs built before a fork (Gymnasium's async vector env) do not share one.
Camera parameters use the OpenCV convention: intrinsics K with the principal
point at the image centre in pixel-centre coordinates, extrinsics
camera-to-world with x right, y down, z forward (MuJoCo cameras look along -z
with y up, hence the axis flip).
"""

from __future__ import annotations

import os

import mujoco
import numpy as np

from meco_envs.errors import SceneError

_MJ_TO_CV = np.diag([1.0, -1.0, -1.0])

# Process that created the first GL context. A forked child cannot use the
# parent's EGL / Mesa state (its render threads do not survive the fork) and
# would hang on its first render, so it gets a clear error instead.
_GL_OWNER_PID: int | None = None


def camera_id(model: mujoco.MjModel, name: str) -> int:
    """Id of camera `name`, or `SceneError` listing the cameras."""
    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    if cam < 0:
        names = [model.camera(i).name for i in range(model.ncam)]
        raise SceneError(f"camera must be one of {names}, got {name!r}")
    return cam


def intrinsics(model: mujoco.MjModel, cam: int, height: int, width: int) -> np.ndarray:
    """Pinhole matrix K (3, 3) in pixels for camera `cam` rendered at height x width.

    MuJoCo's ``fovy`` is the vertical field of view and pixels are square.
    """
    fovy_rad = np.deg2rad(model.cam_fovy[cam])
    focal = 0.5 * height / np.tan(0.5 * fovy_rad)
    return np.array(
        [[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0], [0.0, 0.0, 1.0]]
    )


def extrinsics(data: mujoco.MjData, cam: int) -> np.ndarray:
    """Camera-to-world transform (4, 4), OpenCV axes (x right, y down, z forward)."""
    pose = np.eye(4)
    pose[:3, :3] = data.cam_xmat[cam].reshape(3, 3) @ _MJ_TO_CV
    pose[:3, 3] = data.cam_xpos[cam]
    return pose


class RendererPool:
    """One `mujoco.Renderer` per image size, created on first use.

    Args:
        model: Model to render.
    """

    def __init__(self, model: mujoco.MjModel) -> None:
        self._model = model
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self._options = mujoco.MjvOption()
        # Site and joint decorations are for debugging, not for observations.
        self._options.sitegroup[:] = 0

    def _get(self, height: int, width: int) -> mujoco.Renderer:
        global _GL_OWNER_PID
        key = (int(height), int(width))
        if key not in self._renderers:
            if _GL_OWNER_PID is not None and _GL_OWNER_PID != os.getpid():
                raise SceneError(
                    "this process was forked after its parent had rendered (GL state cannot "
                    "cross a fork); create vector envs before rendering in the parent, or use "
                    "gymnasium.make_vec(..., vector_kwargs={'context': 'spawn'})"
                )
            _GL_OWNER_PID = os.getpid()
            self._renderers[key] = mujoco.Renderer(self._model, height=key[0], width=key[1])
        return self._renderers[key]

    def rgb(self, data: mujoco.MjData, cam: int, height: int, width: int) -> np.ndarray:
        """Colour image uint8 (H, W, 3) from camera `cam`."""
        renderer = self._get(height, width)
        renderer.update_scene(data, camera=cam, scene_option=self._options)
        return renderer.render()

    def _render_mode(self, data: mujoco.MjData, cam: int, height: int, width: int, mode: str) -> np.ndarray:
        """One render with the renderer switched to `mode` ("depth" or "segmentation") and back."""
        renderer = self._get(height, width)
        renderer.update_scene(data, camera=cam, scene_option=self._options)
        getattr(renderer, f"enable_{mode}_rendering")()
        try:
            return renderer.render()
        finally:
            getattr(renderer, f"disable_{mode}_rendering")()

    def depth(self, data: mujoco.MjData, cam: int, height: int, width: int) -> np.ndarray:
        """Depth float32 (H, W) in metres along the optical axis from camera `cam`."""
        depth = self._render_mode(data, cam, height, width, "depth")
        return depth.astype(np.float32, copy=False)

    def segmentation(self, data: mujoco.MjData, cam: int, height: int, width: int) -> np.ndarray:
        """Geom ids int32 (H, W) seen from camera `cam` (-1 for background)."""
        seg = self._render_mode(data, cam, height, width, "segmentation")
        geom_ids = np.where(seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM, seg[..., 0], -1)
        return geom_ids.astype(np.int32)

    def close(self) -> None:
        """Free every GL context."""
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers = {}
