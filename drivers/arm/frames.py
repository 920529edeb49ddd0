"""The MIT frames of one control cycle: damping, gravity compensation, target tracking, the gripper's hold.

`FrameBuilder` owns what the motors were last commanded (joint positions, the gripper angle, the
interpolation segment toward the newest target) and the gains, and builds each cycle's frames from
the measured pose: the damping safe state (kp 0, raised kd, command = measured), hand-guiding
(gravity feed-forward plus a spring back past each soft limit), target tracking (interpolated over
the measured target interval, limited to vmax * dt, clamped to the joint limits, gains scaled during
the ramp), the gripper's rule that caps the squeeze, and kd-only open-loop damping. It is handed the
caller's targets and the mode's inputs; it takes no lock, sends nothing and changes no mode.
"""

from __future__ import annotations

import logging
import time
from typing import Mapping, NamedTuple

import numpy as np

from drivers import safety
from drivers.arm.types import ALL_MOTOR_IDS, JOINT_MOTOR_IDS, GravityModel
from drivers.config import ArmConfig
from drivers.damiao import encode_mit
from drivers.errors import ConfigError
from drivers.motors import MitRanges
from drivers.safety import WatchdogStatus
from robots.arx_r5 import (
    GRIPPER_MOTOR_ID,
    GRIPPER_MOTOR_RAD_AT_FULL_STROKE,
    GRIPPER_TORQUE_MAX_NM,
    GRIPPER_VMAX_M_S,
    JOINT_LOWER_RAD,
    JOINT_NAMES,
    JOINT_TORQUE_MAX_NM,
    JOINT_UPPER_RAD,
    NUM_ARM_JOINTS,
    gripper_width_to_motor_rad,
)

LOG = logging.getLogger(__name__)

Frames = list[tuple[int, bytes]]
"""(arbitration id, payload) of every frame of one cycle."""

_GRIPPER_VMAX_RAD_S = gripper_width_to_motor_rad(GRIPPER_VMAX_M_S)
_GRIPPER_HOLD_TORQUE_NM = 0.5 * GRIPPER_TORQUE_MAX_NM
"""Squeeze torque of a held object: the vendor's hold line, half the gripper's max torque."""
_MAX_SEGMENT_S = 0.5


class Targets(NamedTuple):
    """The caller's joint target as the control thread last read it."""

    seq: int
    """Increments with every target (accepted or rejected)."""
    q_rad: np.ndarray
    """Joint target (6,) rad, clamped."""
    times_s: tuple[float, ...]
    """Arrival times of the last two accepted targets (s, monotonic)."""


