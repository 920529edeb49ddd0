"""Gymnasium environment of the cube tasks on the ARX-R5-like arm.

Action: float32 (7,) = six absolute joint-position targets (rad) and a
gripper-width target (m), held for one control step of 1 / `CONTROL_HZ` s
(`N_SUBSTEPS` physics steps of `PHYSICS_DT_S`). Out-of-bounds values are
clipped to the action space; a non-finite value raises `ValueError` naming
its index.

Episode end: ``terminated`` on success; ``truncated`` by the TimeLimit
wrapper (``max_episode_steps`` in the registration) or when the physics goes
unstable (MuJoCo warning or non-finite state), with ``info["truncation_reason"]``.
Reward: 1.0 on the step that reaches success, else 0.0 (sparse).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from meco_envs import cameras as cam_utils
from meco_envs.observations import ObsConfig, format_observation, observation_space
from meco_envs.probe import SceneProbe
from meco_envs.scene import (
    CONTROL_HZ,
    N_SUBSTEPS,
    NominalScene,
    build_scene_spec,
    randomize_scene,
)
from meco_envs.tasks import (
    DEFAULT_STACK_ORDER,
    INSTRUCTIONS,
    TaskMetrics,
    TaskTracker,
    require_task,
    sample_stack_order,
    stack_instruction,
    validate_stack_order,
)
from robots.arx_r5 import (
    GRIPPER_STROKE_M,
    HOME_QPOS_RAD,
    JOINT_LOWER_RAD,
    JOINT_UPPER_RAD,
)

# Physics warnings after which the state cannot be trusted (MuJoCo resets the
# data itself on bad qpos / qvel / qacc).
_INSTABILITY_WARNINGS: tuple[mujoco.mjtWarning, ...] = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
    mujoco.mjtWarning.mjWARN_BADCTRL,
    mujoco.mjtWarning.mjWARN_CONTACTFULL,
    mujoco.mjtWarning.mjWARN_CNSTRFULL,
)
_INSTABILITY_IDX = np.array([int(w) for w in _INSTABILITY_WARNINGS])


def action_space() -> spaces.Box:
    """Box of the six joint limits (rad) and the gripper stroke [0, stroke] (m)."""
    low = np.append(JOINT_LOWER_RAD, 0.0).astype(np.float32)
    high = np.append(JOINT_UPPER_RAD, GRIPPER_STROKE_M).astype(np.float32)
    return spaces.Box(low, high, dtype=np.float32)


def home_action() -> np.ndarray:
    """Action holding the home pose with the gripper fully open, float32 (7,)."""
    return np.append(HOME_QPOS_RAD, GRIPPER_STROKE_M).astype(np.float32)


def validate_action(action: Any, space: spaces.Box) -> np.ndarray:
    """Check shape and finiteness, then clip to `space`.

    Raises:
        ValueError: Wrong shape, or a non-finite element (its index is named).
    """
    arr = np.asarray(action, dtype=np.float64)
    if arr.shape != space.shape:
        raise ValueError(f"action must have shape {space.shape}, got {arr.shape}")
    finite = np.isfinite(arr)
    if not finite.all():
        bad = int(np.argmin(finite))
        raise ValueError(f"action[{bad}] is not finite: {arr[bad]}")
    return np.minimum(np.maximum(arr, space.low), space.high)


class MecoCubeEnv(gym.Env):
    """Cube stacking or size sorting with the ARX-R5-like arm.

    Args:
        task: ``"stack"`` or ``"sort"``.
        randomized: Domain-randomize colours, textures, lighting, distractors
            and the front camera pose at every reset.
        obs_type: See `meco_envs.observations.OBS_TYPES`.
        cameras: Cameras for image observations (``"front"``, ``"wrist"``).
        image_size: Observation image size: int (square) or (height, width).
        render_mode: Only ``"rgb_array"``.
        render_size: (height, width) of `render` frames from the front camera.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(CONTROL_HZ)}

    def __init__(
        self,
        task: str = "stack",
        randomized: bool = False,
        obs_type: str = "pixels_agent_pos",
        cameras: tuple[str, ...] | list[str] = ("front",),
        image_size: int | tuple[int, int] = 96,
        render_mode: str | None = "rgb_array",
        render_size: tuple[int, int] = (240, 320),
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be 'rgb_array' or None, got {render_mode!r}")
        height, width = (image_size, image_size) if np.isscalar(image_size) else image_size
        self.obs_config = ObsConfig(obs_type, tuple(cameras), int(height), int(width))
        self.task = require_task(task)
        self.randomized = bool(randomized)
        self.instruction = INSTRUCTIONS[task]
        self.stack_order: tuple[int, int, int] = DEFAULT_STACK_ORDER
        self.render_mode = render_mode
        self.render_size = (int(render_size[0]), int(render_size[1]))
        self.model = build_scene_spec(task, self.randomized).compile()
        self.data = mujoco.MjData(self.model)
        self.probe = SceneProbe(self.model, task)
        self._nominal = NominalScene.from_model(self.model, self.probe.handles)
        self._cam_ids = {c: cam_utils.camera_id(self.model, c) for c in self.obs_config.cameras}
        self._renderers = cam_utils.RendererPool(self.model)
        self._tracker = TaskTracker(task)
        self._t0 = 0.0
        self._unstable_reason: str | None = None
        self.action_space = action_space()
        self.observation_space = observation_space(self.obs_config)
        self.control_dt_s = 1.0 / CONTROL_HZ

    # --- camera access (also used by the formatters) ---------------------------------
    def _size(self, height: int | None, width: int | None) -> tuple[int, int]:
        return (height or self.obs_config.height, width or self.obs_config.width)

    def _cam(self, name: str) -> int:
        if name not in self._cam_ids:
            self._cam_ids[name] = cam_utils.camera_id(self.model, name)
        return self._cam_ids[name]

    def render_camera(self, name: str, height: int | None = None, width: int | None = None) -> np.ndarray:
        """RGB image uint8 (H, W, 3) from camera `name` (default: observation size)."""
        return self._renderers.rgb(self.data, self._cam(name), *self._size(height, width))

    def render_depth(self, name: str, height: int | None = None, width: int | None = None) -> np.ndarray:
        """Depth image float32 (H, W) in metres from camera `name`."""
        return self._renderers.depth(self.data, self._cam(name), *self._size(height, width))

    def render_segmentation(self, name: str, height: int | None = None, width: int | None = None) -> np.ndarray:
        """Geom-id image int32 (H, W) from camera `name`, -1 for background."""
        return self._renderers.segmentation(self.data, self._cam(name), *self._size(height, width))

    def camera_params(
        self, name: str, height: int | None = None, width: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Intrinsics (3, 3) for the image size and camera-to-world extrinsics (4, 4), OpenCV axes."""
        cam = self._cam(name)
        h, w = self._size(height, width)
        return cam_utils.intrinsics(self.model, cam, h, w), cam_utils.extrinsics(self.data, cam)

    # --- state access ----------------------------------------------------------------
    def agent_pos(self) -> np.ndarray:
        """Six joint positions (rad) and the gripper width (m), float32 (7,)."""
        return self.probe.agent_pos(self.data)

    def environment_state(self) -> np.ndarray:
        """Privileged cube state float32 (24,), see `meco_envs.observations.ENV_STATE_LAYOUT`."""
        return self.probe.environment_state(self.data)

    def evaluate_state(self) -> TaskMetrics:
        """Task metrics (SR, PR, CR, CT) of the episode up to the current physics state."""
        return self._tracker.metrics()

    @property
    def sim_time_s(self) -> float:
        """Sim seconds since the last reset."""
        return float(self.data.time - self._t0)

    # --- gymnasium API ---------------------------------------------------------------
    def _info(self, m: TaskMetrics | None = None) -> dict[str, Any]:
        m = self._tracker.metrics() if m is None else m
        return {
            "is_success": m.is_success, "progress": m.progress, "corrections": m.corrections,
            "completion_time": m.completion_time, "grasps": m.grasps, "task": self.instruction,
            "truncation_reason": self._unstable_reason,
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset to a freshly sampled start state; returns (obs, info).

        `options` may fix the start instead of sampling it: ``cube_xy`` (3, 2) m
        with ``cube_yaw`` (3,) rad, and ``stack_order`` (bottom to top).
        """
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"cube_xy", "cube_yaw", "stack_order"}
        if unknown or (("cube_xy" in options) != ("cube_yaw" in options)):
            raise ValueError(f"options: expected cube_xy with cube_yaw, and/or stack_order; got {sorted(options)}")
        mujoco.mj_resetData(self.model, self.data)
        if self.randomized:
            randomize_scene(self.model, self.probe.handles, self._nominal, self.np_random)
        layout = (options["cube_xy"], options["cube_yaw"]) if "cube_xy" in options else None
        self.probe.set_start_state(self.model, self.data, self.np_random, layout)
        if self.task == "stack":
            # Drawn after the layout, so clean and randomized ids share layouts per seed.
            self.stack_order = sample_stack_order(self.np_random) if self.randomized else DEFAULT_STACK_ORDER
            if "stack_order" in options:
                self.stack_order = validate_stack_order(options["stack_order"])
            self.instruction = stack_instruction(self.stack_order)
        self._t0 = float(self.data.time)
        self._unstable_reason = None
        self._tracker.reset()
        self._tracker.update(self.probe.cube_state(self.data), 0.0)
        return format_observation(self, self.obs_config), self._info()

    def _apply_ctrl(self, action: np.ndarray) -> None:
        self.data.ctrl[self.probe.arm_actuators] = action[:6]
        self.data.ctrl[self.probe.gripper_actuator] = action[6]

    def _check_stability(self, warnings_before: np.ndarray) -> str | None:
        fired = self.data.warning.number[_INSTABILITY_IDX] > warnings_before
        if fired.any():
            name = _INSTABILITY_WARNINGS[int(np.argmax(fired))].name
            return f"MuJoCo warning {name} at t={self.data.time:.3f}s"
        if not (np.isfinite(self.data.qpos).all() and np.isfinite(self.data.qvel).all()):
            return f"non-finite physics state at t={self.data.time:.3f}s"
        return None

    def step(self, action: Any):
        """Hold `action` for one control step; returns (obs, reward, terminated, truncated, info)."""
        act = validate_action(action, self.action_space)
        self._apply_ctrl(act)
        before = self.data.warning.number[_INSTABILITY_IDX].copy()
        mujoco.mj_step(self.model, self.data, nstep=N_SUBSTEPS)
        self._unstable_reason = self._check_stability(before)
        if self._unstable_reason is not None:
            # The state is garbage: report the last metrics and stop the episode.
            obs = self._safe_observation()
            return obs, 0.0, False, True, self._info()
        was_success = self._tracker.is_success
        metrics = self._tracker.update(self.probe.cube_state(self.data), self.sim_time_s)
        reward = 1.0 if metrics.is_success and not was_success else 0.0
        obs = format_observation(self, self.obs_config)
        return obs, reward, metrics.is_success, False, self._info(metrics)

    def _safe_observation(self) -> dict[str, Any]:
        """An observation after instability: the home state, so it stays inside the space."""
        self.data.qpos[:] = np.nan_to_num(self.data.qpos)
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)
        obs = format_observation(self, self.obs_config)
        obs["agent_pos"] = np.clip(obs["agent_pos"], self.observation_space["agent_pos"].low,
                                   self.observation_space["agent_pos"].high)
        return obs

    def render(self) -> np.ndarray | None:
        """Front camera frame uint8 (H, W, 3) at `render_size`, or None without a render mode."""
        if self.render_mode is None:
            return None
        return self.render_camera("front", *self.render_size)

    def close(self) -> None:
        """Free the GL contexts."""
        self._renderers.close()
