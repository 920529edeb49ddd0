"""The fault rules of the arm: what the control loop checks on every feedback snapshot, and at start-up.

`FaultRules` holds the stateful detectors of `drivers.safety`, set up for this arm and its MIT
ranges (stale feedback, over-current, position jumps, temperatures), and turns one feedback
snapshot into the first `Fault` it finds, with a message naming the motors. `check_start_feedback`
refuses implausible first feedback. Nothing here sends a frame or changes a mode: the state machine
(`drivers.arm.driver`) latches what these return.
"""

from __future__ import annotations

import logging
from typing import Callable, Mapping

import numpy as np

from drivers import safety
from drivers.bus import BusStats, TimedFeedback
from drivers.config import ArmConfig
from drivers.damiao import quantum
from drivers.errors import StartupError
from drivers.arm.types import ALL_MOTOR_IDS, JOINT_MOTOR_IDS, MOTOR_NAMES, motor_list
from drivers.motors import MitRanges
from drivers.safety import Fault, FaultRule
from robots.arx_r5 import GRIPPER_MOTOR_ID, GRIPPER_TORQUE_MAX_NM, JOINT_LOWER_RAD, JOINT_NAMES, JOINT_UPPER_RAD

LOG = logging.getLogger(__name__)


class FaultRules:
    """Every per-cycle detection rule of one driver.

    Args:
        config: Driver settings (timeouts, lines, cycle counts).
        ranges: Motor id -> MIT ranges (the position-jump speeds follow VMAX).
        tau_limit_nm: Torque each joint can be commanded (6,) N m (over-current lines are a fraction of it).
    """

    def __init__(self, config: ArmConfig, ranges: Mapping[int, MitRanges], tau_limit_nm: np.ndarray) -> None:
        self.config = config
        self._stale = safety.StaleFeedbackDetector(
            config.feedback_timeout_s, max(1, int(np.ceil(config.feedback_timeout_s * config.control_hz)))
        )
        self._temperature = safety.TemperatureMonitor(config.temp_warn_c, config.temp_damp_c)
        self.send_errors_at_start = 0
        """Send errors the bus had counted when the driver started (the bus rule counts only new ones)."""
        self.set_ranges(ranges, tau_limit_nm)

    def set_ranges(self, ranges: Mapping[int, MitRanges], tau_limit_nm: np.ndarray) -> None:
        """Over-current lines and position-jump speeds for these ranges (at construction, and when adopted)."""
        cfg = self.config
        self.ranges = ranges
        limits = {m: cfg.overcurrent_fraction * t for m, t in zip(JOINT_MOTOR_IDS, tau_limit_nm)}
        limits[GRIPPER_MOTOR_ID] = cfg.overcurrent_fraction * GRIPPER_TORQUE_MAX_NM
        self._overcurrent = safety.OverCurrentCounter(limits, cfg.overcurrent_cycles)
        self._jumps = safety.PositionJumpDetector(
            {m: ranges[m].v_max_rad_s for m in ALL_MOTOR_IDS}, cfg.period_s, cfg.position_jump_margin
        )

    # -- start-up --------------------------------------------------------------------
    def check_start_feedback(self, feedback: Mapping[int, TimedFeedback]) -> None:
        """Refuse implausible start-up feedback (all zeros, fault codes, far outside limits).

        Raises:
            StartupError: Naming the motors or joints and what they read.
        """
        codes = {m: f.feedback.error_code for m, f in feedback.items()}
        bad = safety.faulted_motors(codes, expect_enabled=self.config.send_torque)
        if bad:
            raise StartupError(f"motors report errors at start-up: {motor_list(bad, lambda m: bad[m].name)}")
        if all(
            abs(f.feedback.position_rad) <= quantum(-self.ranges[m].p_max_rad, self.ranges[m].p_max_rad, 16)
            for m, f in feedback.items()
        ):
            raise StartupError(
                "every motor position reads 0: feedback is not plausible (motors not zeroed or not reporting); "
                "refusing to start"
            )
        q = np.array([feedback[m].feedback.position_rad for m in JOINT_MOTOR_IDS])
        margin = self.config.position_limit_margin_rad
        outside = safety.joints_outside_limits(q, JOINT_LOWER_RAD, JOINT_UPPER_RAD, margin)
        if outside:
            text = ", ".join(
                f"{JOINT_NAMES[i]} reads {q[i]:.3f} rad, limits [{JOINT_LOWER_RAD[i]}, {JOINT_UPPER_RAD[i]}]"
                for i in outside
            )
            raise StartupError(f"joints outside their limits at start-up: {text}; check zeroing")

    # -- every cycle -----------------------------------------------------------------
    def evaluate(self, now_s: float, snap: Mapping[int, TimedFeedback], bus_stats: BusStats) -> Fault | None:
        """Run every detection rule once; return the first fault found (bus, stale, code, limits, current)."""
        reason = safety.bus_fault(bus_stats, self.send_errors_at_start)
        if reason is not None:
            return Fault(FaultRule.BUS, reason, (), now_s)
        return (
            self._check_stale(now_s, snap)
            or self._check_motor_codes(now_s, snap)
            or self._check_position_readings(now_s, snap)
            or self._check_position_jumps(now_s, snap)
            or self._check_temperatures(now_s, snap)
            or self._check_over_current(now_s, snap)
        )

    def _check_stale(self, now_s: float, snap: Mapping[int, TimedFeedback]) -> Fault | None:
        stamps = {m: (snap[m].stamp_s if m in snap else None) for m in ALL_MOTOR_IDS}
        stale = self._stale.update(stamps, now_s)
        if not stale:
            return None
        ages = motor_list(
            stale, lambda m: "never" if stamps[m] is None else f"{(now_s - stamps[m]) * 1e3:.0f} ms"
        )
        limit_ms = self.config.feedback_timeout_s * 1e3
        return Fault(FaultRule.STALE_FEEDBACK, f"stale feedback (limit {limit_ms:.0f} ms): {ages}", tuple(stale), now_s)

    def _check_motor_codes(self, now_s: float, snap: Mapping[int, TimedFeedback]) -> Fault | None:
        bad = safety.faulted_motors({m: snap[m].feedback.error_code for m in ALL_MOTOR_IDS})
        if not bad:
            return None
        return Fault(FaultRule.MOTOR_ERROR, f"motor error: {motor_list(bad, lambda m: bad[m].name)}", tuple(bad), now_s)

    def _check_position_readings(self, now_s: float, snap: Mapping[int, TimedFeedback]) -> Fault | None:
        q = np.array([snap[m].feedback.position_rad for m in JOINT_MOTOR_IDS])
        margin = self.config.position_limit_margin_rad
        outside = safety.joints_outside_limits(q, JOINT_LOWER_RAD, JOINT_UPPER_RAD, margin)
        if not outside:
            return None
        text = ", ".join(f"{JOINT_NAMES[i]} at {q[i]:.3f} rad" for i in outside)
        motors = tuple(JOINT_MOTOR_IDS[i] for i in outside)
        return Fault(FaultRule.POSITION_LIMIT, f"reading far outside joint limits: {text}", motors, now_s)

    def _check_position_jumps(self, now_s: float, snap: Mapping[int, TimedFeedback]) -> Fault | None:
        readings = {m: (snap[m].count, snap[m].feedback.position_rad, snap[m].stamp_s) for m in ALL_MOTOR_IDS}
        jumped = self._jumps.update(readings)
        return _motor_fault(FaultRule.POSITION_JUMP,
                            "position reading jumped farther than the motor can move between two readings",
                            jumped, lambda m: f"{jumped[m][0]:.3f} rad > {jumped[m][1]:.3f} rad", now_s)

    def _check_temperatures(self, now_s: float, snap: Mapping[int, TimedFeedback]) -> Fault | None:
        temps = {m: (snap[m].feedback.temp_mos_c, snap[m].feedback.temp_rotor_c) for m in ALL_MOTOR_IDS}
        warm, hot = self._temperature.update(temps)
        for m, t in warm.items():
            LOG.warning(
                "motor %d (%s) at %.0f deg C (MOS %d, rotor %d): above the warning line %.0f deg C, damping at %.0f",
                m, MOTOR_NAMES[m], t, *temps[m], self.config.temp_warn_c, self.config.temp_damp_c,
            )
        return _motor_fault(FaultRule.TEMPERATURE, f"motor temperature at or above {self.config.temp_damp_c:.0f} deg C",
                            hot, lambda m: f"MOS {temps[m][0]} / rotor {temps[m][1]} deg C", now_s)

    def _check_over_current(self, now_s: float, snap: Mapping[int, TimedFeedback]) -> Fault | None:
        tripped = self._overcurrent.update({m: snap[m].feedback.torque_nm for m in ALL_MOTOR_IDS})
        return _motor_fault(
            FaultRule.OVER_CURRENT, f"over-current for {self.config.overcurrent_cycles} cycles", tripped,
            lambda m: f"{snap[m].feedback.torque_nm:.2f} N m > {self._overcurrent.limits_nm[m]:.2f}", now_s,
        )


def _motor_fault(
    rule: FaultRule, what: str, motors: Mapping[int, object], describe: Callable[[int], str], now_s: float
) -> Fault | None:
    """A fault naming each motor in `motors` (``"<what>: 4 (joint3): <describe(4)>, ..."``), None when empty."""
    if not motors:
        return None
    return Fault(rule, f"{what}: {motor_list(motors, describe)}", tuple(motors), now_s)


__all__ = ["FaultRules"]
