"""Safety rules of the arm driver, each a small function or class of its own.

The control loop (`drivers.arm`) evaluates these every cycle. A rule only
*detects*; the loop reacts. Two reactions exist:

- hold: keep commanding the current joint command (non-finite target, the
  first stage of the watchdog);
- damping, the safe state: kp = 0, kd raised, position command = measured
  position, velocity command 0. It is latched until the driver is restarted.

No rule ever produces a position command outside the joint limits:
`clamp_to_limits` is the last step before any command is encoded.
"""

from __future__ import annotations

import enum
import signal
import threading
from dataclasses import dataclass, field
from types import FrameType
from typing import Callable, Mapping

import numpy as np

from drivers.bus import BusStats
from drivers.damiao import MotorError
from drivers.errors import ConfigError


class FaultRule(enum.Enum):
    """Which rule put the arm into damping."""

    WATCHDOG = "watchdog"
    STALE_FEEDBACK = "stale_feedback"
    MOTOR_ERROR = "motor_error"
    OVER_CURRENT = "over_current"
    BUS = "bus"
    SIGNAL = "signal"
    POSITION_LIMIT = "position_limit"
    COMMAND_ERROR = "command_error"
    REQUESTED = "requested"
    INVALID_TARGET = "invalid_target"
    POSITION_JUMP = "position_jump"
    TEMPERATURE = "temperature"
    CONTROL_THREAD = "control_thread"


@dataclass(frozen=True)
class Fault:
    """Why the arm went to damping.

    Attributes:
        rule: The rule that fired.
        message: Human-readable reason (what, which motors, measured vs allowed).
        motor_ids: Motors involved (empty when not motor specific).
        stamp_s: `time.monotonic()` when the rule fired (s).
    """

    rule: FaultRule
    message: str
    motor_ids: tuple[int, ...] = field(default_factory=tuple)
    stamp_s: float = 0.0


# -- target shaping (applied to every command) -------------------------------------
def clamp_to_limits(q_rad: np.ndarray, lower_rad: np.ndarray, upper_rad: np.ndarray) -> np.ndarray:
    """Clamp joint positions (rad) elementwise into [lower, upper]."""
    return np.minimum(np.maximum(np.asarray(q_rad, dtype=float), lower_rad), upper_rad)


def limit_step(previous_rad: np.ndarray, target_rad: np.ndarray, max_step_rad: np.ndarray) -> np.ndarray:
    """Move from ``previous`` toward ``target`` by at most ``max_step`` per joint (rad).

    ``max_step`` is vmax (rad/s) times the control period (s).
    """
    previous = np.asarray(previous_rad, dtype=float)
    step = np.clip(np.asarray(target_rad, dtype=float) - previous, -max_step_rad, max_step_rad)
    return previous + step


def gain_ramp_scale(now_s: float, ramp_start_s: float, ramp_s: float) -> float:
    """Fraction 0..1 of the running gains ``now_s`` into a ramp of ``ramp_s`` that began at ``ramp_start_s``.

    A cycle that read its clock just before the ramp began gets 0, not a negative gain.
    """
    if ramp_s <= 0:
        return 1.0
    return min(1.0, max(0.0, (now_s - ramp_start_s) / ramp_s))


def soft_limit_torque(
    q_rad: np.ndarray, soft_lower_rad: np.ndarray, soft_upper_rad: np.ndarray, stiffness_nm_per_rad: np.ndarray
) -> np.ndarray:
    """Restoring torque (N m) of a spring pulling each joint back to [soft_lower, soft_upper]; zero inside.

    Args:
        q_rad: Measured joint positions (6,) rad.
        soft_lower_rad: Soft lower limits (6,) rad.
        soft_upper_rad: Soft upper limits (6,) rad.
        stiffness_nm_per_rad: Spring stiffness per joint (6,) N m/rad.
    """
    q = np.asarray(q_rad, dtype=float)
    return np.asarray(stiffness_nm_per_rad, dtype=float) * (np.clip(q, soft_lower_rad, soft_upper_rad) - q)


def is_finite_target(target: np.ndarray) -> bool:
    """True when every element of a target is a finite number."""
    return bool(np.all(np.isfinite(np.asarray(target, dtype=float))))