class FrameBuilder:
    """Command state and frame encoding of one driver.

    Args:
        config: Gains, periods, segment lengths.
        ranges: Motor id -> MIT ranges the frames are encoded with.
        gravity: q -> gravity torques, or None for no feed-forward.

    Raises:
        ConfigError: A gain does not fit the motors' frame ranges.
    """

    def __init__(self, config: ArmConfig, ranges: Mapping[int, MitRanges], gravity: GravityModel | None) -> None:
        self.config = config
        self._gravity = gravity
        self._kp = np.array(config.kp)
        self._kd = np.array(config.kd)
        self._kd_damp = np.array(config.damping_kd)
        self._kd_gravcomp = np.array(config.gravcomp_kd)
        self._soft_kp = np.array(config.soft_limit_kp)
        self._soft_lower = JOINT_LOWER_RAD + config.soft_limit_margin_rad
        self._soft_upper = JOINT_UPPER_RAD - config.soft_limit_margin_rad
        self.set_ranges(ranges)
        # Owned by the control thread (read by others only as whole arrays).
        self.command_q = np.zeros(NUM_ARM_JOINTS)
        self.command_gripper_rad = 0.0
        self._segment = (np.zeros(NUM_ARM_JOINTS), np.zeros(NUM_ARM_JOINTS), 0.0, 1.0)
        self._seen_seq = 0
        self._holding = False

    def set_ranges(self, ranges: Mapping[int, MitRanges]) -> None:
        """Encode with these ranges; the joints' torque limits follow their T range."""
        self.ranges = ranges
        frame_t_max = np.array([ranges[m].t_max_nm for m in JOINT_MOTOR_IDS])
        self.tau_limit_nm = np.minimum(JOINT_TORQUE_MAX_NM, frame_t_max)
        """Torque each joint can be commanded (6,) N m: min(joint peak, frame T range)."""
        for i, motor_id in enumerate(JOINT_MOTOR_IDS):
            r = ranges[motor_id]
            kd_max = max(self._kd[i], self._kd_damp[i], self._kd_gravcomp[i])
            if max(self._kp[i], 0.0) > r.kp_max or kd_max > r.kd_max:
                raise ConfigError(
                    f"{JOINT_NAMES[i]} gains kp {self._kp[i]}, kd {self._kd[i]}, damping kd {self._kd_damp[i]}, "
                    f"gravity-compensation kd {self._kd_gravcomp[i]} "
                    f"exceed the motor's frame ranges kp <= {r.kp_max}, kd <= {r.kd_max}"
                )

    def reset(self, q_rad: np.ndarray, gripper_rad: float) -> None:
        """Start commanding from the measured pose (clamped to the limits and the stroke)."""
        self.command_q = safety.clamp_to_limits(q_rad, JOINT_LOWER_RAD, JOINT_UPPER_RAD)
        self.command_gripper_rad = float(np.clip(gripper_rad, 0.0, GRIPPER_MOTOR_RAD_AT_FULL_STROKE))
        self._segment = (self.command_q.copy(), self.command_q.copy(), time.monotonic(), 1.0)

    def gravity_ff(self, q: np.ndarray) -> np.ndarray:
        """Gravity feed-forward (6,) N m at ``q``, within the joints' torque limits (zeros without a model)."""
        if self._gravity is None:
            return np.zeros(NUM_ARM_JOINTS)
        limit = self.tau_limit_nm
        return np.clip(np.asarray(self._gravity(q), dtype=float)[:NUM_ARM_JOINTS], -limit, limit)

    def damping(self, q: np.ndarray, ff: np.ndarray) -> Frames:
        """Safe state: kp 0, raised kd, command = measured (clamped), velocity 0, gravity ff."""
        self.command_q = safety.clamp_to_limits(q, JOINT_LOWER_RAD, JOINT_UPPER_RAD)
        self._segment = (self.command_q.copy(), self.command_q.copy(), time.monotonic(), 1.0)
        frames = [
            (m, encode_mit(self.command_q[i], 0.0, 0.0, self._kd_damp[i], ff[i], self.ranges[m]))
            for i, m in enumerate(JOINT_MOTOR_IDS)
        ]
        gripper_p = float(np.clip(self.command_gripper_rad, 0.0, GRIPPER_MOTOR_RAD_AT_FULL_STROKE))
        frames.append(
            (
                GRIPPER_MOTOR_ID,
                encode_mit(gripper_p, 0.0, 0.0, self.config.gripper_damping_kd, 0.0, self.ranges[GRIPPER_MOTOR_ID]),
            )
        )
        return frames

    def gravity_comp(self, q: np.ndarray, ff: np.ndarray, gripper_rad: float, gripper_goal_rad: float) -> Frames:
        """Hand-guiding: kp 0, ``gravcomp_kd``, command = measured, torque = gravity + soft-limit spring."""
        spring = safety.soft_limit_torque(q, self._soft_lower, self._soft_upper, self._soft_kp)
        torque = np.clip(ff + spring, -self.tau_limit_nm, self.tau_limit_nm)
        self.command_q = safety.clamp_to_limits(q, JOINT_LOWER_RAD, JOINT_UPPER_RAD)
        frames = [
            (m, encode_mit(self.command_q[i], 0.0, 0.0, self._kd_gravcomp[i], torque[i], self.ranges[m]))
            for i, m in enumerate(JOINT_MOTOR_IDS)
        ]
        frames.append((GRIPPER_MOTOR_ID, self._gripper_frame(gripper_goal_rad, gripper_rad, 1.0)))
        return frames

    def tracking(
        self, now_s: float, targets: Targets, watchdog: WatchdogStatus, scale: float, speed_rad_s: np.ndarray,
        gripper_goal_rad: float, ff: np.ndarray, gripper_rad: float,
    ) -> Frames:
        """Follow the targets: interpolated, step-limited to ``speed_rad_s * dt``, clamped, gains scaled by ``scale``.

        Args:
            now_s: Cycle start (s, monotonic).
            targets: The caller's newest targets.
            watchdog: HOLD keeps the last command.
            scale: Gain ramp 0..1 (1 once active).
            speed_rad_s: Joint speed cap (6,) rad/s.
            gripper_goal_rad: Gripper motor angle to move toward (rad).
            ff: Gravity feed-forward (6,) N m.
            gripper_rad: Measured gripper motor angle (rad).
        """
        dt = self.config.period_s
        desired, velocity = self._interpolate(now_s, targets, watchdog)
        previous = self.command_q
        self.command_q = safety.clamp_to_limits(
            safety.limit_step(previous, desired, speed_rad_s * dt), JOINT_LOWER_RAD, JOINT_UPPER_RAD
        )
        velocity = np.clip(velocity, -speed_rad_s, speed_rad_s)
        kp = scale * self._kp
        kd = self._kd_damp + scale * (self._kd - self._kd_damp)
        frames = [
            (m, encode_mit(self.command_q[i], velocity[i], kp[i], kd[i], ff[i], self.ranges[m]))
            for i, m in enumerate(JOINT_MOTOR_IDS)
        ]
        frames.append((GRIPPER_MOTOR_ID, self._gripper_frame(gripper_goal_rad, gripper_rad, scale)))
        return frames

    def _interpolate(self, now_s: float, targets: Targets, watchdog: WatchdogStatus) -> tuple[np.ndarray, np.ndarray]:
        """Desired joint position and velocity: linear from the last command to the newest target.

        The segment lasts the measured interval between the last two targets,
        so a 10 Hz policy yields smooth motion instead of 10 Hz steps.
        """
        if watchdog is WatchdogStatus.HOLD:
            if not self._holding:
                LOG.warning("no new target for %.2f s: holding position", self.config.watchdog_hold_s)
                self._holding = True
            self._segment = (self.command_q.copy(), self.command_q.copy(), now_s, 1.0)
            return self.command_q.copy(), np.zeros(NUM_ARM_JOINTS)
        self._holding = False
        if targets.seq != self._seen_seq:
            self._seen_seq = targets.seq
            times = targets.times_s
            # Before two targets have arrived the policy's period is unknown: use the configured one,
            # not one control cycle, or the first target is reached in a jump.
            interval = times[-1] - times[-2] if len(times) == 2 else self.config.first_segment_s
            duration = float(np.clip(interval, self.config.period_s, _MAX_SEGMENT_S))
            self._segment = (self.command_q.copy(), targets.q_rad, now_s, duration)
        start, goal, t0, duration = self._segment
        alpha = min(1.0, (now_s - t0) / duration)
        velocity = (goal - start) / duration if alpha < 1.0 else np.zeros(NUM_ARM_JOINTS)
        return start + alpha * (goal - start), velocity

    def _gripper_frame(self, goal_rad: float, measured_rad: float, scale: float) -> bytes:
        """Gripper command, rate-limited, and never more than the hold torque's worth of kp below the
        measured angle: squeezing an object costs at most half the motor's max torque."""
        dt = self.config.period_s
        previous = self.command_gripper_rad
        step = _GRIPPER_VMAX_RAD_S * dt
        command = float(np.clip(goal_rad, previous - step, previous + step))
        # The vendor freezes the command while |torque| > half max. Bounding the command by position does the
        # same without reading the contact torque, which chatters: a rule re-checked on it every cycle let the
        # squeeze creep on to the motor's stall torque, over the over-current line.
        kp_full = self.config.gripper_kp
        floor = measured_rad - _GRIPPER_HOLD_TORQUE_NM / kp_full if kp_full > 0 else -np.inf
        holding = command < floor
        if holding:
            command = min(floor, previous + step)
        self.command_gripper_rad = float(np.clip(command, 0.0, GRIPPER_MOTOR_RAD_AT_FULL_STROKE))
        # Velocity feed-forward: the command's own rate, so kd does not brake a commanded motion (none while
        # holding: the fingers are not meant to move then).
        velocity = 0.0 if holding else (self.command_gripper_rad - previous) / dt
        kd = self.config.gripper_damping_kd + scale * (self.config.gripper_kd - self.config.gripper_damping_kd)
        kp = scale * self.config.gripper_kp
        return encode_mit(self.command_gripper_rad, velocity, kp, kd, 0.0, self.ranges[GRIPPER_MOTOR_ID])

    def open_loop_damping(self) -> Frames:
        """kd-only damping (kp 0, no feed-forward) to every motor: safe whatever the readings say."""
        kd = dict(zip(JOINT_MOTOR_IDS, self._kd_damp))
        kd[GRIPPER_MOTOR_ID] = self.config.gripper_damping_kd
        return [(m, encode_mit(0.0, 0.0, 0.0, float(kd[m]), 0.0, self.ranges[m])) for m in ALL_MOTOR_IDS]


__all__ = ["FrameBuilder", "Frames", "Targets"]
