"""Typed configuration of the driver package: every default lives here, once.

`BusConfig` says how to open the CAN interface, `ArmConfig` how the arm driver
behaves (rates, gains, safety thresholds, timings). Tests shorten the timings;
nothing else re-defaults them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Mapping

from drivers.errors import ConfigError
from drivers.motors import DAMIAO_FACTORY_RANGES, MitRanges
from drivers.realtime import check_priority
from robots.arx_r5 import (
    ARM_JOINTS,
    DRIVER_KD,
    JOINT_LOWER_RAD,
    JOINT_UPPER_RAD,
    DRIVER_KP,
    GRIPPER_KD,
    GRIPPER_KP,
    GRIPPER_MOTOR_ID,
    GRIPPER_MOTOR_MODEL,
    MASTER_ID_OFFSET,
    NUM_ARM_JOINTS,
)

DAMIAO_OT_VALUE_MIN_C: float = 80.0
"""Lowest over-temperature line a Damiao motor accepts (register 2, OT_Value, range [80, 200) deg C in the
maker's register table, as the `damiao-motor` package reproduces it). The driver's own temperature lines stay
below it, so the driver damps before the motor's firmware cuts its output with a MOS/rotor over-temperature code."""

SMALLEST_JOINT_RANGE_RAD: float = float((JOINT_UPPER_RAD - JOINT_LOWER_RAD).min())

REALTIME_PRIORITY: int = 50
"""Default SCHED_FIFO priority of the control and receive threads: above every normal process,
below the kernel's own real-time threads (ros2_control's default too)."""


@dataclass(frozen=True)
class BusConfig:
    """How to open the CAN interface.

    Attributes:
        interface: python-can interface name ("socketcan", "slcan", "gs_usb", "virtual", ...).
        channel: Interface channel ("can0"; a unique name per test for "virtual").
        bitrate: Bit rate (bit/s); the arm runs classical CAN at 1 Mbit/s.
        master_id_offset: Feedback id minus motor id.
        send_timeout_s: Longest a send may block before it counts as a send error (s).
        receive_poll_s: Receive thread wake-up period when the bus is silent (s).
        receive_priority: SCHED_FIFO priority of the receive thread (1..99), None for normal
            scheduling; without permission it runs normally and logs one warning (`drivers.realtime`).
    """

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = 1_000_000
    master_id_offset: int = MASTER_ID_OFFSET
    send_timeout_s: float = 0.005
    receive_poll_s: float = 0.05
    receive_priority: int | None = REALTIME_PRIORITY

    def __post_init__(self) -> None:
        check_priority(self.receive_priority, "BusConfig.receive_priority")
        if not self.interface:
            raise ConfigError("BusConfig.interface must name a python-can interface, got an empty string")
        if self.bitrate <= 0:
            raise ConfigError(f"BusConfig.bitrate must be > 0 bit/s, got {self.bitrate}")
        if not (self.send_timeout_s > 0 and self.receive_poll_s > 0):
            raise ConfigError(
                f"BusConfig timeouts must be > 0 s, got send {self.send_timeout_s}, receive poll {self.receive_poll_s}"
            )


def _default_motor_models() -> Mapping[int, str]:
    models = {spec.motor_id: spec.motor_model for spec in ARM_JOINTS.values()}
    models[GRIPPER_MOTOR_ID] = GRIPPER_MOTOR_MODEL
    return MappingProxyType(models)


@dataclass(frozen=True)
class ArmConfig:
    """Arm driver behaviour. Per-joint tuples are in `robots.arx_r5.JOINT_NAMES` order.

    Attributes:
        bus: CAN interface settings.
        control_hz: Control loop rate (Hz).
        control_priority: SCHED_FIFO priority of the control thread (1..99), None for normal scheduling;
            without permission it runs normally and logs one warning (`drivers.realtime`).
        kp: Running joint stiffness (N m/rad), 6 values.
        kd: Running joint damping (N m s/rad), 6 values.
        damping_kd: Raised joint damping of the safe state (N m s/rad), 6 values.
        gripper_kp: Gripper motor stiffness (N m/rad).
        gripper_kd: Gripper motor damping (N m s/rad).
        gripper_damping_kd: Gripper damping in the safe state (N m s/rad).
        gain_ramp_s: Time to ramp gains from damping to running (s).
        shutdown_damping_s: Damping time before the motors are disabled (s).
        startup_timeout_s: Longest wait for every motor to answer at start-up (s).
        max_start_error_rad: kp is never raised while a joint is farther than this from its command (rad).
        watchdog_hold_s: Target age after which the arm holds (s).
        watchdog_damp_s: Target age after which the arm goes to damping (s).
        first_segment_s: Duration of the interpolation toward the first target, before an interval between
            targets has been measured (s); the policy period (run_arm sets 1 / --hz).
        feedback_timeout_s: Feedback age from any motor that triggers damping (s).
        overcurrent_fraction: |torque| above this fraction of the joint's torque max counts as over-current.
        overcurrent_cycles: Consecutive over-current cycles that trigger damping.
        position_limit_margin_rad: A reading this far outside the limits triggers damping (rad).
        max_rejected_targets: Consecutive non-finite targets that trigger damping (any one before the
            first valid target does).
        position_jump_margin: A reading that moved more than this factor times the motor's VMAX range
            times (the time since its previous reading + one period) triggers damping.
        temp_warn_c: MOS or rotor temperature that logs a warning, once per motor (deg C).
        temp_damp_c: MOS or rotor temperature that triggers damping (deg C); below
            `DAMIAO_OT_VALUE_MIN_C`, the lowest line the motor's own protection can be set to.
        gravity_ff: Add gravity feed-forward torque (Pinocchio RNEA) while running and damping.
        send_torque: False for a dry run: motors stay disabled and are polled with refresh frames.
        motor_models: Motor id -> Damiao model name (arm joints plus gripper).
        model_ranges: Model name -> MIT field ranges (must match the motors' PMAX/VMAX/TMAX).
        range_overrides_by_id: Motor id -> ranges replacing the model's for that motor.
        verify_registers: At start-up, before any enable, read every motor's CTRL_MODE (must be MIT),
            PMAX/VMAX/TMAX (must equal the ranges above) and OT_Value (must lie above temp_damp_c).
        adopt_register_ranges: Use the motors' PMAX/VMAX/TMAX registers instead of refusing a mismatch.
        motor_comm_timeout_s: Written to every motor's TIMEOUT register at start-up and read back (s,
            in 50 us units): a motor that hears no command for this long cuts its output. None leaves
            the register alone. Not written in a dry run.
        gravcomp_kd: Joint damping in gravity-compensation (hand-guiding) mode (N m s/rad), 6 values.
        soft_limit_margin_rad: In gravity compensation, the soft limits lie this far inside the joint
            limits (rad); past them a spring pulls the joint back.
        soft_limit_kp: Stiffness of that spring (N m/rad), 6 values.
    """

    bus: BusConfig = field(default_factory=BusConfig)
    control_hz: float = 500.0
    control_priority: int | None = REALTIME_PRIORITY
    kp: tuple[float, ...] = tuple(float(x) for x in DRIVER_KP)
    kd: tuple[float, ...] = tuple(float(x) for x in DRIVER_KD)
    damping_kd: tuple[float, ...] = (4.0, 4.0, 4.0, 1.5, 1.5, 1.0)
    gripper_kp: float = GRIPPER_KP
    gripper_kd: float = GRIPPER_KD
    gripper_damping_kd: float = 0.3
    gain_ramp_s: float = 1.0
    shutdown_damping_s: float = 2.0
    startup_timeout_s: float = 1.0
    max_start_error_rad: float = 0.2
    watchdog_hold_s: float = 0.3
    watchdog_damp_s: float = 1.0
    first_segment_s: float = 0.1
    feedback_timeout_s: float = 0.05
    overcurrent_fraction: float = 0.95
    overcurrent_cycles: int = 20
    position_limit_margin_rad: float = 0.1
    max_rejected_targets: int = 3
    position_jump_margin: float = 2.0
    temp_warn_c: float = 65.0
    temp_damp_c: float = 75.0
    gravity_ff: bool = True
    send_torque: bool = True
    motor_models: Mapping[int, str] = field(default_factory=_default_motor_models)
    model_ranges: Mapping[str, MitRanges] = field(default_factory=lambda: DAMIAO_FACTORY_RANGES)
    range_overrides_by_id: Mapping[int, MitRanges] | None = None
    verify_registers: bool = True
    adopt_register_ranges: bool = False
    motor_comm_timeout_s: float | None = 0.2
    gravcomp_kd: tuple[float, ...] = (0.3, 0.3, 0.3, 0.1, 0.1, 0.05)
    soft_limit_margin_rad: float = 0.05
    soft_limit_kp: tuple[float, ...] = (20.0, 20.0, 20.0, 5.0, 5.0, 5.0)

    def __post_init__(self) -> None:
        check_priority(self.control_priority, "ArmConfig.control_priority")
        for name in ("kp", "kd", "damping_kd", "gravcomp_kd", "soft_limit_kp"):
            values = getattr(self, name)
            if len(values) != NUM_ARM_JOINTS or not all(math.isfinite(v) and v >= 0 for v in values):
                raise ConfigError(f"ArmConfig.{name} needs {NUM_ARM_JOINTS} finite values >= 0, got {values!r}")
        positive = (
            "control_hz",
            "gain_ramp_s",
            "startup_timeout_s",
            "max_start_error_rad",
            "feedback_timeout_s",
            "first_segment_s",
            "overcurrent_fraction",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ConfigError(f"ArmConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if self.shutdown_damping_s < 0 or self.position_limit_margin_rad < 0:
            raise ConfigError(
                "ArmConfig.shutdown_damping_s and position_limit_margin_rad must be >= 0, got "
                f"{self.shutdown_damping_s} and {self.position_limit_margin_rad}"
            )
        if self.motor_comm_timeout_s is not None and not 0 < self.motor_comm_timeout_s <= 200_000.0:
            raise ConfigError(
                f"ArmConfig.motor_comm_timeout_s must be in (0, 200000] s (uint32 of 50 us) or None, "
                f"got {self.motor_comm_timeout_s!r}"
            )
        if not 0.0 <= self.soft_limit_margin_rad < 0.5 * SMALLEST_JOINT_RANGE_RAD:
            raise ConfigError(
                f"ArmConfig.soft_limit_margin_rad must be in [0, {0.5 * SMALLEST_JOINT_RANGE_RAD:.3f}) rad (half the "
                f"smallest joint range), got {self.soft_limit_margin_rad!r}"
            )
        if self.max_rejected_targets < 1:
            raise ConfigError(f"ArmConfig.max_rejected_targets must be >= 1, got {self.max_rejected_targets}")
        if not self.position_jump_margin >= 1.0:
            raise ConfigError(f"ArmConfig.position_jump_margin must be >= 1, got {self.position_jump_margin}")
        if not 0.0 < self.temp_warn_c <= self.temp_damp_c < DAMIAO_OT_VALUE_MIN_C:
            raise ConfigError(
                f"ArmConfig needs 0 < temp_warn_c <= temp_damp_c < {DAMIAO_OT_VALUE_MIN_C} deg C (the lowest "
                f"over-temperature line of the motors' own protection), got {self.temp_warn_c} and {self.temp_damp_c}"
            )
        if self.overcurrent_cycles < 1:
            raise ConfigError(f"ArmConfig.overcurrent_cycles must be >= 1, got {self.overcurrent_cycles}")
        if not 0 < self.watchdog_hold_s <= self.watchdog_damp_s:
            raise ConfigError(
                "ArmConfig needs 0 < watchdog_hold_s <= watchdog_damp_s, got "
                f"{self.watchdog_hold_s} and {self.watchdog_damp_s}"
            )
        expected_ids = {spec.motor_id for spec in ARM_JOINTS.values()} | {GRIPPER_MOTOR_ID}
        if set(self.motor_models) != expected_ids:
            raise ConfigError(
                f"ArmConfig.motor_models must name motor ids {sorted(expected_ids)}, got {sorted(self.motor_models)}"
            )

    @property
    def period_s(self) -> float:
        """Control period (s)."""
        return 1.0 / self.control_hz


__all__ = ["ArmConfig", "BusConfig", "DAMIAO_OT_VALUE_MIN_C", "REALTIME_PRIORITY"]