class InvalidTargetCounter:
    """Decides when rejected (non-finite) targets become a fault.

    A rejected target before the first valid one is a fault at once (the policy never produced a
    usable action); after that, ``max_in_a_row`` consecutive rejections are.

    Args:
        max_in_a_row: Consecutive rejected targets that make a fault (>= 1).
    """

    def __init__(self, max_in_a_row: int) -> None:
        if max_in_a_row < 1:
            raise ConfigError(f"max rejected targets in a row must be >= 1, got {max_in_a_row}")
        self.max_in_a_row = max_in_a_row
        self.in_a_row = 0
        self.seen_valid = False

    def accept(self) -> None:
        """Record a valid target."""
        self.in_a_row = 0
        self.seen_valid = True

    def reject(self) -> str | None:
        """Record a rejected target; return the fault's reason, or None while it is tolerated."""
        self.in_a_row += 1
        if not self.seen_valid:
            return "non-finite target before the first valid one"
        if self.in_a_row >= self.max_in_a_row:
            return f"{self.in_a_row} non-finite targets in a row (limit {self.max_in_a_row})"
        return None


# -- watchdog ------------------------------------------------------------------------
class WatchdogStatus(enum.Enum):
    """Watchdog verdict."""

    IDLE = "idle"
    """No target was ever given: the arm holds its start pose."""
    OK = "ok"
    HOLD = "hold"
    DAMP = "damp"


class Watchdog:
    """Target watchdog: no new target for ``hold_after_s`` -> hold; for ``damp_after_s`` -> damping.

    Args:
        hold_after_s: Target age after which the arm holds its command (s).
        damp_after_s: Target age after which the arm goes to damping (s).
    """

    def __init__(self, hold_after_s: float, damp_after_s: float) -> None:
        if not 0.0 < hold_after_s <= damp_after_s:
            raise ConfigError(
                f"watchdog needs 0 < hold_after_s <= damp_after_s, got {hold_after_s} and {damp_after_s}"
            )
        self.hold_after_s = hold_after_s
        self.damp_after_s = damp_after_s
        self._last_feed_s: float | None = None

    def feed(self, now_s: float) -> None:
        """Record that a new target arrived at ``now_s`` (monotonic, s)."""
        self._last_feed_s = now_s

    def status(self, now_s: float) -> WatchdogStatus:
        """Verdict at ``now_s`` (monotonic, s)."""
        if self._last_feed_s is None:
            return WatchdogStatus.IDLE
        age_s = now_s - self._last_feed_s
        if age_s >= self.damp_after_s:
            return WatchdogStatus.DAMP
        if age_s >= self.hold_after_s:
            return WatchdogStatus.HOLD
        return WatchdogStatus.OK

    def age_s(self, now_s: float) -> float | None:
        """Seconds since the last target, or None if none arrived."""
        return None if self._last_feed_s is None else now_s - self._last_feed_s


# -- feedback rules ------------------------------------------------------------------
def stale_motors(stamps_s: Mapping[int, float | None], now_s: float, max_age_s: float) -> list[int]:
    """Motors whose newest feedback is older than ``max_age_s`` (or missing).

    Args:
        stamps_s: Motor id -> monotonic arrival time of its newest feedback (None: never).
        now_s: Current monotonic time (s).
        max_age_s: Allowed feedback age (s).
    """
    return sorted(m for m, stamp in stamps_s.items() if stamp is None or now_s - stamp > max_age_s)


class StaleFeedbackDetector:
    """Flags motors whose feedback is too old *and* that missed enough control cycles.

    Age alone would misfire after a pause of the whole driver process (the
    receive thread has not yet drained the frames that arrived meanwhile);
    counting the control cycles without a new frame does not, because no
    cycles run during such a pause.

    Args:
        max_age_s: Feedback age that counts as stale (s).
        min_cycles: Consecutive cycles without a new frame that count as stale.
    """

    def __init__(self, max_age_s: float, min_cycles: int) -> None:
        if not (max_age_s > 0 and min_cycles >= 1):
            raise ConfigError(f"stale feedback needs max_age_s > 0 and min_cycles >= 1, got {max_age_s}, {min_cycles}")
        self.max_age_s = max_age_s
        self.min_cycles = min_cycles
        self._last_stamp: dict[int, float | None] = {}
        self._missed: dict[int, int] = {}

    def update(self, stamps_s: Mapping[int, float | None], now_s: float) -> list[int]:
        """Add one control cycle; return the stale motors (sorted)."""
        for motor_id, stamp in stamps_s.items():
            fresh = stamp is not None and stamp != self._last_stamp.get(motor_id)
            self._missed[motor_id] = 0 if fresh else self._missed.get(motor_id, 0) + 1
            self._last_stamp[motor_id] = stamp
        aged = stale_motors(stamps_s, now_s, self.max_age_s)
        return [m for m in aged if self._missed[m] >= self.min_cycles]


