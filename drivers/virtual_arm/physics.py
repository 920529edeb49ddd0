"""The virtual arm's physics: the scene's model as the motors drive it, and what their encoders read.

`ArmPhysics` adapts the scene's model to the motors (the motor physics step, the gripper rotor's
inertia as armature, real gravity) and turns each MJCF position actuator into the motor's MIT law
(gain 1, affine bias ``-kp q - kd dq``, ctrl ``kp p + kd v + t_ff``), so MuJoCo integrates the
damping implicitly and stiff gains stay stable. It steps the physics with the motors' latest
commands and any external wrenches, and reads each motor's angle, velocity and torque in motor
units (the gripper through its transmission: angle = width / stroke * 5.03, 57 N per N m). It
takes no lock; `drivers.virtual_arm.arm.VirtualArm` holds one around every call.
"""

from __future__ import annotations

import logging
from typing import Callable, Iterable, Mapping, NamedTuple, Protocol

import mujoco
import numpy as np

from drivers.damiao import MitCommand
from drivers.errors import ConfigError
from drivers.motors import MitRanges
from drivers.virtual_arm.config import VirtualArmConfig
from robots.arx_r5 import (
    ARM_ACTUATORS,
    ARM_JOINTS,
    GRIPPER_ACTUATOR,
    GRIPPER_JOINT_NAMES,
    GRIPPER_MOTOR_ID,
    GRIPPER_MOTOR_RAD_AT_FULL_STROKE,
    GRIPPER_STROKE_M,
    GRIPPER_TENDON,
    HOME_QPOS_RAD,
    JOINT_NAMES,
)
from robots.arx_r5.scene import require_id

LOG = logging.getLogger(__name__)

GRIPPER_RAD_PER_M: float = GRIPPER_MOTOR_RAD_AT_FULL_STROKE / GRIPPER_STROKE_M
"""d(motor angle)/d(width) of the gripper transmission (rad/m)."""

ExternalWrench = Callable[[float, np.ndarray, np.ndarray], np.ndarray]
"""(sim time s, body COM position (3,) m, COM velocity (6,): angular rad/s then linear m/s, world frame)
-> wrench (6,): force (N) then torque (N m), world frame, applied at the body's centre of mass."""

_JOINT_INDEX: Mapping[int, int] = {spec.motor_id: i for i, spec in enumerate(ARM_JOINTS.values())}
"""Arm motor id -> joint index."""


class MotorDrive(Protocol):
    """What the physics needs of one motor in a step (`drivers.virtual_arm.motors.EmulatedMotor` has it)."""

    motor_id: int
    command: MitCommand
    zero_offset_rad: float

    @property
    def outputs_torque(self) -> bool: ...


class MotorReading(NamedTuple):
    """One motor's encoder and torque, in motor units (before zero offset and injected overrides)."""

    angle_rad: float
    velocity_rad_s: float
    torque_nm: float


