"""The arm's motor ids and names, its control modes, and the records the driver returns."""

from __future__ import annotations

import enum
from typing import Callable, Mapping, NamedTuple

import numpy as np

from drivers.damiao import MotorError
from drivers.safety import Fault
from robots.arx_r5 import ARM_JOINTS, GRIPPER_MOTOR_ID

GravityModel = Callable[[np.ndarray], np.ndarray]
"""q (6,) rad -> gravity torques (6,) N m."""

JOINT_MOTOR_IDS: tuple[int, ...] = tuple(spec.motor_id for spec in ARM_JOINTS.values())
ALL_MOTOR_IDS: tuple[int, ...] = JOINT_MOTOR_IDS + (GRIPPER_MOTOR_ID,)
MOTOR_NAMES: Mapping[int, str] = {**{s.motor_id: s.name for s in ARM_JOINTS.values()}, GRIPPER_MOTOR_ID: "gripper"}


class ControlMode(enum.Enum):
    """State of the control thread."""

    STOPPED = "stopped"
    MONITOR = "monitor"
    """Dry run: motors disabled, polled with refresh frames; no torque."""
    DAMPING = "damping"
    RAMPING = "ramping"
    ACTIVE = "active"
    GRAVITY_COMP = "gravity_comp"
    """Hand-guiding: kp 0, small kd, gravity feed-forward, a spring back past each soft limit."""


class ArmState(NamedTuple):
    """Measured state of the arm (from the motors' latest feedback)."""

    q_rad: np.ndarray
    """Joint positions (6,) rad."""
    dq_rad_s: np.ndarray
    """Joint velocities (6,) rad/s."""
    torque_nm: np.ndarray
    """Joint torques (6,) N m."""
    gripper_width_m: float
    gripper_torque_nm: float
    motor_errors: Mapping[int, MotorError]
    oldest_stamp_s: float
    """`time.monotonic()` of the oldest motor feedback in this state (s)."""
    mode: ControlMode
    fault: Fault | None


class LoopStats(NamedTuple):
    """Control-loop timing and feedback statistics since start."""

    cycles: int
    overruns: int
    """Cycles that started more than one period late."""
    missed_feedback_cycles: int
    """Cycles in which at least one motor had not answered the previous cycle's frame."""
    missed_feedback_frames: int
    periods_s: np.ndarray
    """Measured periods between consecutive cycle starts, most recent last (s)."""
    busy_s: np.ndarray
    """Compute-and-send time of each cycle, aligned with ``periods_s`` (s)."""


def motor_list(motor_ids, describe: Callable[[int], str]) -> str:
    """``"4 (joint3): <describe(4)>, 8 (gripper): ..."``: how every message names motors."""
    return ", ".join(f"{m} ({MOTOR_NAMES[m]}): {describe(m)}" for m in motor_ids)


__all__ = ["ALL_MOTOR_IDS", "ArmState", "ControlMode", "GravityModel", "JOINT_MOTOR_IDS", "LoopStats", "MOTOR_NAMES",
           "motor_list"]
