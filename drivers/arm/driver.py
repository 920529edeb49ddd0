"""`ArxR5`: the arm driver's state machine (start-up, 500 Hz control thread, safety reactions, shutdown).

This file owns the modes and their transitions, the caller's targets, the control thread and the
order of start-up and shutdown. Each cycle it reads the bus's latest feedback, asks the fault rules
(`drivers.arm.rules`) for a fault, latches it, and sends the frames the frame builder
(`drivers.arm.frames`) makes for the mode. Start-up's register checks and handshake are
`drivers.arm.startup`::

    start():  open bus -> registers (CTRL_MODE MIT, PMAX/VMAX/TMAX, OT_Value; write TIMEOUT)
              -> clear errors -> enable -> wait for every motor
              -> refuse on bad feedback -> DAMPING (command = measured)
              -> RAMPING (gains 0 -> running, refused if a joint is > 0.2 rad off) -> ACTIVE
              any exception or `request_stop` on the way -> damping, disable, close bus
    ACTIVE -> GRAVITY_COMP (`enter_gravity_compensation`, for hand-guiding; final until close)
    any fault -> DAMPING, latched until the driver is restarted
    close():  DAMPING for `shutdown_damping_s` -> disable -> close bus

Damping comes from the control thread while it runs; without it (a start-up refusal, a dead control
thread) the calling thread sends kd-only frames.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from types import MappingProxyType
from typing import Callable, Mapping

import can
import numpy as np

from drivers import safety
from drivers.arm.frames import FrameBuilder, Frames, Targets
from drivers.arm.rules import FaultRules
from drivers.arm.startup import StartupProtocol
from drivers.arm.types import ALL_MOTOR_IDS, JOINT_MOTOR_IDS, MOTOR_NAMES, ArmState, ControlMode, GravityModel
from drivers.arm.types import LoopStats
from drivers.bus import CanBus, TimedFeedback
from drivers.config import ArmConfig
from drivers.damiao import REGISTER_ARBITRATION_ID, SpecialCommand, encode_refresh, encode_special
from drivers.errors import BusError, ConfigError, NotConnected, SafetyViolation, StartupError, TargetError
from drivers.motors import MitRanges, ranges_for_motors
from drivers.realtime import promote_current_thread
from drivers.safety import Fault, FaultRule, WatchdogStatus
from robots.arx_r5 import (
    GRIPPER_MOTOR_ID,
    GRIPPER_STROKE_M,
    JOINT_LOWER_RAD,
    JOINT_NAMES,
    JOINT_UPPER_RAD,
    JOINT_VMAX_RAD_S,
    NUM_ARM_JOINTS,
    gripper_motor_rad_to_width,
    gripper_width_to_motor_rad,
)

LOG = logging.getLogger(__name__)

_PERIOD_HISTORY = 60_000
_NOT_RUNNING = "arm driver is not running; use it as a context manager or call start()"
_NO_TARGETS = "arm is damping after a fault and accepts no targets"


def load_gravity_model() -> GravityModel:
    """Gravity torques from `robots.arx_r5.kinematics.ArmKinematics` (Pinocchio RNEA).

    Raises:
        ConfigError: The kinematics module is not importable.
    """
    try:  # imported here: Pinocchio is heavy, and a driver run with gravity_ff=False never needs it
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
        self._frames = FrameBuilder(cfg, self.ranges, self._gravity)
        self._rules = FaultRules(cfg, self.ranges, self._frames.tau_limit_nm)
        self._startup = StartupProtocol(self._bus, cfg, self._check_stop_requested)
        self._watchdog = safety.Watchdog(cfg.watchdog_hold_s, cfg.watchdog_damp_s)
        self._invalid_targets = safety.InvalidTargetCounter(cfg.max_rejected_targets)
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
        self._speed_limit_rad_s = float("inf")
        # Target as given by the caller (guarded by _lock), with a sequence number and arrival times.
        self._target_q = np.zeros(NUM_ARM_JOINTS)
        self._target_gripper_rad = 0.0
        self._target_seq = 0
        self._target_times_s: list[float] = []
        self._rejected_targets = 0
        self._clamped_joints: tuple[int, ...] = ()
        # Owned by the control thread.
        self._last_send_s: float | None = None
        self._cycles = self._overruns = self._missed_cycles = self._missed_frames = 0
        self._periods_s = np.zeros(_PERIOD_HISTORY)
        self._busy_s = np.zeros(_PERIOD_HISTORY)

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
            self._adopt_ranges(self._startup.verify_registers(self.ranges))
        self._rules.send_errors_at_start = self._bus.stats().send_errors
        if self.config.send_torque:
            self._torque_may_be_on = True
        feedback = self._startup.handshake()
        self._rules.check_start_feedback(feedback)
        q = np.array([feedback[m].feedback.position_rad for m in JOINT_MOTOR_IDS])
        self._frames.reset(q, feedback[GRIPPER_MOTOR_ID].feedback.position_rad)
        with self._lock:
            self._target_q = self._frames.command_q.copy()
            self._target_gripper_rad = self._frames.command_gripper_rad
            self._mode = ControlMode.DAMPING if self.config.send_torque else ControlMode.MONITOR
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="arx-r5-control", daemon=True)
        self._thread.start()
        if self.config.send_torque:
            self._ramp_gains()

    def _adopt_ranges(self, adopted: Mapping[int, MitRanges]) -> None:
        """Encode with the motors' own ranges where they differ; limits and rules follow."""
        if not adopted:
            return
        self.ranges = MappingProxyType({**self.ranges, **adopted})
        for m, ranges in adopted.items():
            self._bus.set_ranges(m, ranges)
        self._frames.set_ranges(self.ranges)
        self._rules.set_ranges(self.ranges, self._frames.tau_limit_nm)

    def _check_stop_requested(self) -> None:
        reason = self._stop_reason
        if reason is not None:
            raise StartupError(f"start-up aborted: {reason}")

    def _ramp_gains(self) -> None:
        """Ramp gains from damping to running; refuse while a joint is far from its command."""
        q = self.state().q_rad
        command = self._frames.command_q
        far = safety.joints_far_from_command(q, command, self.config.max_start_error_rad)
        if far:
            raise StartupError(self._far_message(q, command, far))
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
                self._target_q = self._frames.command_q.copy()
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
            raise NotConnected(_NOT_RUNNING)
        if self._mode is ControlMode.MONITOR:
            raise SafetyViolation("dry run: targets are not accepted (motors stay disabled)")
        if self._fault is not None:
            raise SafetyViolation(f"{_NO_TARGETS}: {self._fault.message}")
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
            self._require_mode(ControlMode.ACTIVE, "gravity compensation needs mode active",
                               "arm is damping after a fault")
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
            self._require_mode(ControlMode.GRAVITY_COMP, "set_gripper_target needs gravity compensation", _NO_TARGETS)
            self._target_gripper_rad = gripper_width_to_motor_rad(width)

    def _require_mode(self, needed: ControlMode, requirement: str, after_fault: str) -> None:
        """Raise unless running in mode ``needed`` without a fault (called with the lock held)."""
        if self._mode is ControlMode.STOPPED:
            raise NotConnected(_NOT_RUNNING)
        if self._fault is not None:
            raise SafetyViolation(f"{after_fault}: {self._fault.message}")
        if self._mode is not needed:
            raise SafetyViolation(f"{requirement}, the arm is {self._mode.value}")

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
            fault = self._rules.evaluate(now_s, snap, self._bus.stats())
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

    def _command_frames(self, now_s: float, snap: Mapping[int, TimedFeedback]) -> Frames:
        """The mode's frames for this cycle; the watchdog and the ramp's distance rule may latch damping first."""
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
        ff = self._frames.gravity_ff(q)
        if mode is ControlMode.DAMPING:
            return self._damping_frames(q, ff)
        if mode is ControlMode.GRAVITY_COMP:
            with self._lock:
                gripper_goal = self._target_gripper_rad
            frames = self._frames.gravity_comp(q, ff, gripper_rad, gripper_goal)
            self._target_follows_command()
            return frames
        if mode is ControlMode.RAMPING:
            command = self._frames.command_q
            far = safety.joints_far_from_command(q, command, self.config.max_start_error_rad)
            if far:
                motors = tuple(JOINT_MOTOR_IDS[i] for i in far)
                self._latch(Fault(FaultRule.COMMAND_ERROR, self._far_message(q, command, far), motors, now_s))
                return self._damping_frames(q, ff)
        return self._tracking_frames(now_s, mode, watchdog, ff, gripper_rad)

    def _damping_frames(self, q: np.ndarray, ff: np.ndarray) -> Frames:
        frames = self._frames.damping(q, ff)
        self._target_follows_command()
        return frames

    def _target_follows_command(self) -> None:
        """Without tracking, the target is the measured command: tracking later resumes from where the arm is."""
        with self._lock:
            self._target_q = self._frames.command_q.copy()

    def _tracking_frames(
        self, now_s: float, mode: ControlMode, watchdog: WatchdogStatus, ff: np.ndarray, gripper_rad: float
    ) -> Frames:
        with self._lock:
            targets = Targets(self._target_seq, self._target_q.copy(), tuple(self._target_times_s))
            speed = np.minimum(JOINT_VMAX_RAD_S, self._speed_limit_rad_s)
            holding = watchdog is WatchdogStatus.HOLD
            gripper_goal = self._frames.command_gripper_rad if holding else self._target_gripper_rad
            if mode is ControlMode.RAMPING:
                scale = safety.gain_ramp_scale(now_s, self._ramp_start_s, self.config.gain_ramp_s)
                if scale >= 1.0:
                    self._mode = ControlMode.ACTIVE
            else:
                scale = 1.0
        return self._frames.tracking(now_s, targets, watchdog, scale, speed, gripper_goal, ff, gripper_rad)

    def _send(self, frames: Frames, now_s: float) -> None:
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
        self._send_each(self._frames.open_loop_damping(), "send damping to")

    def _stop_thread(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None

    def _disable_all(self) -> None:
        self._send_each([(m, encode_special(SpecialCommand.DISABLE)) for m in ALL_MOTOR_IDS], "disable")

    def _send_each(self, frames: Frames, verb: str) -> None:
        """Send every frame; a failed one is logged (``could not <verb> motor ...``) and the rest still go out."""
        for motor_id, data in frames:
            try:
                self._bus.send(motor_id, data)
            except (BusError, NotConnected) as exc:
                LOG.error("could not %s motor %d (%s): %s", verb, motor_id, MOTOR_NAMES[motor_id], exc)


def _sleep_until(deadline_s: float) -> None:
    """Sleep until a monotonic deadline (s)."""
    remaining_s = deadline_s - time.monotonic()
    if remaining_s > 0:
        time.sleep(remaining_s)


__all__ = ["ArxR5", "load_gravity_model"]