class ArmPhysics:
    """MuJoCo data of the scene, driven by motor laws.

    Args:
        model: The scene's compiled model (adapted in place).
        config: Physics step, gripper rotor inertia.
        ranges: Motor id -> MIT ranges (their T range limits the actuators).
    """

    def __init__(self, model: mujoco.MjModel, config: VirtualArmConfig, ranges: Mapping[int, MitRanges]) -> None:
        self.model = model
        self._adapt_model(config)
        self.data = mujoco.MjData(model)
        joints = [self.require(mujoco.mjtObj.mjOBJ_JOINT, n) for n in JOINT_NAMES]
        fingers = [self.require(mujoco.mjtObj.mjOBJ_JOINT, n) for n in GRIPPER_JOINT_NAMES]
        self._joint_qpos = np.array([model.jnt_qposadr[j] for j in joints])
        self._joint_dof = np.array([model.jnt_dofadr[j] for j in joints])
        self._finger_qpos = np.array([model.jnt_qposadr[j] for j in fingers])
        self._tendon = self.require(mujoco.mjtObj.mjOBJ_TENDON, GRIPPER_TENDON)
        self.actuators = self._setup_motor_actuators(ranges)
        """Motor id -> actuator id."""
        self._external: dict[int, ExternalWrench] = {}

    def require(self, kind: mujoco.mjtObj, name: str) -> int:
        """Id of a model element (`ConfigError` when missing)."""
        return require_id(self.model, kind, name, ConfigError)

    def _adapt_model(self, config: VirtualArmConfig) -> None:
        """The scene's model as the motors see it: their physics step, rotor inertia and real gravity."""
        model = self.model
        if config.physics_dt_s is not None:
            model.opt.timestep = config.physics_dt_s
        # Kinetic energy J (k dw/dt)^2 / 2 of the rotor, with each finger moving at dw/dt / 2,
        # equals an armature of 2 J k^2 on each finger dof.
        for name in GRIPPER_JOINT_NAMES:
            dof = model.jnt_dofadr[self.require(mujoco.mjtObj.mjOBJ_JOINT, name)]
            model.dof_armature[dof] += 2.0 * config.gripper_rotor_inertia_kg_m2 * GRIPPER_RAD_PER_M**2
        # Real gravity: the driver's feed-forward, not the simulator, must hold the arm.
        model.body_gravcomp[:] = 0.0

    def _setup_motor_actuators(self, ranges: Mapping[int, MitRanges]) -> dict[int, int]:
        """Turn the MJCF position actuators into MIT-law motors (force = ctrl - kp q - kd dq)."""
        m = self.model
        actuators = {}
        names = {spec.motor_id: actuator for spec, actuator in zip(ARM_JOINTS.values(), ARM_ACTUATORS)}
        names[GRIPPER_MOTOR_ID] = GRIPPER_ACTUATOR
        for motor_id, name in names.items():
            a = self.require(mujoco.mjtObj.mjOBJ_ACTUATOR, name)
            m.actuator_gaintype[a] = mujoco.mjtGain.mjGAIN_FIXED
            m.actuator_gainprm[a, :] = 0.0
            m.actuator_gainprm[a, 0] = 1.0
            m.actuator_biastype[a] = mujoco.mjtBias.mjBIAS_AFFINE
            m.actuator_biasprm[a, :] = 0.0
            m.actuator_ctrllimited[a] = 0
            if motor_id == GRIPPER_MOTOR_ID:
                # The motor's own torque limit through the transmission. Not the MJCF's 10 N: the
                # motor's kd reflects into the width as k^2 kd (about 650 N s/m). MuJoCo integrates that
                # implicitly without knowing about a force clamp, and a clamped gripper then chatters
                # in place. The driver's hold rule (|tau| > half max) caps the squeeze instead.
                limit = GRIPPER_RAD_PER_M * ranges[motor_id].t_max_nm
            else:
                limit = ranges[motor_id].t_max_nm
                if m.actuator_forcelimited[a]:
                    limit = min(limit, float(m.actuator_forcerange[a, 1]))
            m.actuator_forcelimited[a] = 1
            m.actuator_forcerange[a] = (-limit, limit)
            actuators[motor_id] = a
        return actuators

    def reset(
        self, q_rad: np.ndarray | None, gripper_width_m: float, place_objects: Callable[[mujoco.MjData], None]
    ) -> None:
        """Start state: the arm at ``q_rad`` (home if None), the gripper at ``gripper_width_m``, objects placed."""
        mujoco.mj_resetData(self.model, self.data)
        q0 = HOME_QPOS_RAD if q_rad is None else np.asarray(q_rad, dtype=float)
        self.data.qpos[self._joint_qpos] = q0
        self.data.qpos[self._finger_qpos] = 0.5 * float(np.clip(gripper_width_m, 0, GRIPPER_STROKE_M))
        place_objects(self.data)
        mujoco.mj_forward(self.model, self.data)

    # -- stepping --------------------------------------------------------------------
    def step(self, drives: Iterable[MotorDrive]) -> None:
        """One physics step under the motors' laws and the external wrenches."""
        for drive in drives:
            self._apply_motor_law(drive)
        self._apply_external_wrenches()
        mujoco.mj_step(self.model, self.data)

    def _apply_motor_law(self, drive: MotorDrive) -> None:
        """Write actuator bias/ctrl so the actuator force is the motor's MIT law (zero when limp)."""
        a = self.actuators[drive.motor_id]
        bias = self.model.actuator_biasprm[a]
        if not drive.outputs_torque:
            bias[:3] = 0.0
            self.data.ctrl[a] = 0.0
            return
        c = drive.command
        if drive.motor_id == GRIPPER_MOTOR_ID:
            k = GRIPPER_RAD_PER_M
            bias[:3] = (0.0, -k * k * c.kp, -k * k * c.kd)
            self.data.ctrl[a] = k * (
                c.kp * (c.position_rad + drive.zero_offset_rad) + c.kd * c.velocity_rad_s + c.torque_nm
            )
        else:
            bias[:3] = (0.0, -c.kp, -c.kd)
            self.data.ctrl[a] = c.kp * (c.position_rad + drive.zero_offset_rad) + c.kd * c.velocity_rad_s + c.torque_nm

    def set_external_force(self, body_id: int, wrench_fn: ExternalWrench | None) -> None:
        """Apply ``wrench_fn``'s wrench to a body before every step; None removes it."""
        if wrench_fn is None:
            self._external.pop(body_id, None)
            self.data.xfrc_applied[body_id] = 0.0
        else:
            self._external[body_id] = wrench_fn

    def _apply_external_wrenches(self) -> None:
        """Ask each registered callable for its body's wrench; a malformed one is logged and removed."""
        velocity = np.zeros(6)
        for body_id, wrench_fn in list(self._external.items()):
            mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_BODY, body_id, velocity, 0)
            wrench = np.asarray(
                wrench_fn(float(self.data.time), self.data.xipos[body_id].copy(), velocity.copy()), dtype=float
            )
            if wrench.shape != (6,) or not np.all(np.isfinite(wrench)):
                LOG.error("external wrench on body %s must be 6 finite numbers, got %r: removed",
                          self.model.body(body_id).name, wrench)
                del self._external[body_id]
                wrench = np.zeros(6)
            self.data.xfrc_applied[body_id] = wrench

    # -- readings --------------------------------------------------------------------
    def motor_angle(self, motor_id: int) -> float:
        """A motor's output angle (rad) before its zero offset."""
        if motor_id == GRIPPER_MOTOR_ID:
            return GRIPPER_RAD_PER_M * float(self.data.ten_length[self._tendon])
        return float(self.data.qpos[self._joint_qpos[_joint_index(motor_id)]])

    def motor_reading(self, motor_id: int) -> MotorReading:
        """A motor's angle, velocity and torque from the physics, in motor units."""
        a = self.actuators[motor_id]
        if motor_id == GRIPPER_MOTOR_ID:
            velocity = GRIPPER_RAD_PER_M * float(self.data.ten_velocity[self._tendon])
            torque = float(self.data.actuator_force[a]) / GRIPPER_RAD_PER_M
        else:
            velocity = float(self.data.qvel[self._joint_dof[_joint_index(motor_id)]])
            torque = float(self.data.actuator_force[a])
        return MotorReading(self.motor_angle(motor_id), velocity, torque)

    def joint_positions(self) -> np.ndarray:
        """Joint positions (6,) rad."""
        return self.data.qpos[self._joint_qpos].copy()

    def gripper_width(self) -> float:
        """Gripper opening (m)."""
        return float(self.data.ten_length[self._tendon])

    def set_joint_positions(self, q_rad: np.ndarray, gripper_width_m: float | None) -> None:
        """Teleport the arm, zeroing every velocity."""
        self.data.qpos[self._joint_qpos] = q_rad
        if gripper_width_m is not None:
            self.data.qpos[self._finger_qpos] = 0.5 * gripper_width_m
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)


def _joint_index(motor_id: int) -> int:
    if motor_id not in _JOINT_INDEX:
        raise ConfigError(f"motor id {motor_id} drives no arm joint")
    return _JOINT_INDEX[motor_id]


__all__ = ["ArmPhysics", "ExternalWrench", "GRIPPER_RAD_PER_M", "MotorDrive", "MotorReading"]