def faulted_motors(error_codes: Mapping[int, MotorError], expect_enabled: bool = True) -> dict[int, MotorError]:
    """Motors reporting a fault code (or, when enabled operation is expected, not ENABLED)."""
    bad = {}
    for motor_id, code in error_codes.items():
        if code.is_fault or (expect_enabled and code is not MotorError.ENABLED):
            bad[motor_id] = code
    return bad


class OverCurrentCounter:
    """Counts consecutive cycles each motor's |torque| exceeds its limit.

    Args:
        limits_nm: Motor id -> torque magnitude counted as over-current (N m).
        cycles: Consecutive over-limit cycles that make a fault.
    """

    def __init__(self, limits_nm: Mapping[int, float], cycles: int) -> None:
        if cycles < 1:
            raise ConfigError(f"over-current cycles must be >= 1, got {cycles}")
        self.limits_nm = dict(limits_nm)
        self.cycles = cycles
        self._count = {motor_id: 0 for motor_id in self.limits_nm}

    def update(self, torques_nm: Mapping[int, float]) -> list[int]:
        """Add one cycle of torque readings; return motors over the limit for ``cycles`` cycles."""
        tripped = []
        for motor_id, limit in self.limits_nm.items():
            torque = torques_nm.get(motor_id)
            over = torque is not None and abs(torque) > limit
            self._count[motor_id] = self._count[motor_id] + 1 if over else 0
            if self._count[motor_id] >= self.cycles:
                tripped.append(motor_id)
        return tripped

    def reset(self) -> None:
        """Forget all counts."""
        self._count = {motor_id: 0 for motor_id in self.limits_nm}


class PositionJumpDetector:
    """Flags a position reading that moved farther since the motor's previous reading than it can.

    The allowed step between two readings ``dt`` apart is ``margin * v_max * (dt + period)``: the
    extra period covers readings that arrive back to back after a delay in the receive path (each
    reply still follows one command, one control period after the previous one).

    Args:
        v_max_rad_s: Motor id -> fastest plausible speed (rad/s), e.g. the motor's VMAX range.
        period_s: Control period (s).
        margin: Factor over v_max (> 1 leaves room for timing jitter).
    """

    def __init__(self, v_max_rad_s: Mapping[int, float], period_s: float, margin: float) -> None:
        if not (period_s > 0 and margin >= 1.0):
            raise ConfigError(f"position jump check needs period_s > 0 and margin >= 1, got {period_s}, {margin}")
        self.v_max_rad_s = dict(v_max_rad_s)
        self.period_s = period_s
        self.margin = margin
        self._last: dict[int, tuple[int, float, float]] = {}

    def allowed_step_rad(self, motor_id: int, dt_s: float) -> float:
        """Largest plausible change of ``motor_id``'s reading over ``dt_s`` (rad)."""
        return self.margin * self.v_max_rad_s[motor_id] * (max(dt_s, 0.0) + self.period_s)

    def update(self, readings: Mapping[int, tuple[int, float, float]]) -> dict[int, tuple[float, float]]:
        """Add the newest readings; return the motors that jumped.

        Args:
            readings: Motor id -> (frame count, position (rad), arrival time (s)).

        Returns:
            Motor id -> (step (rad), allowed step (rad)) of each implausible new reading.
        """
        jumped = {}
        for motor_id, (count, position, stamp) in readings.items():
            previous = self._last.get(motor_id)
            if previous is not None and previous[0] == count:
                continue  # no new frame since the last cycle
            self._last[motor_id] = (count, position, stamp)
            if previous is None or motor_id not in self.v_max_rad_s:
                continue
            step = abs(position - previous[1])
            allowed = self.allowed_step_rad(motor_id, stamp - previous[2])
            if not step <= allowed:
                jumped[motor_id] = (step, allowed)
        return jumped


