"""Read (and reset) task-relevant state of any (model, data) pair of a task scene.

`SceneProbe` is what the env uses to fill `agent_pos`, the privileged cube
state and the contact-based grasp flags, and to place a sampled start state;
the CAN virtual arm, which runs the same scene physics itself, can use it to
start and score episodes identically.
"""

from __future__ import annotations

import mujoco
import numpy as np

from meco_envs.errors import SceneError
from meco_envs.scene import SceneHandles
from meco_envs.tasks import CUBE_SETS, CubeState, require_task, sample_start_poses
from robots.arx_r5 import (
    ARM_ACTUATORS,
    FINGER_TRAVEL_M,
    GRIPPER_ACTUATOR,
    GRIPPER_JOINT_NAMES,
    GRIPPER_STROKE_M,
    GRIPPER_TENDON,
    HOME_QPOS_RAD,
    JOINT_NAMES,
    TCP_SITE,
)
from robots.arx_r5.scene import require_id

SETTLE_STEPS = 10
"""Physics steps run after placing the cubes, so soft contacts reach equilibrium."""


class SceneProbe:
    """Name-resolved accessors into a task scene.

    Args:
        model: A model from `meco_envs.scene.build_task_model`.
        task: ``"stack"`` or ``"sort"``.
    """

    def __init__(self, model: mujoco.MjModel, task: str) -> None:
        self.task = require_task(task)
        self.handles = SceneHandles.from_model(model, task)
        self.half_sizes_m = np.asarray(CUBE_SETS[task].half_sizes_m, dtype=float)
        joints = [require_id(model, mujoco.mjtObj.mjOBJ_JOINT, n, SceneError) for n in JOINT_NAMES]
        self.arm_qpos = np.array([model.jnt_qposadr[j] for j in joints])
        self.arm_qvel = np.array([model.jnt_dofadr[j] for j in joints])
        fingers = [require_id(model, mujoco.mjtObj.mjOBJ_JOINT, n, SceneError) for n in GRIPPER_JOINT_NAMES]
        self.finger_qpos = np.array([model.jnt_qposadr[j] for j in fingers])
        self.gripper_tendon = require_id(model, mujoco.mjtObj.mjOBJ_TENDON, GRIPPER_TENDON, SceneError)
        self.arm_actuators = np.array(
            [require_id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n, SceneError) for n in ARM_ACTUATORS]
        )
        self.gripper_actuator = require_id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, GRIPPER_ACTUATOR, SceneError)
        self.tcp_site = require_id(model, mujoco.mjtObj.mjOBJ_SITE, TCP_SITE, SceneError)
        # Geoms of each finger body, to tell one-finger touches from two-finger grasps.
        self.finger_geoms = [
            np.flatnonzero(model.geom_bodyid == model.jnt_bodyid[j]) for j in fingers
        ]
        self._cube_pose_idx = np.array([np.arange(a, a + 7) for a in self.handles.cube_qpos])
        self._cube_pos_idx = np.array([[a, a + 1, a + 2] for a in self.handles.cube_qpos])
        self._cube_vel_idx = np.array([[a, a + 1, a + 2] for a in self.handles.cube_qvel])
        self._geom_to_cube = np.full(model.ngeom, -1, dtype=int)
        for k, g in enumerate(self.handles.cube_geoms):
            self._geom_to_cube[g] = k
        self._geom_to_finger = np.full(model.ngeom, -1, dtype=int)
        for side, geoms in enumerate(self.finger_geoms):
            self._geom_to_finger[geoms] = side

    def set_start_state(
        self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator,
        layout: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        """Place freshly sampled cubes, the arm at home with the gripper open, and settle.

        Args:
            model: The scene model.
            data: Its data (reset beforehand, e.g. with `mujoco.mj_resetData`).
            rng: Random generator (the env's ``np_random``).
            layout: Optional (cube xy (3, 2) in m, yaw (3,) in rad) to use instead of sampling.
        """
        if layout is None:
            positions, yaws = sample_start_poses(self.task, rng)
        else:
            xy, yaws = np.asarray(layout[0], dtype=float), np.asarray(layout[1], dtype=float)
            if xy.shape != (3, 2) or yaws.shape != (3,) or not (np.isfinite(xy).all() and np.isfinite(yaws).all()):
                raise SceneError(f"layout: expected finite xy (3, 2) and yaw (3,), got {xy.shape} and {yaws.shape}")
            positions = np.column_stack([xy, self.half_sizes_m])
        self.place_cubes(data, positions, yaws)
        data.qpos[self.arm_qpos] = HOME_QPOS_RAD
        data.qpos[self.finger_qpos] = FINGER_TRAVEL_M
        data.ctrl[self.arm_actuators] = HOME_QPOS_RAD
        data.ctrl[self.gripper_actuator] = GRIPPER_STROKE_M
        mujoco.mj_forward(model, data)
        mujoco.mj_step(model, data, nstep=SETTLE_STEPS)

    def place_cubes(self, data: mujoco.MjData, positions_m: np.ndarray, yaws_rad: np.ndarray) -> None:
        """Put the cubes at ``positions_m`` (3, 3) m, turned by ``yaws_rad`` (3,) about z (no forward, no settle)."""
        for adr, pos, yaw in zip(self.handles.cube_qpos, positions_m, yaws_rad):
            data.qpos[adr : adr + 3] = pos
            data.qpos[adr + 3 : adr + 7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]

    def agent_pos(self, data: mujoco.MjData) -> np.ndarray:
        """Six joint positions (rad) and the gripper width (m), float32 (7,)."""
        out = np.empty(7, dtype=np.float32)
        out[:6] = data.qpos[self.arm_qpos]
        out[6] = data.ten_length[self.gripper_tendon]
        return out

    def tcp_in_base(self, data: mujoco.MjData) -> np.ndarray:
        """Pose (4, 4) of the tcp site in the world (= base) frame, metres."""
        pose = np.eye(4)
        pose[:3, :3] = data.site_xmat[self.tcp_site].reshape(3, 3)
        pose[:3, 3] = data.site_xpos[self.tcp_site]
        return pose

    def environment_state(self, data: mujoco.MjData) -> np.ndarray:
        """Privileged cube state float32 (24,): per cube x, y, z (m), qw, qx, qy, qz, edge length (m)."""
        out = np.empty((3, 8), dtype=np.float32)
        out[:, :7] = data.qpos[self._cube_pose_idx]
        out[:, 7] = 2.0 * self.half_sizes_m
        return out.ravel()

    def cube_poses(self, data: mujoco.MjData) -> np.ndarray:
        """Cube centres and orientations, (3, 7): x, y, z (m), qw, qx, qy, qz."""
        return data.qpos[self._cube_pose_idx]

    def finger_contacts(self, data: mujoco.MjData) -> np.ndarray:
        """Which finger touches which cube: bool (3 cubes, 2 fingers)."""
        touch = np.zeros((3, 2), dtype=bool)
        if data.ncon == 0:
            return touch
        pairs = data.contact.geom
        cube, finger = self._geom_to_cube[pairs], self._geom_to_finger[pairs]
        # A contact counts when one side is a cube and the other a finger.
        for a, b in ((0, 1), (1, 0)):
            hit = (cube[:, a] >= 0) & (finger[:, b] >= 0)
            if hit.any():
                touch[cube[hit, a], finger[hit, b]] = True
        return touch

    def cube_state(self, data: mujoco.MjData) -> CubeState:
        """The `CubeState` the task rules evaluate."""
        touch = self.finger_contacts(data)
        speeds = np.sqrt(np.sum(data.qvel[self._cube_vel_idx] ** 2, axis=1))
        return CubeState(
            positions_m=data.qpos[self._cube_pos_idx],
            half_sizes_m=self.half_sizes_m,
            touched=touch.any(axis=1),
            held=touch.all(axis=1),
            speeds_m_s=speeds,
        )
