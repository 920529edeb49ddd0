"""Recorded states rendered again under fresh visual randomization.

A demonstration keeps one draw of colours, textures, light and camera jitter for all its frames, so a vision
model trained on its frames sees one look per episode. Re-rendering the recorded states (arm joints, gripper
width, cube poses) under a new draw per frame gives frames whose cube poses are the recorded ones and whose looks
are new, without running the expert again. The distractors are re-drawn too; their spots keep clear of the cubes'
workspace (`meco_envs.scene`).
"""

from __future__ import annotations

from typing import NamedTuple

import mujoco
import numpy as np

from meco_envs import cameras as cam_utils
from meco_envs.errors import SceneError
from meco_envs.probe import SceneProbe
from meco_envs.scene import NominalScene, build_scene_spec, randomize_scene


class RelitFrames(NamedTuple):
    """Frames of recorded states under new looks, with the calibration each was rendered with."""

    images: np.ndarray  # uint8 (N, H, W, 3)
    intrinsics: np.ndarray  # float64 (N, 3, 3)
    extrinsics: np.ndarray  # float64 (N, 4, 4), camera-to-base, OpenCV axes (the jittered camera's pose)


class Relighter:
    """Renders recorded (agent_pos, environment_state) pairs of a task's randomized scene, one draw per frame.

    Args:
        task: ``"stack"`` or ``"sort"``.
        camera: The camera to render.
        size: Image (height, width) in pixels.
    """

    def __init__(self, task: str, camera: str = "front", size: tuple[int, int] = (96, 96)) -> None:
        self.model = build_scene_spec(task, randomized=True).compile()
        self.data = mujoco.MjData(self.model)
        self.probe = SceneProbe(self.model, task)
        self._nominal = NominalScene.from_model(self.model, self.probe.handles)
        self._cam = cam_utils.camera_id(self.model, camera)
        self._renderers = cam_utils.RendererPool(self.model)
        self.size = (int(size[0]), int(size[1]))

    def set_state(self, agent_pos: np.ndarray, environment_state: np.ndarray) -> None:
        """Pose the arm, fingers and cubes as recorded (kinematics only: nothing is simulated)."""
        p = self.probe
        self.data.qpos[p.arm_qpos] = agent_pos[:6]
        self.data.qpos[p.finger_qpos] = 0.5 * float(agent_pos[6])  # coupled fingers share the width
        cubes = np.asarray(environment_state, dtype=np.float64).reshape(3, 8)[:, :7]
        for adr, pose in zip(p.handles.cube_qpos, cubes):
            self.data.qpos[adr:adr + 7] = pose
        mujoco.mj_forward(self.model, self.data)

    def render(self, agent_pos: np.ndarray, environment_state: np.ndarray, rng: np.random.Generator) -> RelitFrames:
        """(N, 7) agent positions and (N, 24) cube states -> their N frames, each under a new randomization.

        Raises:
            SceneError: mismatched or non-finite states.
        """
        agent_pos, state = np.asarray(agent_pos, dtype=np.float64), np.asarray(environment_state, dtype=np.float64)
        if agent_pos.ndim != 2 or agent_pos.shape[1] != 7 or state.shape != (len(agent_pos), 24):
            raise SceneError(f"states: expected (N, 7) agent_pos and (N, 24) environment_state, got "
                             f"{agent_pos.shape} and {state.shape}")
        if not (np.isfinite(agent_pos).all() and np.isfinite(state).all()):
            raise SceneError("states: contain non-finite values")
        h, w = self.size
        n = len(agent_pos)
        images = np.empty((n, h, w, 3), dtype=np.uint8)
        extrinsics = np.empty((n, 4, 4))
        for i in range(n):
            randomize_scene(self.model, self.probe.handles, self._nominal, rng)
            self.set_state(agent_pos[i], state[i])
            images[i] = self._renderers.rgb(self.data, self._cam, h, w)
            extrinsics[i] = cam_utils.extrinsics(self.data, self._cam)
        k = cam_utils.intrinsics(self.model, self._cam, h, w)
        return RelitFrames(images, np.broadcast_to(k, (n, 3, 3)).copy(), extrinsics)

    def close(self) -> None:
        """Free the GL contexts."""
        self._renderers.close()