class TemperatureMonitor:
    """Warn, then damp, on the hotter of each motor's MOS and rotor temperatures.

    Args:
        warn_c: Temperature that logs a warning (deg C).
        damp_c: Temperature that is a fault (deg C); must lie below the motor's own over-temperature line.
    """

    def __init__(self, warn_c: float, damp_c: float) -> None:
        if not 0.0 < warn_c <= damp_c:
            raise ConfigError(f"temperature lines need 0 < warn <= damp, got warn {warn_c} and damp {damp_c} deg C")
        self.warn_c = warn_c
        self.damp_c = damp_c
        self._warned: set[int] = set()

    def update(self, temps_c: Mapping[int, tuple[float, float]]) -> tuple[dict[int, float], dict[int, float]]:
        """Add one set of (MOS, rotor) readings (deg C).

        Returns:
            (motors newly over the warning line, motors over the damping line), each motor id -> deg C.
            A motor is reported as newly warm once, until it cools below the warning line.
        """
        new_warm, hot = {}, {}
        for motor_id, (mos_c, rotor_c) in temps_c.items():
            t = max(mos_c, rotor_c)
            if t >= self.damp_c:
                hot[motor_id] = t
            if t >= self.warn_c and motor_id not in self._warned:
                self._warned.add(motor_id)
                new_warm[motor_id] = t
            elif t < self.warn_c:
                self._warned.discard(motor_id)
        return new_warm, hot


def joints_outside_limits(
    q_rad: np.ndarray, lower_rad: np.ndarray, upper_rad: np.ndarray, margin_rad: float
) -> list[int]:
    """Indices of joints whose reading lies more than ``margin_rad`` outside the limits."""
    q = np.asarray(q_rad, dtype=float)
    return [int(i) for i in np.flatnonzero((q < lower_rad - margin_rad) | (q > upper_rad + margin_rad))]


def joints_far_from_command(q_rad: np.ndarray, command_rad: np.ndarray, max_error_rad: float) -> list[int]:
    """Indices of joints more than ``max_error_rad`` from their command (gain-raise guard)."""
    error = np.abs(np.asarray(q_rad, dtype=float) - np.asarray(command_rad, dtype=float))
    return [int(i) for i in np.flatnonzero(~(error <= max_error_rad))]


def bus_fault(stats: BusStats, send_errors_before: int) -> str | None:
    """Reason the bus can no longer be trusted, or None.

    Args:
        stats: Current bus counters.
        send_errors_before: Send-error count at start-up; any increase is a fault.
    """
    if stats.bus_off:
        return "CAN controller is bus-off (check wiring, termination and bit rate)"
    if stats.send_errors > send_errors_before:
        return f"CAN send failed ({stats.send_errors - send_errors_before} errors): {stats.last_error}"
    if not stats.receive_alive:
        return f"CAN receive thread stopped: {stats.last_error}"
    return None


# -- signals -------------------------------------------------------------------------
class SignalStop:
    """Context manager turning SIGINT / SIGTERM into a call of ``on_signal(name)``.

    The callback runs in the main thread (Python signal semantics) and must be
    quick: the arm driver only latches damping there. Previous handlers are
    restored on exit. Only usable from the main thread.

    Args:
        on_signal: Called with the signal name ("SIGINT" or "SIGTERM").
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, on_signal: Callable[[str], None]) -> None:
        self._on_signal = on_signal
        self._previous: dict[int, object] = {}
        self.received: str | None = None

    def __enter__(self) -> SignalStop:
        if threading.current_thread() is not threading.main_thread():
            raise ConfigError("SignalStop must be entered from the main thread")
        for sig in self.SIGNALS:
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.received = signal.Signals(signum).name
        self._on_signal(self.received)

    def __exit__(self, *exc_info: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()


__all__ = [
    "Fault",
    "FaultRule",
    "InvalidTargetCounter",
    "OverCurrentCounter",
    "PositionJumpDetector",
    "TemperatureMonitor",
    "SignalStop",
    "StaleFeedbackDetector",
    "Watchdog",
    "WatchdogStatus",
    "bus_fault",
    "clamp_to_limits",
    "faulted_motors",
    "is_finite_target",
    "joints_far_from_command",
    "joints_outside_limits",
    "limit_step",
    "stale_motors",
]
