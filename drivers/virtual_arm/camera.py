"""The virtual arm's cameras: renders of the scene at the physics' current pose, and camera parameters.

`VirtualCamera` copies the pose out of the running physics under the virtual arm's lock (velocities
zeroed) into its own `mujoco.MjData`, so a render never holds up the motors, and renders that copy
through the scene's cameras (`meco_envs.arm_scene.ArmScene`).
"""

from __future__ import annotations

import threading

import mujoco
import numpy as np

from drivers.virtual_arm.physics import ArmPhysics
from meco_envs.arm_scene import ArmScene


class VirtualCamera:
    """Offscreen views of a running virtual arm (call from one thread only).

    Args:
        scene: The scene whose cameras render.
        physics: The running physics.
        lock: The lock the physics runs under.
    """

    def __init__(self, scene: ArmScene, physics: ArmPhysics, lock: threading.RLock) -> None:
        self._scene, self._physics, self._lock = scene, physics, lock
        self._data = mujoco.MjData(physics.model)

    def _snapshot(self) -> mujoco.MjData:
        with self._lock:
            self._data.qpos[:] = self._physics.data.qpos
            self._data.qvel[:] = 0.0
            self._data.time = self._physics.data.time
        mujoco.mj_forward(self._physics.model, self._data)
        return self._data

    def names(self) -> list[str]:
        """Cameras of the scene."""
        return self._scene.camera_names()

    def render(self, camera: str, height: int, width: int) -> np.ndarray:
        """RGB image uint8 (H, W, 3)."""
        return self._scene.render(self._snapshot(), camera, height, width)

    def render_depth(self, camera: str, height: int, width: int) -> np.ndarray:
        """Depth float32 (H, W) in metres."""
        return self._scene.render_depth(self._snapshot(), camera, height, width)

    def camera_params(self, camera: str, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
        """Intrinsics (3, 3) and camera-to-world extrinsics (4, 4), OpenCV axes."""
        return self._scene.camera_params(self._snapshot(), camera, height, width)

    def close(self) -> None:
        """Free the GL contexts."""
        self._scene.close()


__all__ = ["VirtualCamera"]
