"""ARX-R5-like 6-DoF arm with a parallel gripper: file paths and constants.

This module is the single source of the arm's numbers. The simulation
(`meco_envs`), the kinematics helpers and the CAN driver (`drivers`) import
them from here and never copy them. Values follow `robots/arx_r5/README.md`,
which tables each number and its source.

Units: radians, metres, seconds, newton-metres, kilograms.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Mapping

import numpy as np

PACKAGE_DIR: Path = Path(__file__).resolve().parent
MJCF_PATH: Path = PACKAGE_DIR / "arx_r5.xml"
URDF_PATH: Path = PACKAGE_DIR / "arx_r5.urdf"


@dataclass(frozen=True)
class JointSpec:
    """Static description of one actuated joint.

    Attributes:
        name: Joint name, identical in the MJCF and the URDF.
        motor_id: CAN arbitration id of the joint's Damiao motor.
        lower_rad: Lower position limit (rad).
        upper_rad: Upper position limit (rad).
        vmax_rad_s: Velocity limit (rad/s).
        torque_max_nm: Peak torque (N m).
        motor_model: Damiao motor model driving the joint.
    """

    name: str
    motor_id: int
    lower_rad: float
    upper_rad: float
    vmax_rad_s: float
    torque_max_nm: float
    motor_model: str


ARM_JOINTS: Mapping[str, JointSpec] = MappingProxyType(
    {
        "joint1": JointSpec("joint1", 1, -3.14, 2.618, 5.0, 30.0, "DM-J4340"),
        "joint2": JointSpec("joint2", 2, -0.05, 3.50, 5.0, 40.0, "DM-J4340"),
        "joint3": JointSpec("joint3", 4, -0.10, 3.20, 5.5, 30.0, "DM-J4340"),
        "joint4": JointSpec("joint4", 5, -1.60, 1.55, 5.5, 15.0, "DM-J4310"),
        "joint5": JointSpec("joint5", 6, -1.57, 1.57, 5.0, 10.0, "DM-J4310"),
        "joint6": JointSpec("joint6", 7, -2.00, 2.00, 5.0, 10.0, "DM-J4310"),
    }
)
"""Read-only table of the six arm joints, in kinematic order."""

JOINT_NAMES: tuple[str, ...] = tuple(ARM_JOINTS)
NUM_ARM_JOINTS: int = len(JOINT_NAMES)

JOINT_LOWER_RAD: np.ndarray = np.array([j.lower_rad for j in ARM_JOINTS.values()])
JOINT_UPPER_RAD: np.ndarray = np.array([j.upper_rad for j in ARM_JOINTS.values()])
JOINT_VMAX_RAD_S: np.ndarray = np.array([j.vmax_rad_s for j in ARM_JOINTS.values()])
JOINT_TORQUE_MAX_NM: np.ndarray = np.array([j.torque_max_nm for j in ARM_JOINTS.values()])

MOTOR_MODEL_TORQUE_MAX_NM: Mapping[str, float] = MappingProxyType({"DM-J4310": 10.0, "DM-J4340": 28.0})
"""Torque a Damiao motor can be commanded in MIT mode: its factory T range (N m)."""

JOINT_TORQUE_LIMIT_NM: np.ndarray = np.minimum(
    JOINT_TORQUE_MAX_NM, [MOTOR_MODEL_TORQUE_MAX_NM[j.motor_model] for j in ARM_JOINTS.values()]
)
"""Torque each joint can actually get: min(joint peak, motor MIT T range). The MJCF actuators saturate here,
so the simulated arm never has torque the real motors cannot be asked for."""
for _a in (JOINT_LOWER_RAD, JOINT_UPPER_RAD, JOINT_VMAX_RAD_S, JOINT_TORQUE_MAX_NM, JOINT_TORQUE_LIMIT_NM):
    _a.setflags(write=False)

HOME_QPOS_RAD: np.ndarray = np.array([0.0, 0.251, 0.314, 0.0, 0.0, 0.0])
"""Home pose of the six arm joints (rad)."""
HOME_QPOS_RAD.setflags(write=False)

# Gripper: two mirrored prismatic fingers driven by one motor.
GRIPPER_JOINT_NAMES: tuple[str, str] = ("finger_left", "finger_right")
GRIPPER_MOTOR_ID: int = 8
GRIPPER_MOTOR_MODEL: str = "DM-J4310"
GRIPPER_STROKE_M: float = 0.088
"""Full opening between the fingers (m); each finger travels half of it."""
FINGER_TRAVEL_M: float = GRIPPER_STROKE_M / 2.0
GRIPPER_MOTOR_RAD_AT_FULL_STROKE: float = 5.03
"""Gripper motor angle (rad) at full stroke: angle = width / stroke * 5.03."""
GRIPPER_VMAX_M_S: float = 0.3
GRIPPER_TORQUE_MAX_NM: float = 1.5

MOTOR_IDS: Mapping[str, int] = MappingProxyType(
    {**{name: spec.motor_id for name, spec in ARM_JOINTS.items()}, "gripper": GRIPPER_MOTOR_ID}
)
"""CAN id of every motor, keyed by joint name plus ``"gripper"``."""

MASTER_ID_OFFSET: int = 0x10
"""Feedback frames arrive on ``motor_id + MASTER_ID_OFFSET`` (the motors' master id)."""

TCP_SITE: str = "tcp"
"""Name of the tool-centre-point site (MJCF) and frame (URDF)."""
ARM_ACTUATORS: tuple[str, ...] = tuple(f"act_{name}" for name in JOINT_NAMES)
"""MJCF position actuators of the six joints, in joint order."""
GRIPPER_ACTUATOR: str = "act_gripper"
"""MJCF position actuator of the gripper (ctrl = width, m)."""
GRIPPER_TENDON: str = "gripper_width"
"""MJCF tendon whose length is the gripper opening (m)."""
TCP_OFFSET_IN_LINK6_M: np.ndarray = np.array([0.155, 0.0, 0.0])
"""Position of the tcp in the link6 frame (m): 0.155 m along link6 x."""
TCP_OFFSET_IN_LINK6_M.setflags(write=False)

LINK_MASSES_KG: Mapping[str, float] = MappingProxyType(
    {
        "base_link": 0.423,
        "link1": 0.097,
        "link2": 1.148,
        "link3": 0.741,
        "link4": 0.117,
        "link5": 0.635,
        "link6": 0.50,
        "finger_left_link": 0.04,
        "finger_right_link": 0.04,
    }
)
"""Mass of every body (kg), identical in the MJCF and the URDF. link6 plus the
two fingers make the facts' 0.58 kg link6 (the gripper unit)."""
GRIPPER_MASS_KG: float = (
    LINK_MASSES_KG["link6"] + LINK_MASSES_KG["finger_left_link"] + LINK_MASSES_KG["finger_right_link"]
)
"""Gripper unit carried by joint 6 (housing + fingers), kg."""

# Vendor controller defaults (gains used by the real-arm driver).
DRIVER_KP: np.ndarray = np.array([80.0, 70.0, 70.0, 30.0, 30.0, 20.0])
DRIVER_KD: np.ndarray = np.array([2.0, 2.0, 2.0, 1.0, 1.0, 0.7])
GRIPPER_KP: float = 5.0
GRIPPER_KD: float = 0.2
for _a in (DRIVER_KP, DRIVER_KD):
    _a.setflags(write=False)


def gripper_width_to_motor_rad(width_m: float) -> float:
    """Gripper opening (m) to gripper motor angle (rad)."""
    return float(width_m) / GRIPPER_STROKE_M * GRIPPER_MOTOR_RAD_AT_FULL_STROKE


def gripper_motor_rad_to_width(angle_rad: float) -> float:
    """Gripper motor angle (rad) to gripper opening (m)."""
    return float(angle_rad) / GRIPPER_MOTOR_RAD_AT_FULL_STROKE * GRIPPER_STROKE_M


__all__ = [
    "ARM_ACTUATORS",
    "ARM_JOINTS",
    "DRIVER_KD",
    "DRIVER_KP",
    "FINGER_TRAVEL_M",
    "GRIPPER_ACTUATOR",
    "GRIPPER_JOINT_NAMES",
    "GRIPPER_KD",
    "GRIPPER_KP",
    "GRIPPER_MASS_KG",
    "GRIPPER_MOTOR_ID",
    "GRIPPER_MOTOR_MODEL",
    "GRIPPER_MOTOR_RAD_AT_FULL_STROKE",
    "GRIPPER_STROKE_M",
    "GRIPPER_TENDON",
    "GRIPPER_TORQUE_MAX_NM",
    "GRIPPER_VMAX_M_S",
    "HOME_QPOS_RAD",
    "JOINT_LOWER_RAD",
    "JOINT_NAMES",
    "JOINT_TORQUE_LIMIT_NM",
    "JOINT_TORQUE_MAX_NM",
    "JOINT_UPPER_RAD",
    "JOINT_VMAX_RAD_S",
    "JointSpec",
    "LINK_MASSES_KG",
    "MASTER_ID_OFFSET",
    "MJCF_PATH",
    "MOTOR_IDS",
    "MOTOR_MODEL_TORQUE_MAX_NM",
    "NUM_ARM_JOINTS",
    "TCP_OFFSET_IN_LINK6_M",
    "TCP_SITE",
    "URDF_PATH",
    "gripper_motor_rad_to_width",
    "gripper_width_to_motor_rad",
]
