"""`ArxR5`: the arm driver (start-up, 500 Hz control thread, safety reactions, shutdown).

Layering: `drivers.damiao` encodes frames, `drivers.bus.CanBus` moves them and
keeps the motors' latest feedback, `drivers.safety` detects faults, and this
module owns the arm's state machine::

    start():  open bus -> registers (CTRL_MODE MIT, PMAX/VMAX/TMAX, OT_Value; write TIMEOUT)
              -> clear errors -> enable -> wait for every motor
              -> refuse on bad feedback -> DAMPING (command = measured)
              -> RAMPING (gains 0 -> running, refused if a joint is > 0.2 rad off) -> ACTIVE
              any exception or `request_stop` on the way -> damping, disable, close bus
    ACTIVE -> GRAVITY_COMP (`enter_gravity_compensation`, for hand-guiding; final until close)
    any fault -> DAMPING, latched until the driver is restarted
    close():  DAMPING for `shutdown_damping_s` -> disable -> close bus

Damping comes from the control thread while it runs; without it (a start-up
refusal, a dead control thread) the calling thread sends kd-only frames.

Each control cycle interpolates from the previous command toward the latest
target over the measured target interval, limits the step to vmax * dt,
clamps to the joint limits, adds gravity feed-forward and sends one MIT frame
per motor. Damping (kp = 0, kd raised, command = measured position) is the
safe state.
"""

from __future__ import annotations

import enum
import logging
import math
import threading
import time
from types import MappingProxyType
from typing import Callable, Mapping, NamedTuple

import can
import numpy as np

from drivers.bus import CanBus, TimedFeedback
from drivers.config import ArmConfig
from drivers.damiao import (
    REGISTER_ARBITRATION_ID,
    TIMEOUT_UNIT_S,
    CtrlMode,
    MotorError,
    Register,
    SpecialCommand,
    encode_mit,
    encode_refresh,
    encode_special,
    quantum,
)
from drivers.errors import (
    BusError,
    ConfigError,
    NotConnected,
    RegisterError,
    SafetyViolation,
    StartupError,
    TargetError,
)
from drivers.motors import MitRanges, ranges_for_motors
from drivers.realtime import promote_current_thread
from drivers import safety
from drivers.safety import Fault, FaultRule, WatchdogStatus
from robots.arx_r5 import (
    ARM_JOINTS,
    GRIPPER_MOTOR_ID,
    GRIPPER_STROKE_M,
    GRIPPER_TORQUE_MAX_NM,
    GRIPPER_VMAX_M_S,
    JOINT_LOWER_RAD,
    JOINT_NAMES,
    JOINT_TORQUE_MAX_NM,
    JOINT_UPPER_RAD,
    JOINT_VMAX_RAD_S,
    NUM_ARM_JOINTS,
    gripper_motor_rad_to_width,
    gripper_width_to_motor_rad,
)

LOG = logging.getLogger(__name__)

GravityModel = Callable[[np.ndarray], np.ndarray]
"""q (6,) rad -> gravity torques (6,) N m."""

JOINT_MOTOR_IDS: tuple[int, ...] = tuple(spec.motor_id for spec in ARM_JOINTS.values())
ALL_MOTOR_IDS: tuple[int, ...] = JOINT_MOTOR_IDS + (GRIPPER_MOTOR_ID,)
MOTOR_NAMES: Mapping[int, str] = {**{s.motor_id: s.name for s in ARM_JOINTS.values()}, GRIPPER_MOTOR_ID: "gripper"}

_GRIPPER_MAX_RAD = gripper_width_to_motor_rad(GRIPPER_STROKE_M)
_GRIPPER_VMAX_RAD_S = gripper_width_to_motor_rad(GRIPPER_VMAX_M_S)
_GRIPPER_HOLD_TORQUE_NM = 0.5 * GRIPPER_TORQUE_MAX_NM
"""Squeeze torque of a held object: the vendor's hold line, half the gripper's max torque."""
_STARTUP_RESEND_S = 0.1
_MAX_SEGMENT_S = 0.5
_PERIOD_HISTORY = 60_000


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


def load_gravity_model() -> GravityModel:
    """Gravity torques from `robots.arx_r5.kinematics.ArmKinematics` (Pinocchio RNEA).

    Raises:
        ConfigError: The kinematics module is not importable.
    """
    try:
        from robots.arx_r5.kinematics import ArmKinematics
    except ImportError as exc:
        raise ConfigError(
            f"gravity feed-forward needs robots.arx_r5.kinematics.ArmKinematics ({exc}); "
            "set ArmConfig(gravity_ff=False) to run without it"
        ) from exc
    return ArmKinematics().gravity_torques


