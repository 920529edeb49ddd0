"""The env's scenes for a simulator that steps its own physics: the one interface the CAN virtual arm uses.

`ArmScene` hands such a simulator what it needs from `meco_envs`, and nothing more: the compiled
model (a task scene from `meco_envs.scene.build_task_model`, or the bare arm on a floor with a
``front`` camera), the cubes' sampled start poses, the privileged cube state and the task's running
metrics, and the scene's cameras (offscreen images, depth, OpenCV camera parameters). The caller owns
the `mujoco.MjData`, steps it, and passes it in.
"""

from __future__ import annotations

import mujoco
import numpy as np

from meco_envs.cameras import RendererPool, camera_id, extrinsics, intrinsics
from meco_envs.errors import SceneError
from meco_envs.probe import SceneProbe
from meco_envs.scene import CONTROL_HZ, build_task_model
from meco_envs.tasks import TaskMetrics, TaskTracker, sample_start_poses
from robots.arx_r5 import MJCF_PATH


def _bare_arm_model() -> mujoco.MjModel:
    """The arm MJCF on a floor with a light and a ``front`` camera (no task objects)."""
    spec = mujoco.MjSpec.from_file(str(MJCF_PATH))
    spec.visual.quality.shadowsize = 0
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2.0, 2.0, 0.1], pos=[0, 0, -0.001])
    spec.worldbody.add_light(name="light", pos=[0.3, -0.3, 1.5], dir=[0.0, 0.2, -1.0], castshadow=False)
    spec.worldbody.add_camera(name="front", pos=[0.9, 0.0, 0.5], xyaxes=[0, 1, 0, -0.5, 0, 0.9], fovy=45.0)
    return spec.compile()


class ArmScene:
    """A task scene (or the bare arm) for an external simulator.

    Args:
        task: ``"stack"``, ``"sort"``, or None for the bare arm.
        randomized: Build the randomized task scene.
        seed: Seed of the scene randomization.
    """

    METRICS_PERIOD_S = 1.0 / CONTROL_HZ
    """How often (simulated s) `update_metrics` should be called: the env scores at its control rate."""

    def __init__(self, task: str | None = None, randomized: bool = False, seed: int = 0) -> None:
        self.task = task
        if task is None:
            self.model = _bare_arm_model()
            self._probe = self._tracker = None
        else:
            self.model = build_task_model(task, randomized, np.random.default_rng(seed))
            self._probe = SceneProbe(self.model, task)
            self._tracker = TaskTracker(task)
        self._renderers: RendererPool | None = None

    # -- task state ------------------------------------------------------------------
    def place_cubes(self, data: mujoco.MjData, rng: np.random.Generator) -> None:
        """Put the cubes at freshly sampled start poses (nothing for the bare arm); the caller runs mj_forward."""
        if self._probe is not None:
            self._probe.place_cubes(data, *sample_start_poses(self.task, rng))

    def environment_state(self, data: mujoco.MjData) -> np.ndarray:
        """Privileged cube state float32 (24,) as the env reports it.

        Raises:
            SceneError: The bare arm has no cubes.
        """
        if self._probe is None:
            raise SceneError("environment_state needs a task scene")
        return self._probe.environment_state(data)

    def update_metrics(self, data: mujoco.MjData) -> None:
        """Score the current state (call every `METRICS_PERIOD_S` of simulated time)."""
        if self._tracker is not None:
            self._tracker.update(self._probe.cube_state(data), float(data.time))

    def metrics(self) -> TaskMetrics | None:
        """The task's metrics so far (None for the bare arm)."""
        return None if self._tracker is None else self._tracker.metrics()

    # -- cameras ---------------------------------------------------------------------
    def camera_names(self) -> list[str]:
        """Cameras of the scene."""
        return [self.model.camera(i).name for i in range(self.model.ncam)]

    def _camera(self, name: str) -> int:
        if self._renderers is None:
            self._renderers = RendererPool(self.model)
        return camera_id(self.model, name)

    def render(self, data: mujoco.MjData, camera: str, height: int, width: int) -> np.ndarray:
        """RGB image uint8 (H, W, 3) of ``data`` from a scene camera (one thread only)."""
        cam = self._camera(camera)
        return self._renderers.rgb(data, cam, height, width)

    def render_depth(self, data: mujoco.MjData, camera: str, height: int, width: int) -> np.ndarray:
        """Depth float32 (H, W) in metres of ``data`` from a scene camera."""
        cam = self._camera(camera)
        return self._renderers.depth(data, cam, height, width)

    def camera_params(self, data: mujoco.MjData, camera: str, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
        """Intrinsics (3, 3) and camera-to-world extrinsics (4, 4), OpenCV axes."""
        cam = self._camera(camera)
        return intrinsics(self.model, cam, height, width), extrinsics(data, cam)

    def close(self) -> None:
        """Free the GL contexts (renders create them again)."""
        if self._renderers is not None:
            self._renderers.close()
            self._renderers = None


__all__ = ["ArmScene"]