class ArxR5:
    """ARX-R5 arm on a CAN bus, as a context manager.

    Args:
        config: Driver behaviour and bus settings.
        gravity_model: Optional q -> gravity torque callable; by default
            `load_gravity_model()` when ``config.gravity_ff`` is set.
        bus_factory: Optional factory of an opened python-can bus (tests).

    Example:
        >>> with ArxR5(ArmConfig()) as arm:          # doctest: +SKIP
        ...     arm.set_target(HOME_QPOS_RAD, gripper_width_m=0.05)
    """

    def __init__(
        self,
        config: ArmConfig | None = None,
        gravity_model: GravityModel | None = None,
        bus_factory: Callable[[], can.BusABC] | None = None,
    ) -> None:
        self.config = config or ArmConfig()
        cfg = self.config
        self.ranges: Mapping[int, MitRanges] = ranges_for_motors(
            cfg.motor_models, cfg.model_ranges, cfg.range_overrides_by_id
        )
        if cfg.gravity_ff and gravity_model is None:
            gravity_model = load_gravity_model()
        self._gravity = gravity_model if cfg.gravity_ff else None
        self._bus = CanBus(cfg.bus, self.ranges, bus_factory)
        self._kp = np.array(cfg.kp)
        self._kd = np.array(cfg.kd)
        self._kd_damp = np.array(cfg.damping_kd)
        self._kd_gravcomp = np.array(cfg.gravcomp_kd)
        self._soft_kp = np.array(cfg.soft_limit_kp)
        self._soft_lower = JOINT_LOWER_RAD + cfg.soft_limit_margin_rad
        self._soft_upper = JOINT_UPPER_RAD - cfg.soft_limit_margin_rad
        self._derive_from_ranges()
        self._watchdog = safety.Watchdog(cfg.watchdog_hold_s, cfg.watchdog_damp_s)
        self._stale = safety.StaleFeedbackDetector(
            cfg.feedback_timeout_s, max(1, int(np.ceil(cfg.feedback_timeout_s * cfg.control_hz)))
        )
        self._invalid_targets = safety.InvalidTargetCounter(cfg.max_rejected_targets)
        self._temperature = safety.TemperatureMonitor(cfg.temp_warn_c, cfg.temp_damp_c)
        # Set by request_stop (a signal handler): a plain attribute, so the handler takes no lock.
        self._stop_reason: str | None = None
        # True from the first clear-error/enable frame until the motors were sent disable.
        self._torque_may_be_on = False
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._mode = ControlMode.STOPPED
        self._fault: Fault | None = None
        self._faults: list[Fault] = []
        self._ramp_start_s = 0.0
        self._send_errors_at_start = 0
        self._speed_limit_rad_s = float("inf")
        # Target as given by the caller (guarded by _lock), with a sequence number and arrival times.
        self._target_q = np.zeros(NUM_ARM_JOINTS)
        self._target_gripper_rad = 0.0
        self._target_seq = 0
        self._target_times_s: list[float] = []
        self._rejected_targets = 0
        self._clamped_joints: tuple[int, ...] = ()
        # Owned by the control thread.
        self._command_q = np.zeros(NUM_ARM_JOINTS)
        self._command_gripper_rad = 0.0
        self._segment = (np.zeros(NUM_ARM_JOINTS), np.zeros(NUM_ARM_JOINTS), 0.0, 1.0)
        self._seen_seq = 0
        self._holding = False
        self._last_send_s: float | None = None
        self._cycles = self._overruns = self._missed_cycles = self._missed_frames = 0
        self._periods_s = np.zeros(_PERIOD_HISTORY)
        self._busy_s = np.zeros(_PERIOD_HISTORY)

    def _derive_from_ranges(self) -> None:
        """Torque limits, over-current lines and the position-jump speeds follow the MIT ranges."""
        cfg = self.config
        frame_t_max = np.array([self.ranges[m].t_max_nm for m in JOINT_MOTOR_IDS])
        self._tau_limit = np.minimum(JOINT_TORQUE_MAX_NM, frame_t_max)
        self._check_gains_fit_frames()
        limits = {m: cfg.overcurrent_fraction * t for m, t in zip(JOINT_MOTOR_IDS, self._tau_limit)}
        limits[GRIPPER_MOTOR_ID] = cfg.overcurrent_fraction * GRIPPER_TORQUE_MAX_NM
        self._overcurrent = safety.OverCurrentCounter(limits, cfg.overcurrent_cycles)
        self._jumps = safety.PositionJumpDetector(
            {m: self.ranges[m].v_max_rad_s for m in ALL_MOTOR_IDS}, cfg.period_s, cfg.position_jump_margin
        )

    def _check_gains_fit_frames(self) -> None:
        for i, motor_id in enumerate(JOINT_MOTOR_IDS):
            r = self.ranges[motor_id]
            kd_max = max(self._kd[i], self._kd_damp[i], self._kd_gravcomp[i])
            if max(self._kp[i], 0.0) > r.kp_max or kd_max > r.kd_max:
                raise ConfigError(
                    f"{JOINT_NAMES[i]} gains kp {self._kp[i]}, kd {self._kd[i]}, damping kd {self._kd_damp[i]}, "
                    f"gravity-compensation kd {self._kd_gravcomp[i]} "
                    f"exceed the motor's frame ranges kp <= {r.kp_max}, kd <= {r.kd_max}"
                )

    # -- context manager -------------------------------------------------------------
    def __enter__(self) -> ArxR5:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    @property
    def mode(self) -> ControlMode:
        """Current control mode."""
        with self._lock:
            return self._mode

    @property
    def fault(self) -> Fault | None:
        """First fault since start, or None."""
        with self._lock:
            return self._fault

    @property
    def faults(self) -> list[Fault]:
        """Every distinct fault since start (first one first)."""
        with self._lock:
            return list(self._faults)

    @property
    def bus(self) -> CanBus:
        """The CAN bus (for its counters)."""
        return self._bus

    @property
    def control_thread(self) -> threading.Thread | None:
        """The control thread while it runs (for its scheduling policy)."""
        return self._thread

    # -- start-up --------------------------------------------------------------------
    def start(self) -> None:
        """Bring the arm up: handshake, checks, damping, gain ramp.

        Any exception (a refusal, a stop request, KeyboardInterrupt) leaves the motors damped for
        ``shutdown_damping_s``, then disabled, and the bus closed.

        Raises:
            NotConnected: The interface cannot be opened or motors do not answer.
            StartupError: Feedback is implausible, a motor reports a fault, a joint drifted
                more than ``max_start_error_rad`` during the ramp, or `request_stop` was called.
        """
        if self._thread is not None:
            return
        self._check_stop_requested()
        self._bus.open()
        started = False
        try:
            self._start_on_open_bus()
            started = True
        finally:
            if not started:
                self._damp_then_disable("start-up failed")

    def _start_on_open_bus(self) -> None:
        """Register checks, handshake, start-up checks, control thread, gain ramp (the bus is open)."""
        if self.config.verify_registers:
            self._verify_registers()
        self._send_errors_at_start = self._bus.stats().send_errors
        feedback = self._handshake()
        self._check_start_feedback(feedback)
        q = np.array([feedback[m].feedback.position_rad for m in JOINT_MOTOR_IDS])
        self._command_q = safety.clamp_to_limits(q, JOINT_LOWER_RAD, JOINT_UPPER_RAD)
        self._command_gripper_rad = float(
            np.clip(feedback[GRIPPER_MOTOR_ID].feedback.position_rad, 0.0, _GRIPPER_MAX_RAD)
        )
        with self._lock:
            self._target_q = self._command_q.copy()
            self._target_gripper_rad = self._command_gripper_rad
            self._mode = ControlMode.DAMPING if self.config.send_torque else ControlMode.MONITOR
        self._segment = (self._command_q.copy(), self._command_q.copy(), time.monotonic(), 1.0)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="arx-r5-control", daemon=True)
        self._thread.start()
        if self.config.send_torque:
            self._ramp_gains()

    def _check_stop_requested(self) -> None:
        reason = self._stop_reason
        if reason is not None:
            raise StartupError(f"start-up aborted: {reason}")

    def _read_register(self, motor_id: int, rid: Register) -> float | int:
        self._check_stop_requested()
        try:
            return self._bus.read_register(motor_id, rid, self.config.startup_timeout_s)
        except RegisterError as exc:
            raise NotConnected(
                f"motor {motor_id} ({MOTOR_NAMES[motor_id]}) did not answer a read of register {rid.name} ({int(rid)}) "
                f"within {self.config.startup_timeout_s:.2f} s; check power, wiring and motor ids"
            ) from exc

    def _verify_registers(self) -> None:
        """Every motor in MIT mode with the configured PMAX/VMAX/TMAX; write and read back TIMEOUT."""
        cfg = self.config
        adopted = {}
        for m in ALL_MOTOR_IDS:
            who = f"motor {m} ({MOTOR_NAMES[m]})"
            mode = self._read_register(m, Register.CTRL_MODE)
            if mode != CtrlMode.MIT:
                name = CtrlMode(mode).name if mode in tuple(CtrlMode) else "unknown"
                raise StartupError(
                    f"{who}: register CTRL_MODE (10) reads {mode} ({name}), expected {int(CtrlMode.MIT)} (MIT); "
                    "set it with the maker's tool (write register 10, then save)"
                )
            configured = self.ranges[m]
            expected = {Register.PMAX: configured.p_max_rad, Register.VMAX: configured.v_max_rad_s,
                        Register.TMAX: configured.t_max_nm}
            read = {rid: float(self._read_register(m, rid)) for rid in expected}
            wrong = [rid for rid in expected if not math.isclose(read[rid], expected[rid], rel_tol=1e-6)]
            if wrong and not cfg.adopt_register_ranges:
                rid = wrong[0]
                raise StartupError(
                    f"{who}: register {rid.name} ({int(rid)}) reads {read[rid]:g}, expected {expected[rid]:g} "
                    f"(the range the driver encodes with); fix the configured ranges, or pass "
                    "ArmConfig(adopt_register_ranges=True) to use the motor's"
                )
            if wrong:
                adopted[m] = MitRanges(read[Register.PMAX], read[Register.VMAX], read[Register.TMAX],
                                       configured.kp_max, configured.kd_max)
                LOG.warning("%s: adopting the motor's ranges %s (configured %s)", who, adopted[m], configured)
            self._check_ot_value(m, who)
            if cfg.send_torque and cfg.motor_comm_timeout_s is not None:
                self._write_comm_timeout(m, who)
        if adopted:
            self.ranges = MappingProxyType({**self.ranges, **adopted})
            for m, ranges in adopted.items():
                self._bus.set_ranges(m, ranges)
            self._derive_from_ranges()

    def _check_ot_value(self, motor_id: int, who: str) -> None:
        ot_c = float(self._read_register(motor_id, Register.OT_VALUE))
        if not self.config.temp_damp_c < ot_c:
            raise StartupError(
                f"{who}: register OT_VALUE (2) reads {ot_c:g} deg C, not above the driver's damping line "
                f"temp_damp_c {self.config.temp_damp_c:g} deg C: the motor would cut out before the driver damps"
            )

    def _write_comm_timeout(self, motor_id: int, who: str) -> None:
        units = round(self.config.motor_comm_timeout_s / TIMEOUT_UNIT_S)
        try:
            self._bus.write_register(motor_id, Register.TIMEOUT, units, self.config.startup_timeout_s)
        except RegisterError as exc:
            raise StartupError(f"{who}: writing register TIMEOUT (9) = {units} failed: {exc}") from exc
        read = self._read_register(motor_id, Register.TIMEOUT)
        if read != units:
            raise StartupError(
                f"{who}: register TIMEOUT (9) reads {read} after a write of {units} "
                f"({self.config.motor_comm_timeout_s:g} s in 50 us units)"
            )

    def _handshake(self) -> dict[int, TimedFeedback]:
        """Clear errors and enable (or, in a dry run, refresh); wait for every motor."""
        torque = self.config.send_torque
        if torque:
            self._torque_may_be_on = True
            for motor_id in ALL_MOTOR_IDS:
                self._bus.send(motor_id, encode_special(SpecialCommand.CLEAR_ERROR))
        sent_s = time.monotonic()
        deadline_s = sent_s + self.config.startup_timeout_s
        next_send_s = sent_s
        while True:
            self._check_stop_requested()
            now_s = time.monotonic()
            if now_s >= next_send_s:
                for motor_id in ALL_MOTOR_IDS:
                    if torque:
                        self._bus.send(motor_id, encode_special(SpecialCommand.ENABLE))
                    else:
                        self._bus.send(REGISTER_ARBITRATION_ID, encode_refresh(motor_id))
                next_send_s = now_s + _STARTUP_RESEND_S
            snap = self._bus.snapshot()
            fresh = {m: snap[m] for m in ALL_MOTOR_IDS if m in snap and snap[m].stamp_s > sent_s}
            ready = len(fresh) == len(ALL_MOTOR_IDS) and (
                not torque or all(f.feedback.error_code is MotorError.ENABLED for f in fresh.values())
            )
            if ready:
                return fresh
            if now_s >= deadline_s:
                self._raise_handshake_failure(fresh)
            time.sleep(0.002)

    def _raise_handshake_failure(self, fresh: Mapping[int, TimedFeedback]) -> None:
        missing = [m for m in ALL_MOTOR_IDS if m not in fresh]
        where = f"{self.config.bus.interface}:{self.config.bus.channel}"
        if missing:
            names = ", ".join(f"{m} ({MOTOR_NAMES[m]})" for m in missing)
            raise NotConnected(
                f"motor ids {names} did not answer within {self.config.startup_timeout_s:.2f} s on {where}; "
                "check power, wiring, termination and motor ids"
            )
        codes = ", ".join(f"{m} ({MOTOR_NAMES[m]}): {fresh[m].feedback.error_code.name}" for m in fresh
                          if fresh[m].feedback.error_code is not MotorError.ENABLED)
        raise StartupError(f"motors did not enable within {self.config.startup_timeout_s:.2f} s: {codes}")

    def _check_start_feedback(self, feedback: Mapping[int, TimedFeedback]) -> None:
        """Refuse implausible start-up feedback (all zeros, fault codes, far outside limits)."""
        codes = {m: f.feedback.error_code for m, f in feedback.items()}
        bad = safety.faulted_motors(codes, expect_enabled=self.config.send_torque)
        if bad:
            text = ", ".join(f"{m} ({MOTOR_NAMES[m]}): {c.name}" for m, c in bad.items())
            raise StartupError(f"motors report errors at start-up: {text}")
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

    def _ramp_gains(self) -> None:
        """Ramp gains from damping to running; refuse while a joint is far from its command."""
        q = self.state().q_rad
        far = safety.joints_far_from_command(q, self._command_q, self.config.max_start_error_rad)
        if far:
            raise StartupError(self._far_message(q, self._command_q, far))
        self._check_stop_requested()
        with self._lock:
            if self._fault is not None:
                raise StartupError(f"start-up aborted: {self._fault.message}")
            self._ramp_start_s = time.monotonic()
            self._mode = ControlMode.RAMPING
        deadline_s = time.monotonic() + self.config.gain_ramp_s + 1.0
        LOG.info("gain ramp: %.2f s from damping to running gains", self.config.gain_ramp_s)
        while time.monotonic() < deadline_s:
            self._check_stop_requested()
            with self._lock:
                if self._fault is not None:
                    raise StartupError(f"gain ramp aborted, arm left damping: {self._fault.message}")
                if self._mode is ControlMode.ACTIVE:
                    LOG.info("arm active on %s:%s", self.config.bus.interface, self.config.bus.channel)
                    return
            time.sleep(0.005)
        raise StartupError(f"gain ramp did not finish within {self.config.gain_ramp_s + 1.0:.1f} s")

    def _far_message(self, q: np.ndarray, command: np.ndarray, far: list[int]) -> str:
        text = ", ".join(f"{JOINT_NAMES[i]} {q[i]:.3f} rad vs command {command[i]:.3f} rad" for i in far)
        return f"refusing to raise kp: joints more than {self.config.max_start_error_rad} rad from command: {text}"

    def _stop_and_disable(self) -> None:
        """Stop the control thread, disable the motors (when torque was on) and close the bus."""
        self._stop_thread()
        if self.config.send_torque and self._bus.is_open:
            self._disable_all()
            self._torque_may_be_on = False
        self._bus.close()
        with self._lock:
            self._mode = ControlMode.STOPPED

    # -- commands from the caller ----------------------------------------------------
    def set_target(self, q_rad: np.ndarray, gripper_width_m: float | None = None) -> bool:
        """Stream a new joint target (feeds the watchdog).

        Args:
            q_rad: Joint position target (6,) rad; clamped to the joint limits.
            gripper_width_m: Gripper opening target (m), clamped to the stroke;
                None keeps the previous gripper target.

        Returns:
            True if accepted; False if rejected as non-finite (the arm holds). A rejected target
            before the first valid one, or ``max_rejected_targets`` in a row, latches damping.

        Raises:
            TargetError: Wrong shape.
            NotConnected: The driver is not running.
            SafetyViolation: The arm is damping after a fault, or this is a dry run.
        """
        q = np.asarray(q_rad, dtype=float)
        if q.shape != (NUM_ARM_JOINTS,):
            raise TargetError(f"q_rad must have shape ({NUM_ARM_JOINTS},), got {q.shape}")
        now_s = time.monotonic()
        with self._lock:
            self._check_accepting_targets()
            gripper = self._target_gripper_rad if gripper_width_m is None else gripper_width_m
            accepted = safety.is_finite_target(np.append(q, gripper))
            if accepted:
                self._accept_target(q, gripper_width_m, now_s)
                reason = None
            else:
                self._rejected_targets += 1
                self._target_q = self._command_q.copy()
                self._target_seq += 1
                reason = self._invalid_targets.reject()
        if not accepted:
            LOG.warning("rejected non-finite target %s (gripper %s); holding position", q, gripper_width_m)
        if reason is not None:
            self._latch(Fault(FaultRule.INVALID_TARGET, f"{reason}: q {q}, gripper {gripper_width_m}", (), now_s))
        return accepted

    def _accept_target(self, q: np.ndarray, gripper_width_m: float | None, now_s: float) -> None:
        """Store a finite target and feed the watchdog (called with the lock held)."""
        self._invalid_targets.accept()
        self._target_q = safety.clamp_to_limits(q, JOINT_LOWER_RAD, JOINT_UPPER_RAD)
        self._log_clamping(q, self._target_q)
        if gripper_width_m is not None:
            width = float(np.clip(gripper_width_m, 0.0, GRIPPER_STROKE_M))
            self._target_gripper_rad = gripper_width_to_motor_rad(width)
        self._target_seq += 1
        self._target_times_s = (self._target_times_s + [now_s])[-2:]
        self._watchdog.feed(now_s)

    def _log_clamping(self, requested: np.ndarray, clamped: np.ndarray) -> None:
        """Warn when the set of joints whose target is clamped to a limit changes."""
        hit = tuple(int(i) for i in np.flatnonzero(requested != clamped))
        if hit and hit != self._clamped_joints:
            text = ", ".join(f"{JOINT_NAMES[i]} {requested[i]:.3f} -> {clamped[i]:.3f} rad" for i in hit)
            LOG.warning("target clamped to joint limits: %s", text)
        self._clamped_joints = hit

    def _check_accepting_targets(self) -> None:
        if self._mode is ControlMode.STOPPED:
            raise NotConnected("arm driver is not running; use it as a context manager or call start()")
        if self._mode is ControlMode.MONITOR:
            raise SafetyViolation("dry run: targets are not accepted (motors stay disabled)")
        if self._fault is not None:
            raise SafetyViolation(f"arm is damping after a fault and accepts no targets: {self._fault.message}")
        if self._mode is ControlMode.GRAVITY_COMP:
            raise SafetyViolation("gravity compensation: joint targets are not accepted (use set_gripper_target)")

    def enter_gravity_compensation(self) -> None:
        """Hand-guiding mode: every joint at kp 0 and ``gravcomp_kd``, torque = gravity feed-forward.

        A joint past its soft limit (``soft_limit_margin_rad`` inside the joint limit) gets a spring
        back toward it (``soft_limit_kp``); a reading past the hard limit plus
        ``position_limit_margin_rad`` latches damping, as every other rule still does. The target
        watchdog does not apply (there are no joint targets). The gripper keeps tracking
        `set_gripper_target`. Final until `close`.

        Raises:
            ConfigError: The driver runs without a gravity model (the arm would fall).
            NotConnected: The driver is not running.
            SafetyViolation: The arm is not ACTIVE (dry run, ramping, or damping after a fault).
        """
        if self._gravity is None:
            raise ConfigError("gravity compensation needs the gravity feed-forward (ArmConfig.gravity_ff=True)")
        with self._lock:
            if self._mode is ControlMode.STOPPED:
                raise NotConnected("arm driver is not running; use it as a context manager or call start()")
            if self._fault is not None:
                raise SafetyViolation(f"arm is damping after a fault: {self._fault.message}")
            if self._mode is not ControlMode.ACTIVE:
                raise SafetyViolation(f"gravity compensation needs mode active, the arm is {self._mode.value}")
            self._mode = ControlMode.GRAVITY_COMP
        LOG.info("gravity compensation: kp 0, kd %s, soft limits %.3f rad inside the joint limits",
                 self.config.gravcomp_kd, self.config.soft_limit_margin_rad)

    def set_gripper_target(self, width_m: float) -> None:
        """Gripper opening target (m), clamped to the stroke, in gravity-compensation mode.

        Raises:
            TargetError: ``width_m`` is not a finite number.
            SafetyViolation: The arm is not in gravity compensation (in ACTIVE use `set_target`), or damping.
            NotConnected: The driver is not running.
        """
        if not math.isfinite(width_m):
            raise TargetError(f"gripper width must be a finite number in [0, {GRIPPER_STROKE_M}] m, got {width_m}")
        width = float(np.clip(width_m, 0.0, GRIPPER_STROKE_M))
        with self._lock:
            if self._mode is ControlMode.STOPPED:
                raise NotConnected("arm driver is not running; use it as a context manager or call start()")
            if self._fault is not None:
                raise SafetyViolation(f"arm is damping after a fault and accepts no targets: {self._fault.message}")
            if self._mode is not ControlMode.GRAVITY_COMP:
                raise SafetyViolation(f"set_gripper_target needs gravity compensation, the arm is {self._mode.value}")
            self._target_gripper_rad = gripper_width_to_motor_rad(width)

    def request_damping(self, reason: str, rule: FaultRule = FaultRule.REQUESTED) -> None:
        """Latch the safe state (damping) now (not from a signal handler: it takes the driver's lock)."""
        self._latch(Fault(rule, reason, (), time.monotonic()))

    def request_stop(self, reason: str) -> None:
        """Stop from any state; safe to call from a signal handler (it only sets an attribute).

        A start-up in progress (or not yet begun) raises `StartupError` and ends damped, then
        disabled; a running arm latches damping (rule SIGNAL) within one control period. The
        request is final for this driver object.
        """
        if self._stop_reason is None:
            self._stop_reason = reason

    @property
    def stop_requested(self) -> str | None:
        """The reason given to `request_stop`, or None."""
        return self._stop_reason

    def set_speed_limit(self, speed_rad_s: float | None) -> None:
        """Cap every joint's command speed below its vmax (rad/s); None removes the cap."""
        if speed_rad_s is not None and not speed_rad_s > 0:
            raise ConfigError(f"speed limit must be > 0 rad/s or None, got {speed_rad_s}")
        with self._lock:
            self._speed_limit_rad_s = float("inf") if speed_rad_s is None else float(speed_rad_s)

    def move_to(
        self,
        q_goal_rad: np.ndarray,
        gripper_width_m: float | None = None,
        speed_rad_s: float = 0.3,
        tolerance_rad: float = 0.02,
        timeout_s: float = 30.0,
    ) -> float:
        """Move slowly to a joint goal and block until reached.

        Args:
            q_goal_rad: Joint goal (6,) rad.
            gripper_width_m: Gripper goal (m), or None to keep it.
            speed_rad_s: Joint speed cap during the move (rad/s).
            tolerance_rad: Largest remaining joint error counted as reached (rad).
            timeout_s: Longest wait (s).

        Returns:
            Largest remaining joint error (rad).

        Raises:
            SafetyViolation: The goal was not reached in time, or a fault occurred.
        """
        goal = safety.clamp_to_limits(np.asarray(q_goal_rad, dtype=float), JOINT_LOWER_RAD, JOINT_UPPER_RAD)
        self.set_speed_limit(speed_rad_s)
        deadline_s = time.monotonic() + timeout_s
        try:
            while True:
                self.set_target(goal, gripper_width_m)
                error = float(np.max(np.abs(self.state().q_rad - goal)))
                if error <= tolerance_rad:
                    return error
                if time.monotonic() > deadline_s:
                    raise SafetyViolation(f"move_to: goal not reached within {timeout_s} s (error {error:.3f} rad)")
                time.sleep(0.02)
        finally:
            self.set_speed_limit(None)

    # -- measured state --------------------------------------------------------------
    def state(self) -> ArmState:
        """Latest measured arm state.

        Raises:
            NotConnected: Some motor never answered.
        """
        snap = self._bus.snapshot()
        missing = [m for m in ALL_MOTOR_IDS if m not in snap]
        if missing:
            raise NotConnected(f"no feedback yet from motor ids {missing}")
        fb = [snap[m].feedback for m in JOINT_MOTOR_IDS]
        gripper = snap[GRIPPER_MOTOR_ID].feedback
        with self._lock:
            mode, fault = self._mode, self._fault
        return ArmState(
            q_rad=np.array([f.position_rad for f in fb]),
            dq_rad_s=np.array([f.velocity_rad_s for f in fb]),
            torque_nm=np.array([f.torque_nm for f in fb]),
            gripper_width_m=gripper_motor_rad_to_width(gripper.position_rad),
            gripper_torque_nm=gripper.torque_nm,
            motor_errors={m: snap[m].feedback.error_code for m in ALL_MOTOR_IDS},
            oldest_stamp_s=min(snap[m].stamp_s for m in ALL_MOTOR_IDS),
            mode=mode,
            fault=fault,
        )

    def agent_pos(self) -> np.ndarray:
        """Observation vector float32[7]: six joint positions (rad) + gripper width (m)."""
        s = self.state()
        return np.append(s.q_rad, s.gripper_width_m).astype(np.float32)

    def loop_stats(self) -> LoopStats:
        """Timing statistics of the control loop since start."""
        with self._lock:
            n = min(self._cycles - 1, _PERIOD_HISTORY) if self._cycles > 1 else 0
            end = (self._cycles - 1) % _PERIOD_HISTORY
            periods = np.roll(self._periods_s, -end)[-n:] if n else np.zeros(0)
            busy = np.roll(self._busy_s, -end)[-n:] if n else np.zeros(0)
            return LoopStats(self._cycles, self._overruns, self._missed_cycles, self._missed_frames, periods, busy)

    @property
    def rejected_targets(self) -> int:
        """Number of non-finite targets rejected since start."""
        with self._lock:
            return self._rejected_targets

    # -- faults ----------------------------------------------------------------------
    def _latch(self, fault: Fault) -> None:
        with self._lock:
            if self._mode in (ControlMode.STOPPED, ControlMode.MONITOR):
                return
            if any(f.rule is fault.rule for f in self._faults):
                return
            self._faults.append(fault)
            first = self._fault is None
            if first:
                self._fault = fault
                self._mode = ControlMode.DAMPING
        if first:
            LOG.error("arm -> damping (%s): %s", fault.rule.value, fault.message)
        else:
            LOG.error("further fault while damping (%s): %s", fault.rule.value, fault.message)

    # -- control thread --------------------------------------------------------------
    def _run(self) -> None:
        promote_current_thread(self.config.control_priority, "control")
        period_s = self.config.period_s
        next_s = time.monotonic()
        previous_s: float | None = None
        try:
            self._control_loop(period_s, next_s, previous_s)
        except BaseException as exc:  # re-raised: the thread's last act is to leave the motors damping
            self._control_thread_died(exc)
            raise
        finally:
            if not self._stop.is_set():
                LOG.critical("control thread stopped unexpectedly; the motors were sent damping")

    def _control_loop(self, period_s: float, next_s: float, previous_s: float | None) -> None:
        """Run cycles at ``period_s`` until stopped."""
        while not self._stop.is_set():
            now_s = time.monotonic()
            with self._lock:
                if previous_s is not None:
                    self._periods_s[(self._cycles - 1) % _PERIOD_HISTORY] = now_s - previous_s
                self._cycles += 1
            previous_s = now_s
            self._cycle(now_s)
            with self._lock:
                self._busy_s[(self._cycles - 1) % _PERIOD_HISTORY] = time.monotonic() - now_s
            next_s += period_s
            late_s = time.monotonic() - next_s
            if late_s > period_s:
                with self._lock:
                    self._overruns += 1
                next_s = time.monotonic()
            _sleep_until(next_s)

    def _control_thread_died(self, exc: BaseException) -> None:
        """Latch a fault and send one set of kd-only damping frames: a motor keeps its last MIT command."""
        now_s = time.monotonic()
        self._latch(Fault(FaultRule.CONTROL_THREAD, f"control thread died: {type(exc).__name__}: {exc}", (), now_s))
        if self.config.send_torque:
            self._send_open_loop_damping()

    def _cycle(self, now_s: float) -> None:
        snap = self._bus.snapshot()
        self._count_missed_feedback(snap)
        with self._lock:
            mode = self._mode
        if mode is ControlMode.MONITOR:
            frames = [(REGISTER_ARBITRATION_ID, encode_refresh(m)) for m in ALL_MOTOR_IDS]
        else:
            if self._stop_reason is not None:
                self._latch(Fault(FaultRule.SIGNAL, self._stop_reason, (), now_s))
            fault = self._evaluate_rules(now_s, snap)
            if fault is not None:
                self._latch(fault)
            frames = self._command_frames(now_s, snap)
        self._send(frames, now_s)

    def _count_missed_feedback(self, snap: Mapping[int, TimedFeedback]) -> None:
        if self._last_send_s is None:
            return
        missed = sum(1 for m in ALL_MOTOR_IDS if m not in snap or snap[m].stamp_s <= self._last_send_s)
        if missed:
            with self._lock:
                self._missed_cycles += 1
                self._missed_frames += missed

    def _evaluate_rules(self, now_s: float, snap: Mapping[int, TimedFeedback]) -> Fault | None:
        """Run every detection rule once; return the first fault found (bus, stale, code, limits, current)."""
        reason = safety.bus_fault(self._bus.stats(), self._send_errors_at_start)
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
        ages = ", ".join(
            f"{m} ({MOTOR_NAMES[m]}): " + ("never" if stamps[m] is None else f"{(now_s - stamps[m]) * 1e3:.0f} ms")
            for m in stale
        )
        limit_ms = self.config.feedback_timeout_s * 1e3
        return Fault(FaultRule.STALE_FEEDBACK, f"stale feedback (limit {limit_ms:.0f} ms): {ages}", tuple(stale), now_s)

    def _check_motor_codes(self, now_s: float, snap: Mapping[int, TimedFeedback]) -> Fault | None:
        bad = safety.faulted_motors({m: snap[m].feedback.error_code for m in ALL_MOTOR_IDS})
        if not bad:
            return None
        text = ", ".join(f"{m} ({MOTOR_NAMES[m]}): {code.name}" for m, code in bad.items())
        return Fault(FaultRule.MOTOR_ERROR, f"motor error: {text}", tuple(bad), now_s)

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
        if not jumped:
            return None
        text = ", ".join(
            f"{m} ({MOTOR_NAMES[m]}): {step:.3f} rad > {allowed:.3f} rad" for m, (step, allowed) in jumped.items()
        )
        message = f"position reading jumped farther than the motor can move between two readings: {text}"
        return Fault(FaultRule.POSITION_JUMP, message, tuple(jumped), now_s)

    def _check_temperatures(self, now_s: float, snap: Mapping[int, TimedFeedback]) -> Fault | None:
        temps = {m: (snap[m].feedback.temp_mos_c, snap[m].feedback.temp_rotor_c) for m in ALL_MOTOR_IDS}
        warm, hot = self._temperature.update(temps)
        for m, t in warm.items():
            LOG.warning(
                "motor %d (%s) at %.0f deg C (MOS %d, rotor %d): above the warning line %.0f deg C, damping at %.0f",
                m, MOTOR_NAMES[m], t, *temps[m], self.config.temp_warn_c, self.config.temp_damp_c,
            )
        if not hot:
            return None
        text = ", ".join(f"{m} ({MOTOR_NAMES[m]}): MOS {temps[m][0]} / rotor {temps[m][1]} deg C" for m in hot)
        message = f"motor temperature at or above {self.config.temp_damp_c:.0f} deg C: {text}"
        return Fault(FaultRule.TEMPERATURE, message, tuple(hot), now_s)

    def _check_over_current(self, now_s: float, snap: Mapping[int, TimedFeedback]) -> Fault | None:
        tripped = self._overcurrent.update({m: snap[m].feedback.torque_nm for m in ALL_MOTOR_IDS})
        if not tripped:
            return None
        text = ", ".join(
            f"{m} ({MOTOR_NAMES[m]}): {snap[m].feedback.torque_nm:.2f} N m > {self._overcurrent.limits_nm[m]:.2f}"
            for m in tripped
        )
        message = f"over-current for {self.config.overcurrent_cycles} cycles: {text}"
        return Fault(FaultRule.OVER_CURRENT, message, tuple(tripped), now_s)

    def _command_frames(self, now_s: float, snap: Mapping[int, TimedFeedback]) -> list[tuple[int, bytes]]:
        q = np.array([snap[m].feedback.position_rad for m in JOINT_MOTOR_IDS])
        gripper_rad = snap[GRIPPER_MOTOR_ID].feedback.position_rad
        with self._lock:
            mode = self._mode
            watchdog = self._watchdog.status(now_s)
            if mode in (ControlMode.RAMPING, ControlMode.ACTIVE) and watchdog is WatchdogStatus.DAMP:
                age = self._watchdog.age_s(now_s) or 0.0
                mode = ControlMode.DAMPING
                message = f"no new target for {age:.2f} s (limit {self.config.watchdog_damp_s} s)"
                damp_fault = Fault(FaultRule.WATCHDOG, message, (), now_s)
            else:
                damp_fault = None
        if damp_fault is not None:
            self._latch(damp_fault)
        ff = self._gravity_ff(q)
        if mode is ControlMode.DAMPING:
            return self._damping_frames(q, ff)
        if mode is ControlMode.GRAVITY_COMP:
            return self._gravity_comp_frames(q, ff, gripper_rad)
        if mode is ControlMode.RAMPING:
            far = safety.joints_far_from_command(q, self._command_q, self.config.max_start_error_rad)
            if far:
                motors = tuple(JOINT_MOTOR_IDS[i] for i in far)
                self._latch(Fault(FaultRule.COMMAND_ERROR, self._far_message(q, self._command_q, far), motors, now_s))
                return self._damping_frames(q, ff)
        return self._tracking_frames(now_s, mode, watchdog, ff, gripper_rad)

    def _gravity_ff(self, q: np.ndarray) -> np.ndarray:
        if self._gravity is None:
            return np.zeros(NUM_ARM_JOINTS)
        return np.clip(np.asarray(self._gravity(q), dtype=float)[:NUM_ARM_JOINTS], -self._tau_limit, self._tau_limit)

    def _damping_frames(self, q: np.ndarray, ff: np.ndarray) -> list[tuple[int, bytes]]:
        """Safe state: kp 0, raised kd, command = measured (clamped), velocity 0, gravity ff."""
        self._command_q = safety.clamp_to_limits(q, JOINT_LOWER_RAD, JOINT_UPPER_RAD)
        with self._lock:
            self._target_q = self._command_q.copy()
        self._segment = (self._command_q.copy(), self._command_q.copy(), time.monotonic(), 1.0)
        frames = [
            (m, encode_mit(self._command_q[i], 0.0, 0.0, self._kd_damp[i], ff[i], self.ranges[m]))
            for i, m in enumerate(JOINT_MOTOR_IDS)
        ]
        gripper_p = float(np.clip(self._command_gripper_rad, 0.0, _GRIPPER_MAX_RAD))
        frames.append(
            (
                GRIPPER_MOTOR_ID,
                encode_mit(gripper_p, 0.0, 0.0, self.config.gripper_damping_kd, 0.0, self.ranges[GRIPPER_MOTOR_ID]),
            )
        )
        return frames

    def _gravity_comp_frames(self, q: np.ndarray, ff: np.ndarray, gripper_rad: float) -> list[tuple[int, bytes]]:
        """Hand-guiding: kp 0, ``gravcomp_kd``, command = measured, torque = gravity + soft-limit spring."""
        spring = safety.soft_limit_torque(q, self._soft_lower, self._soft_upper, self._soft_kp)
        torque = np.clip(ff + spring, -self._tau_limit, self._tau_limit)
        self._command_q = safety.clamp_to_limits(q, JOINT_LOWER_RAD, JOINT_UPPER_RAD)
        with self._lock:
            self._target_q = self._command_q.copy()
            gripper_goal = self._target_gripper_rad
        frames = [
            (m, encode_mit(self._command_q[i], 0.0, 0.0, self._kd_gravcomp[i], torque[i], self.ranges[m]))
            for i, m in enumerate(JOINT_MOTOR_IDS)
        ]
        frames.append((GRIPPER_MOTOR_ID, self._gripper_frame(gripper_goal, gripper_rad, 1.0)))
        return frames

    def _tracking_frames(
        self, now_s: float, mode: ControlMode, watchdog: WatchdogStatus, ff: np.ndarray, gripper_rad: float
    ) -> list[tuple[int, bytes]]:
        dt = self.config.period_s
        desired, velocity = self._interpolate(now_s, watchdog)
        with self._lock:
            speed = np.minimum(JOINT_VMAX_RAD_S, self._speed_limit_rad_s)
            holding = watchdog is WatchdogStatus.HOLD
            gripper_goal = self._command_gripper_rad if holding else self._target_gripper_rad
            if mode is ControlMode.RAMPING:
                scale = min(1.0, (now_s - self._ramp_start_s) / self.config.gain_ramp_s)
                if scale >= 1.0:
                    self._mode = ControlMode.ACTIVE
            else:
                scale = 1.0
        previous = self._command_q
        self._command_q = safety.clamp_to_limits(
            safety.limit_step(previous, desired, speed * dt), JOINT_LOWER_RAD, JOINT_UPPER_RAD
        )
        velocity = np.clip(velocity, -speed, speed)
        kp = scale * self._kp
        kd = self._kd_damp + scale * (self._kd - self._kd_damp)
        frames = [
            (m, encode_mit(self._command_q[i], velocity[i], kp[i], kd[i], ff[i], self.ranges[m]))
            for i, m in enumerate(JOINT_MOTOR_IDS)
        ]
        frames.append((GRIPPER_MOTOR_ID, self._gripper_frame(gripper_goal, gripper_rad, scale)))
        return frames

    def _interpolate(self, now_s: float, watchdog: WatchdogStatus) -> tuple[np.ndarray, np.ndarray]:
        """Desired joint position and velocity: linear from the last command to the newest target.

        The segment lasts the measured interval between the last two targets,
        so a 10 Hz policy yields smooth motion instead of 10 Hz steps.
        """
        with self._lock:
            seq, target = self._target_seq, self._target_q.copy()
            times = list(self._target_times_s)
        if watchdog is WatchdogStatus.HOLD:
            if not self._holding:
                LOG.warning("no new target for %.2f s: holding position", self.config.watchdog_hold_s)
                self._holding = True
            self._segment = (self._command_q.copy(), self._command_q.copy(), now_s, 1.0)
            return self._command_q.copy(), np.zeros(NUM_ARM_JOINTS)
        self._holding = False
        if seq != self._seen_seq:
            self._seen_seq = seq
            # Before two targets have arrived the policy's period is unknown: use the configured one,
            # not one control cycle, or the first target is reached in a jump.
            interval = times[-1] - times[-2] if len(times) == 2 else self.config.first_segment_s
            duration = float(np.clip(interval, self.config.period_s, _MAX_SEGMENT_S))
            self._segment = (self._command_q.copy(), target, now_s, duration)
        start, goal, t0, duration = self._segment
        alpha = min(1.0, (now_s - t0) / duration)
        velocity = (goal - start) / duration if alpha < 1.0 else np.zeros(NUM_ARM_JOINTS)
        return start + alpha * (goal - start), velocity

    def _gripper_frame(self, goal_rad: float, measured_rad: float, scale: float) -> bytes:
        """Gripper command, rate-limited, and never more than the hold torque's worth of kp below the
        measured angle: squeezing an object costs at most half the motor's max torque."""
        dt = self.config.period_s
        previous = self._command_gripper_rad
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
        self._command_gripper_rad = float(np.clip(command, 0.0, _GRIPPER_MAX_RAD))
        # Velocity feed-forward: the command's own rate, so kd does not brake a commanded motion (none while
        # holding: the fingers are not meant to move then).
        velocity = 0.0 if holding else (self._command_gripper_rad - previous) / dt
        kd = self.config.gripper_damping_kd + scale * (self.config.gripper_kd - self.config.gripper_damping_kd)
        kp = scale * self.config.gripper_kp
        return encode_mit(self._command_gripper_rad, velocity, kp, kd, 0.0, self.ranges[GRIPPER_MOTOR_ID])

    def _send(self, frames: list[tuple[int, bytes]], now_s: float) -> None:
        error: BusError | None = None
        for arbitration_id, data in frames:
            try:
                self._bus.send(arbitration_id, data)
            except BusError as exc:
                error = error or exc
        self._last_send_s = now_s
        if error is not None:
            self._latch(Fault(FaultRule.BUS, f"CAN send failed: {error}", (), now_s))

    # -- shutdown --------------------------------------------------------------------
    def close(self) -> None:
        """Damping for ``shutdown_damping_s``, then disable every motor and close the bus (idempotent).

        The disable is sent even when the damping wait is interrupted (KeyboardInterrupt).
        """
        self._damp_then_disable("shutdown")

    def _damp_then_disable(self, why: str) -> None:
        try:
            if self.config.send_torque and self._torque_may_be_on:
                LOG.info("%s: damping for %.1f s, then disable", why, self.config.shutdown_damping_s)
                self._damp_for(self.config.shutdown_damping_s)
        finally:
            self._stop_and_disable()

    def _damp_for(self, duration_s: float) -> None:
        """Damping for ``duration_s``: by the control thread when it runs, else open loop from here."""
        if self._thread is not None and self._thread.is_alive():
            with self._lock:
                self._mode = ControlMode.DAMPING
            time.sleep(duration_s)
            return
        end_s = time.monotonic() + duration_s
        while True:
            self._send_open_loop_damping()
            if time.monotonic() >= end_s:
                return
            _sleep_until(min(end_s, time.monotonic() + self.config.period_s))

    def _send_open_loop_damping(self) -> None:
        """kd-only damping (kp 0, no feed-forward) to every motor: safe whatever the readings say."""
        kd = dict(zip(JOINT_MOTOR_IDS, self._kd_damp))
        kd[GRIPPER_MOTOR_ID] = self.config.gripper_damping_kd
        for motor_id in ALL_MOTOR_IDS:
            try:
                self._bus.send(motor_id, encode_mit(0.0, 0.0, 0.0, float(kd[motor_id]), 0.0, self.ranges[motor_id]))
            except (BusError, NotConnected) as exc:
                LOG.error("could not send damping to motor %d (%s): %s", motor_id, MOTOR_NAMES[motor_id], exc)

    def _stop_thread(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None

    def _disable_all(self) -> None:
        for motor_id in ALL_MOTOR_IDS:
            try:
                self._bus.send(motor_id, encode_special(SpecialCommand.DISABLE))
            except (BusError, NotConnected) as exc:
                LOG.error("could not disable motor %d (%s): %s", motor_id, MOTOR_NAMES[motor_id], exc)


def _sleep_until(deadline_s: float) -> None:
    """Sleep until a monotonic deadline (s)."""
    remaining_s = deadline_s - time.monotonic()
    if remaining_s > 0:
        time.sleep(remaining_s)


__all__ = ["ALL_MOTOR_IDS", "ArmState", "ArxR5", "ControlMode", "JOINT_MOTOR_IDS", "LoopStats", "load_gravity_model"]
