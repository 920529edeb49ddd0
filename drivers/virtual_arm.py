"""Virtual ARX-R5: MuJoCo physics behind seven emulated Damiao motors on a python-can bus.

The virtual arm is the driver's test bench. It joins a python-can bus (the
``virtual`` interface by default) as the seven motors (six joints + gripper)
and behaves as they do:

- answers clear-error / enable / disable / set-zero and refresh requests with
  a feedback frame, and every MIT command frame with a feedback frame in the
  real encoding (`drivers.damiao`), sampled from the physics state;
- applies each motor's MIT law ``tau = kp (p - q) + kd (v - dq) + t_ff``
  (torque-limited) at every physics step from the latest command. The law is
  realised with the model's own actuators (gain 1, affine bias ``-kp q - kd dq``),
  so MuJoCo's implicit integrator treats the damping implicitly and stiff
  gains stay stable;
- enforces the motors' communication timeout (an enabled motor that hears no
  command for ``comm_timeout_s`` reports LOST_COMMUNICATION and goes limp);
- runs the env's task scene, or the bare arm when no task is given, through
  `meco_envs.arm_scene.ArmScene` (its one interface to the env), with real
  gravity (the scene's gravity compensation is switched off: the driver's
  feed-forward must hold the arm);
- renders the env's cameras, so a policy can see through `run_arm --can sim`;
- lets tests inject faults: dropped or delayed feedback, dropped commands,
  motor error codes, torque readings, bus-off error frames and garbage frames;
- applies external wrenches to links (`VirtualArm.set_external_force`, MuJoCo's
  ``xfrc_applied``): an emulated hand for kinesthetic-teaching tests.

Gripper transmission: motor angle = width / stroke * 5.03 (`robots.arx_r5`),
so a motor torque ``tau`` pushes the width tendon with ``tau * dtheta/dwidth``
newtons (57 N per N m), limited by the motor's torque range; the reported torque
is the tendon force mapped back.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Mapping, NamedTuple

import can
import numpy as np

# meco_envs before mujoco: importing it picks offscreen rendering (MUJOCO_GL), which mujoco reads as it loads.
from meco_envs.arm_scene import ArmScene
import mujoco

from drivers.bus import CAN_ERR_BUSOFF
from drivers.damiao import (
    REGISTER_ARBITRATION_ID,
    TIMEOUT_UNIT_S,
    CtrlMode,
    MitCommand,
    MotorError,
    MotorFeedback,
    Register,
    RegisterOp,
    SpecialCommand,
    decode_mit,
    decode_register_request,
    encode_feedback,
    register_bytes,
    register_value,
    special_command_of,
)
from drivers.errors import CodecError, ConfigError, NotConnected
from drivers.motors import DAMIAO_FACTORY_RANGES, MitRanges, ranges_for_motors
from drivers.realtime import check_priority, promote_current_thread
from robots.arx_r5 import (
    ARM_ACTUATORS,
    ARM_JOINTS,
    GRIPPER_ACTUATOR,
    GRIPPER_JOINT_NAMES,
    GRIPPER_MOTOR_ID,
    GRIPPER_MOTOR_MODEL,
    GRIPPER_MOTOR_RAD_AT_FULL_STROKE,
    GRIPPER_STROKE_M,
    GRIPPER_TENDON,
    HOME_QPOS_RAD,
    JOINT_NAMES,
    MASTER_ID_OFFSET,
    NUM_ARM_JOINTS,
)
from robots.arx_r5.scene import require_id

LOG = logging.getLogger(__name__)

GRIPPER_RAD_PER_M: float = GRIPPER_MOTOR_RAD_AT_FULL_STROKE / GRIPPER_STROKE_M
"""d(motor angle)/d(width) of the gripper transmission (rad/m)."""
_ZERO_COMMAND = MitCommand(0.0, 0.0, 0.0, 0.0, 0.0)
_MAX_CATCH_UP_STEPS = 250
"""Physics steps run back to back to catch up with wall-clock time after a stall (0.5 s at 2 ms)."""
_HISTORY = 5000
"""Accepted MIT commands kept per motor for tests (10 s at 500 Hz)."""
_MAX_DRAIN_S = 0.005
"""Longest a due physics step waits while queued frames are still being answered (s)."""


ExternalWrench = Callable[[float, np.ndarray, np.ndarray], np.ndarray]
"""(sim time s, body COM position (3,) m, COM velocity (6,): angular rad/s then linear m/s, world frame)
-> wrench (6,): force (N) then torque (N m), world frame, applied at the body's centre of mass."""


def _default_motor_models() -> Mapping[int, str]:
    models = {spec.motor_id: spec.motor_model for spec in ARM_JOINTS.values()}
    models[GRIPPER_MOTOR_ID] = GRIPPER_MOTOR_MODEL
    return models


@dataclass(frozen=True)
class VirtualArmConfig:
    """Virtual arm settings.

    Attributes:
        interface: python-can interface to join ("virtual" for tests and ``--can sim``).
        channel: Bus channel; must match the driver's.
        task: Task scene to simulate ("stack", "sort"), or None for the bare arm.
        randomized: Build the randomized task scene.
        seed: Seed of the cube start poses and scene randomization.
        physics_dt_s: Physics step (s); None keeps the scene's own. The default 2 ms is the
            driver's control period and small enough for the stiff reflected gripper law
            (the env's task scenes use a coarser step, on which the motor-law gripper is unstable).
        comm_timeout_s: Power-on value of each motor's TIMEOUT register (s, rounded to 50 us); 0 disables
            it. A driver that writes the register changes it (`drivers.arm` does at start-up).
        gripper_rotor_inertia_kg_m2: Output-side inertia of the gripper motor (kg m^2), added to the
            fingers as armature through the transmission. A geared motor's rotor dominates what the
            fingers weigh. Without it, the motor's kd (0.2 N m s/rad, about 650 N s/m at the width)
            would act on a few grams, a time constant far below the physics step.
        initial_qpos_rad: Joint start pose (6,) rad; None = home.
        initial_gripper_width_m: Gripper start opening (m).
        temp_mos_c: Reported MOS temperature (deg C).
        temp_rotor_c: Reported rotor temperature (deg C).
        motor_models: Motor id -> model; its ranges encode the frames.
        model_ranges: Model -> MIT ranges (must match the driver's).
        range_overrides_by_id: Motor id -> ranges replacing the model's.
        ctrl_mode_by_id: Motor id -> power-on CTRL_MODE register (`drivers.damiao.CtrlMode`); MIT otherwise.
            A motor outside MIT mode ignores MIT frames (it neither applies nor answers them).
        ot_value_c: Power-on OT_Value register (deg C). An emulation value: the factory default of a real
            unit was not checked; the maker's table allows [80, 200).
        realtime_priority: SCHED_FIFO priority of the motor/physics thread (1..99), None for normal
            scheduling. Real motors answer from their own firmware; a benchmark that stands the
            virtual arm in for them gives it the driver's priority so that it answers as promptly.
    """

    interface: str = "virtual"
    channel: str = "meco-sim"
    task: str | None = None
    randomized: bool = False
    seed: int = 0
    physics_dt_s: float | None = 0.002
    comm_timeout_s: float = 0.2
    gripper_rotor_inertia_kg_m2: float = 4e-4
    initial_qpos_rad: tuple[float, ...] | None = None
    initial_gripper_width_m: float = GRIPPER_STROKE_M
    temp_mos_c: int = 35
    temp_rotor_c: int = 30
    motor_models: Mapping[int, str] = field(default_factory=_default_motor_models)
    model_ranges: Mapping[str, MitRanges] = field(default_factory=lambda: DAMIAO_FACTORY_RANGES)
    range_overrides_by_id: Mapping[int, MitRanges] | None = None
    ctrl_mode_by_id: Mapping[int, int] | None = None
    ot_value_c: float = 120.0
    realtime_priority: int | None = None

    def __post_init__(self) -> None:
        check_priority(self.realtime_priority, "VirtualArmConfig.realtime_priority")
        if self.physics_dt_s is not None and not 0 < self.physics_dt_s <= 0.01:
            raise ConfigError(f"physics_dt_s must be in (0, 0.01] s, got {self.physics_dt_s}")
        if self.gripper_rotor_inertia_kg_m2 < 0:
            raise ConfigError(f"gripper_rotor_inertia_kg_m2 must be >= 0, got {self.gripper_rotor_inertia_kg_m2}")
        if self.comm_timeout_s < 0:
            raise ConfigError(f"comm_timeout_s must be >= 0 s, got {self.comm_timeout_s}")
        if self.initial_qpos_rad is not None and len(self.initial_qpos_rad) != NUM_ARM_JOINTS:
            raise ConfigError(f"initial_qpos_rad needs {NUM_ARM_JOINTS} values, got {len(self.initial_qpos_rad)}")


class VirtualArmStats(NamedTuple):
    """Counters of the virtual arm."""

    frames_rx: int
    frames_tx: int
    mit_frames: int
    undecodable_frames: int
    physics_steps: int
    catch_up_skips: int
    """Physics steps dropped because the thread fell too far behind wall-clock time."""
    comm_timeouts: int


class _CommandHistory:
    """Ring buffer of (arrival time, MIT command) in one float array.

    Not a deque of tuples: 500 Hz x 7 motors of small tuples that live for
    seconds fill the GC's oldest generation, whose collections then stall the
    process for milliseconds (30 ms measured), longer than a control period.
    """

    def __init__(self, capacity: int) -> None:
        self._rows = np.zeros((capacity, 6))
        self._n = 0

    def append(self, stamp_s: float, command: MitCommand) -> None:
        self._rows[self._n % len(self._rows)] = (stamp_s, *command)
        self._n += 1

    def items(self) -> list[tuple[float, MitCommand]]:
        """Kept entries, oldest first."""
        capacity = len(self._rows)
        rows = np.roll(self._rows, -self._n, axis=0) if self._n > capacity else self._rows[: self._n]
        return [(float(r[0]), MitCommand(*map(float, r[1:]))) for r in rows]


@dataclass
class _Motor:
    """Emulated state of one Damiao motor."""

    motor_id: int
    ranges: MitRanges
    actuator: int
    enabled: bool = False
    error: MotorError = MotorError.DISABLED
    persistent_error: bool = False
    command: MitCommand = _ZERO_COMMAND
    last_command_s: float = 0.0
    zero_offset_rad: float = 0.0
    torque_override_nm: float | None = None
    position_override_rad: float | None = None
    temp_mos_c: int = 35
    temp_rotor_c: int = 30
    registers: dict[int, float | int] = field(default_factory=dict)
    """RAM register values (what reads answer, what the motor runs with)."""
    flash: dict[int, float | int] = field(default_factory=dict)
    """Saved register values (restored by `VirtualArm.power_cycle`)."""
    feedback_drop_p: float = 0.0
    command_drop_p: float = 0.0
    history: _CommandHistory = field(default_factory=lambda: _CommandHistory(_HISTORY))

    @property
    def outputs_torque(self) -> bool:
        return self.enabled and not self.error.is_fault

    @property
    def comm_timeout_s(self) -> float:
        return float(self.registers[Register.TIMEOUT]) * TIMEOUT_UNIT_S

    @property
    def in_mit_mode(self) -> bool:
        return self.registers[Register.CTRL_MODE] == CtrlMode.MIT

    def load_registers(self, values: Mapping[int, float | int]) -> None:
        """Take register values (power-on, or a power cycle): the MIT ranges follow PMAX/VMAX/TMAX."""
        self.registers = dict(values)
        self.ranges = MitRanges(
            float(values[Register.PMAX]), float(values[Register.VMAX]), float(values[Register.TMAX]),
            self.ranges.kp_max, self.ranges.kd_max,
        )


class SendFailingBus(can.BusABC):
    """A python-can virtual bus whose sends can be made to fail (driver-side bus faults).

    Args:
        channel: Virtual channel name.
    """

    def __init__(self, channel: str) -> None:
        super().__init__(channel=channel)
        self._inner = can.Bus(interface="virtual", channel=channel)
        self.fail_sends = threading.Event()
        self.channel_info = f"send-failing virtual bus {channel}"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.fail_sends.is_set():
            raise can.CanOperationError("injected send failure: transmit buffer full (ENOBUFS)")
        self._inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self._inner.recv(timeout), False

    def shutdown(self) -> None:
        self._inner.shutdown()
        super().shutdown()


class VirtualArm:
    """The emulated arm; run it in a background thread with ``with VirtualArm(cfg) as sim:``.

    Args:
        config: Settings (bus channel, scene, timeouts, start pose).
    """

    def __init__(self, config: VirtualArmConfig | None = None) -> None:
        self.config = config or VirtualArmConfig()
        self._scene = ArmScene(self.config.task, self.config.randomized, self.config.seed)
        self.model = self._scene.model
        self._adapt_model()
        self._metrics_every_steps = max(1, round(ArmScene.METRICS_PERIOD_S / self.model.opt.timestep))
        self.data = mujoco.MjData(self.model)
        self._render_data = mujoco.MjData(self.model)
        self._joint_qpos, self._joint_dof, self._finger_qpos, self._tendon = self._resolve_indices()
        cfg = self.config
        ranges = ranges_for_motors(cfg.motor_models, cfg.model_ranges, cfg.range_overrides_by_id)
        actuators = self._setup_motor_actuators(ranges)
        self._motors = {
            m: _Motor(m, ranges[m], actuators[m], temp_mos_c=cfg.temp_mos_c, temp_rotor_c=cfg.temp_rotor_c)
            for m in ranges
        }
        modes = dict(cfg.ctrl_mode_by_id or {})
        for m, motor in self._motors.items():
            motor.load_registers(_power_on_registers(m, ranges[m], modes.get(m, CtrlMode.MIT), cfg))
            motor.flash = dict(motor.registers)
        self._by_esc_id = {m: motor for m, motor in self._motors.items()}
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._bus: can.BusABC | None = None
        self._rng = np.random.default_rng(self.config.seed)
        self._delay_s = 0.0
        self._pending: list[tuple[float, int, bytes]] = []
        self._counts = dict(frames_rx=0, frames_tx=0, mit=0, undecodable=0, steps=0, skips=0, timeouts=0)
        self._external: dict[int, ExternalWrench] = {}
        self._place_start_state()

    # -- model set-up ----------------------------------------------------------------
    def _adapt_model(self) -> None:
        """The scene's model as the motors see it: their physics step, rotor inertia and real gravity."""
        cfg, model = self.config, self.model
        if cfg.physics_dt_s is not None:
            model.opt.timestep = cfg.physics_dt_s
        # Kinetic energy J (k dw/dt)^2 / 2 of the rotor, with each finger moving at dw/dt / 2,
        # equals an armature of 2 J k^2 on each finger dof.
        for name in GRIPPER_JOINT_NAMES:
            dof = model.jnt_dofadr[require_id(model, mujoco.mjtObj.mjOBJ_JOINT, name, ConfigError)]
            model.dof_armature[dof] += 2.0 * cfg.gripper_rotor_inertia_kg_m2 * GRIPPER_RAD_PER_M**2
        # Real gravity: the driver's feed-forward, not the simulator, must hold the arm.
        model.body_gravcomp[:] = 0.0

    def _resolve_indices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        def jid(name: str) -> int:
            return require_id(self.model, mujoco.mjtObj.mjOBJ_JOINT, name, ConfigError)

        joints = [jid(n) for n in JOINT_NAMES]
        fingers = [jid(n) for n in GRIPPER_JOINT_NAMES]
        return (
            np.array([self.model.jnt_qposadr[j] for j in joints]),
            np.array([self.model.jnt_dofadr[j] for j in joints]),
            np.array([self.model.jnt_qposadr[j] for j in fingers]),
            require_id(self.model, mujoco.mjtObj.mjOBJ_TENDON, GRIPPER_TENDON, ConfigError),
        )

    def _setup_motor_actuators(self, ranges: Mapping[int, MitRanges]) -> dict[int, int]:
        """Turn the MJCF position actuators into MIT-law motors (force = ctrl - kp q - kd dq)."""
        m = self.model
        actuators = {}
        names = {spec.motor_id: actuator for spec, actuator in zip(ARM_JOINTS.values(), ARM_ACTUATORS)}
        names[GRIPPER_MOTOR_ID] = GRIPPER_ACTUATOR
        for motor_id, name in names.items():
            a = require_id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, name, ConfigError)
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

    def _place_start_state(self) -> None:
        cfg = self.config
        mujoco.mj_resetData(self.model, self.data)
        q0 = HOME_QPOS_RAD if cfg.initial_qpos_rad is None else np.asarray(cfg.initial_qpos_rad, dtype=float)
        self.data.qpos[self._joint_qpos] = q0
        self.data.qpos[self._finger_qpos] = 0.5 * float(np.clip(cfg.initial_gripper_width_m, 0, GRIPPER_STROKE_M))
        self._scene.place_cubes(self.data, self._rng)
        mujoco.mj_forward(self.model, self.data)

    # -- life cycle ------------------------------------------------------------------
    def start(self) -> None:
        """Join the bus and start the motor/physics thread.

        Raises:
            NotConnected: python-can cannot open the interface.
        """
        if self._thread is not None:
            return
        try:
            self._bus = can.Bus(interface=self.config.interface, channel=self.config.channel)
        except (can.CanError, OSError, ValueError) as exc:
            raise NotConnected(f"virtual arm cannot join {self.config.interface}:{self.config.channel}: {exc}") from exc
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="virtual-arm", daemon=True)
        self._thread.start()

    @property
    def motor_thread(self) -> threading.Thread | None:
        """The motor/physics thread while it runs (for its scheduling policy)."""
        return self._thread

    def stop(self) -> None:
        """Stop the thread, answer the frames already queued (a driver's last disable), leave the bus (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._bus is not None:
            self._drain()
            self._bus.shutdown()
            self._bus = None
        self._scene.close()

    def __enter__(self) -> VirtualArm:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    # -- main loop -------------------------------------------------------------------
    def _run(self) -> None:
        promote_current_thread(self.config.realtime_priority, "virtual arm")
        dt = self.model.opt.timestep
        t0 = time.monotonic()
        steps_done = 0
        while not self._stop.is_set():
            due_s = t0 + (steps_done + 1) * dt
            self._serve_until(due_s)
            behind = int((time.monotonic() - t0) / dt) - steps_done
            if behind > _MAX_CATCH_UP_STEPS:
                # Hopelessly behind (process stalled for > 0.5 s): skip ahead instead of a long burst.
                with self._lock:
                    self._counts["skips"] += behind - 1
                steps_done += behind - 1
            with self._lock:
                self._physics_step()
            steps_done += 1

    def _serve_until(self, due_s: float) -> None:
        """Answer frames and release delayed replies until ``due_s`` (monotonic)."""
        bus = self._bus
        while bus is not None and not self._stop.is_set():
            now_s = time.monotonic()
            self._release_pending(now_s)
            wake_s = min([due_s] + [p[0] for p in self._pending])
            timeout_s = max(wake_s - now_s, 0.0)
            try:
                # After the step is due, still drain what already arrived (timeout 0) so a pause of
                # this thread does not make the motors time out on commands that are sitting queued.
                message = bus.recv(timeout=timeout_s)
            except can.CanError as exc:
                LOG.error("virtual arm lost its bus: %s", exc)
                self._stop.set()
                return
            if message is None:
                if time.monotonic() >= due_s:
                    return
                continue
            with self._lock:
                self._handle(message, time.monotonic())
            if time.monotonic() >= due_s + _MAX_DRAIN_S:
                return

    def _drain(self) -> None:
        """Handle every frame still queued on the bus, without stepping the physics."""
        while True:
            try:
                message = self._bus.recv(timeout=0.0)
            except can.CanError:
                return
            if message is None:
                return
            with self._lock:
                self._handle(message, time.monotonic())

    def _physics_step(self) -> None:
        now_s = time.monotonic()
        for motor in self._motors.values():
            timeout_s = motor.comm_timeout_s
            if motor.enabled and timeout_s > 0 and now_s - motor.last_command_s > timeout_s:
                motor.enabled = False
                motor.error = MotorError.LOST_COMMUNICATION
                self._counts["timeouts"] += 1
                LOG.warning("virtual motor %d: communication timeout, output off", motor.motor_id)
            self._apply_motor_law(motor)
        self._apply_external_wrenches()
        mujoco.mj_step(self.model, self.data)
        self._counts["steps"] += 1
        if self._counts["steps"] % self._metrics_every_steps == 0:
            self._scene.update_metrics(self.data)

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

    def _apply_motor_law(self, motor: _Motor) -> None:
        """Write actuator bias/ctrl so the actuator force is the motor's MIT law (zero when limp)."""
        a = motor.actuator
        bias = self.model.actuator_biasprm[a]
        if not motor.outputs_torque:
            bias[:3] = 0.0
            self.data.ctrl[a] = 0.0
            return
        c = motor.command
        if motor.motor_id == GRIPPER_MOTOR_ID:
            k = GRIPPER_RAD_PER_M
            bias[:3] = (0.0, -k * k * c.kp, -k * k * c.kd)
            self.data.ctrl[a] = k * (
                c.kp * (c.position_rad + motor.zero_offset_rad) + c.kd * c.velocity_rad_s + c.torque_nm
            )
        else:
            bias[:3] = (0.0, -c.kp, -c.kd)
            self.data.ctrl[a] = c.kp * (c.position_rad + motor.zero_offset_rad) + c.kd * c.velocity_rad_s + c.torque_nm

    # -- frame handling --------------------------------------------------------------
    def _handle(self, message: can.Message, now_s: float) -> None:
        self._counts["frames_rx"] += 1
        if message.is_error_frame or message.is_remote_frame or message.is_extended_id:
            return
        data = bytes(message.data)
        if message.arbitration_id == REGISTER_ARBITRATION_ID:
            self._handle_register(data)
            return
        motor = self._by_esc_id.get(message.arbitration_id)
        if motor is None:
            return
        if motor.command_drop_p and self._rng.random() < motor.command_drop_p:
            return
        special = special_command_of(data)
        if special is not None:
            self._apply_special(motor, special, now_s)
        elif not motor.in_mit_mode:
            return  # a motor in another control mode ignores MIT frames
        else:
            try:
                command = decode_mit(data, motor.ranges)
            except CodecError:
                self._counts["undecodable"] += 1
                return
            self._counts["mit"] += 1
            if motor.enabled:
                motor.command = command
                motor.last_command_s = now_s
                motor.history.append(now_s, command)
        self._reply(motor)

    def _handle_register(self, data: bytes) -> None:
        try:
            request = decode_register_request(data)
        except CodecError:
            self._counts["undecodable"] += 1
            return
        motor = self._by_esc_id.get(request.motor_id)
        if motor is None:
            return
        if request.op is RegisterOp.REFRESH:
            self._reply(motor)
        elif request.op is RegisterOp.READ and request.rid in motor.registers:
            raw = register_bytes(request.rid, motor.registers[request.rid])
            self._send(int(motor.registers[Register.MST_ID]), data[:4] + raw)
        elif request.op is RegisterOp.WRITE and self._write_register(motor, request.rid, data[4:8]):
            self._send(int(motor.registers[Register.MST_ID]), data)  # the echo, on the (new) feedback id
        elif request.op is RegisterOp.SAVE and not motor.enabled:
            motor.flash = dict(motor.registers)  # the firmware stores only while the motor is disabled
        # Anything else (an unknown rid, a save while enabled, an invalid value) is ignored without an answer.

    def _write_register(self, motor: _Motor, rid: int, raw: bytes) -> bool:
        """Apply a register write; False (not applied, no echo) for an unknown rid or an invalid value."""
        if rid not in motor.registers:
            return False
        value = register_value(rid, raw)
        valid = {
            Register.CTRL_MODE: value in tuple(CtrlMode),
            Register.MST_ID: 0 < value <= 0x7FF,
            Register.ESC_ID: 0 < value <= 0xF,  # the feedback frame carries the id in one nibble
            Register.PMAX: 0 < value < float("inf"),
            Register.VMAX: 0 < value < float("inf"),
            Register.TMAX: 0 < value < float("inf"),
            Register.OT_VALUE: 80.0 <= value < 200.0,
        }.get(rid, True)
        if not valid:
            return False
        values = dict(motor.registers)
        values[rid] = value
        motor.load_registers(values)
        self._by_esc_id = {int(m.registers[Register.ESC_ID]): m for m in self._motors.values()}
        return True

    def _apply_special(self, motor: _Motor, special: SpecialCommand, now_s: float) -> None:
        if special is SpecialCommand.ENABLE and not motor.error.is_fault:
            motor.enabled, motor.error = True, MotorError.ENABLED
            motor.command, motor.last_command_s = _ZERO_COMMAND, now_s
        elif special is SpecialCommand.DISABLE:
            motor.enabled = False
            if not motor.error.is_fault:
                motor.error = MotorError.DISABLED
        elif special is SpecialCommand.CLEAR_ERROR and not motor.persistent_error:
            motor.error = MotorError.ENABLED if motor.enabled else MotorError.DISABLED
        elif special is SpecialCommand.SET_ZERO:
            motor.zero_offset_rad = self._motor_angle(motor.motor_id)

    def _motor_angle(self, motor_id: int) -> float:
        if motor_id == GRIPPER_MOTOR_ID:
            return GRIPPER_RAD_PER_M * float(self.data.ten_length[self._tendon])
        return float(self.data.qpos[self._joint_qpos[_joint_index(motor_id)]])

    def _motor_feedback(self, motor: _Motor) -> MotorFeedback:
        if motor.motor_id == GRIPPER_MOTOR_ID:
            velocity = GRIPPER_RAD_PER_M * float(self.data.ten_velocity[self._tendon])
            torque = float(self.data.actuator_force[motor.actuator]) / GRIPPER_RAD_PER_M
        else:
            velocity = float(self.data.qvel[self._joint_dof[_joint_index(motor.motor_id)]])
            torque = float(self.data.actuator_force[motor.actuator])
        if motor.torque_override_nm is not None:
            torque = motor.torque_override_nm
        position = self._motor_angle(motor.motor_id) - motor.zero_offset_rad
        if motor.position_override_rad is not None:
            position = motor.position_override_rad
        r = motor.ranges
        return MotorFeedback(
            motor_id=motor.motor_id,
            error_code=motor.error,
            position_rad=_clamp(position, r.p_max_rad),
            velocity_rad_s=_clamp(velocity, r.v_max_rad_s),
            torque_nm=_clamp(torque, r.t_max_nm),
            temp_mos_c=motor.temp_mos_c,
            temp_rotor_c=motor.temp_rotor_c,
        )

    def _reply(self, motor: _Motor) -> None:
        if motor.feedback_drop_p and self._rng.random() < motor.feedback_drop_p:
            return
        esc_id, mst_id = int(motor.registers[Register.ESC_ID]), int(motor.registers[Register.MST_ID])
        feedback = self._motor_feedback(motor)._replace(motor_id=esc_id)
        arbitration_id, data = encode_feedback(feedback, motor.ranges, mst_id - esc_id)
        if self._delay_s > 0:
            self._pending.append((time.monotonic() + self._delay_s, arbitration_id, data))
        else:
            self._send(arbitration_id, data)

    def _release_pending(self, now_s: float) -> None:
        with self._lock:
            due = [p for p in self._pending if p[0] <= now_s]
            if not due:
                return
            self._pending = [p for p in self._pending if p[0] > now_s]
            for _, arbitration_id, data in due:
                self._send(arbitration_id, data)

    def _send(self, arbitration_id: int, data: bytes, is_error_frame: bool = False) -> None:
        bus = self._bus
        if bus is None:
            return
        message = can.Message(
            arbitration_id=arbitration_id, data=data, is_extended_id=False, is_error_frame=is_error_frame
        )
        try:
            bus.send(message)
        except can.CanError as exc:
            LOG.warning("virtual arm could not send a frame: %s", exc)
            return
        self._counts["frames_tx"] += 1

    # -- state access ----------------------------------------------------------------
    def joint_positions(self) -> np.ndarray:
        """True joint positions (6,) rad from the physics."""
        with self._lock:
            return self.data.qpos[self._joint_qpos].copy()

    def gripper_width(self) -> float:
        """True gripper opening (m) from the physics."""
        with self._lock:
            return float(self.data.ten_length[self._tendon])

    def motor_errors(self) -> dict[int, MotorError]:
        """Error code each emulated motor reports."""
        with self._lock:
            return {m: motor.error for m, motor in self._motors.items()}

    def motor_enabled(self) -> dict[int, bool]:
        """Whether each emulated motor is enabled."""
        with self._lock:
            return {m: motor.enabled for m, motor in self._motors.items()}

    def last_commands(self) -> dict[int, MitCommand]:
        """Latest MIT command each motor accepted."""
        with self._lock:
            return {m: motor.command for m, motor in self._motors.items()}

    def command_history(self, motor_id: int) -> list[tuple[float, MitCommand]]:
        """Last accepted MIT commands of a motor with their monotonic arrival times (oldest first)."""
        with self._lock:
            return self._select([motor_id])[0].history.items()

    def stats(self) -> VirtualArmStats:
        """Counters since construction."""
        with self._lock:
            c = self._counts
            return VirtualArmStats(
                c["frames_rx"], c["frames_tx"], c["mit"], c["undecodable"], c["steps"], c["skips"], c["timeouts"]
            )

    def task_metrics(self):
        """`meco_envs.tasks.TaskMetrics` of the task scene so far (None for the bare arm)."""
        with self._lock:
            return self._scene.metrics()

    def set_joint_positions(self, q_rad: Iterable[float], gripper_width_m: float | None = None) -> None:
        """Teleport the arm (tests), zeroing its velocity."""
        with self._lock:
            self.data.qpos[self._joint_qpos] = np.asarray(list(q_rad), dtype=float)
            if gripper_width_m is not None:
                self.data.qpos[self._finger_qpos] = 0.5 * gripper_width_m
            self.data.qvel[:] = 0.0
            mujoco.mj_forward(self.model, self.data)

    def set_external_force(self, body: str, wrench_fn: ExternalWrench | None) -> None:
        """Apply ``wrench_fn``'s wrench to ``body`` before every physics step (``xfrc_applied``); None removes it.

        Raises:
            ConfigError: The model has no body named ``body``.
        """
        body_id = require_id(self.model, mujoco.mjtObj.mjOBJ_BODY, body, ConfigError)
        with self._lock:
            if wrench_fn is None:
                self._external.pop(body_id, None)
                self.data.xfrc_applied[body_id] = 0.0
            else:
                self._external[body_id] = wrench_fn

    def body_com_position(self, body: str) -> np.ndarray:
        """Centre of mass (3,) m of ``body`` in the world frame, from the physics."""
        body_id = require_id(self.model, mujoco.mjtObj.mjOBJ_BODY, body, ConfigError)
        with self._lock:
            return self.data.xipos[body_id].copy()

    def external_wrench(self, body: str) -> np.ndarray:
        """The wrench (6,) currently applied to ``body`` (force N, torque N m, world frame)."""
        body_id = require_id(self.model, mujoco.mjtObj.mjOBJ_BODY, body, ConfigError)
        with self._lock:
            return self.data.xfrc_applied[body_id].copy()

    # -- cameras ---------------------------------------------------------------------
    def camera_names(self) -> list[str]:
        """Cameras of the scene."""
        return self._scene.camera_names()

    def _snapshot_for_render(self) -> mujoco.MjData:
        with self._lock:
            self._render_data.qpos[:] = self.data.qpos
            self._render_data.qvel[:] = 0.0
            self._render_data.time = self.data.time
        mujoco.mj_forward(self.model, self._render_data)
        return self._render_data

    def render(self, camera: str, height: int, width: int) -> np.ndarray:
        """RGB image uint8 (H, W, 3) from a scene camera (call from one thread only)."""
        return self._scene.render(self._snapshot_for_render(), camera, height, width)

    def render_depth(self, camera: str, height: int, width: int) -> np.ndarray:
        """Depth float32 (H, W) in metres from a scene camera."""
        return self._scene.render_depth(self._snapshot_for_render(), camera, height, width)

    def camera_params(self, camera: str, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
        """Intrinsics (3, 3) and camera-to-world extrinsics (4, 4), OpenCV axes."""
        return self._scene.camera_params(self._snapshot_for_render(), camera, height, width)

    def environment_state(self) -> np.ndarray:
        """Privileged cube state float32 (24,) as the env reports it (task scenes only)."""
        if self.config.task is None:
            raise ConfigError("environment_state needs a task scene (VirtualArmConfig.task)")
        with self._lock:
            return self._scene.environment_state(self.data)

    # -- fault injection -------------------------------------------------------------
    def _select(self, motor_ids: Iterable[int] | None) -> list[_Motor]:
        ids = list(self._motors) if motor_ids is None else list(motor_ids)
        unknown = [m for m in ids if m not in self._motors]
        if unknown:
            raise ConfigError(f"unknown motor ids {unknown}; motors are {sorted(self._motors)}")
        return [self._motors[m] for m in ids]

    def drop_feedback(self, motor_ids: Iterable[int] | None = None, probability: float = 1.0) -> None:
        """Drop each feedback reply of the given motors (all if None) with ``probability``."""
        with self._lock:
            for motor in self._select(motor_ids):
                motor.feedback_drop_p = float(probability)

    def drop_commands(self, motor_ids: Iterable[int] | None = None, probability: float = 1.0) -> None:
        """Lose each incoming frame to the given motors with ``probability`` (they do not see it)."""
        with self._lock:
            for motor in self._select(motor_ids):
                motor.command_drop_p = float(probability)

    def delay_feedback(self, delay_s: float) -> None:
        """Hold every feedback reply back by ``delay_s`` seconds (0 restores)."""
        with self._lock:
            self._delay_s = float(delay_s)

    def inject_error(self, motor_id: int, code: MotorError, persistent: bool = True) -> None:
        """Make a motor report ``code``; a fault code also switches its output off."""
        with self._lock:
            motor = self._select([motor_id])[0]
            motor.error = code
            motor.persistent_error = persistent and code.is_fault
            if code.is_fault:
                motor.enabled = False

    def override_torque_reading(self, motor_id: int, torque_nm: float | None) -> None:
        """Report ``torque_nm`` instead of the physics torque (None restores)."""
        with self._lock:
            self._select([motor_id])[0].torque_override_nm = torque_nm

    def override_position_reading(self, motor_ids: Iterable[int] | None, position_rad: float | None) -> None:
        """Report ``position_rad`` for the given motors (all if None) instead of the physics (None restores)."""
        with self._lock:
            for motor in self._select(motor_ids):
                motor.position_override_rad = position_rad

    def registers(self, motor_id: int) -> dict[int, float | int]:
        """RAM register values of a motor (rid -> value)."""
        with self._lock:
            return dict(self._select([motor_id])[0].registers)

    def power_cycle(self) -> None:
        """Power the motors off and on: disabled, errors cleared, registers back to their saved values."""
        with self._lock:
            for motor in self._motors.values():
                motor.enabled, motor.error, motor.persistent_error = False, MotorError.DISABLED, False
                motor.load_registers(motor.flash)
            self._by_esc_id = {int(m.registers[Register.ESC_ID]): m for m in self._motors.values()}

    def set_temperature(self, motor_ids: Iterable[int] | None, mos_c: int, rotor_c: int) -> None:
        """Report these MOS and rotor temperatures (deg C, 0..255) for the given motors (all if None)."""
        with self._lock:
            for motor in self._select(motor_ids):
                motor.temp_mos_c, motor.temp_rotor_c = int(mos_c), int(rotor_c)

    def inject_bus_off(self) -> None:
        """Put a bus-off error frame (SocketCAN error class) on the bus."""
        with self._lock:
            self._send(CAN_ERR_BUSOFF, bytes(8), is_error_frame=True)

    def send_garbage(self, n_frames: int, seed: int = 0) -> None:
        """Put ``n_frames`` random frames on the bus, mostly on the feedback ids."""
        rng = np.random.default_rng(seed)
        feedback_ids = [m + MASTER_ID_OFFSET for m in self._motors]
        with self._lock:
            for _ in range(n_frames):
                arbitration_id = int(rng.choice(feedback_ids)) if rng.random() < 0.8 else int(rng.integers(0, 0x7FF))
                length = 8 if rng.random() < 0.7 else int(rng.integers(0, 9))
                self._send(arbitration_id, rng.integers(0, 256, size=length, dtype=np.uint8).tobytes())


def _power_on_registers(motor_id: int, ranges: MitRanges, ctrl_mode: int, cfg: VirtualArmConfig) -> dict:
    """A motor's register values at power-on (floats rounded to float32, as the motor stores them)."""
    values = {
        Register.OT_VALUE: cfg.ot_value_c,
        Register.MST_ID: motor_id + MASTER_ID_OFFSET,
        Register.ESC_ID: motor_id,
        Register.TIMEOUT: round(cfg.comm_timeout_s / TIMEOUT_UNIT_S),
        Register.CTRL_MODE: int(ctrl_mode),
        Register.PMAX: ranges.p_max_rad,
        Register.VMAX: ranges.v_max_rad_s,
        Register.TMAX: ranges.t_max_nm,
    }
    return {int(rid): register_value(rid, register_bytes(rid, v)) for rid, v in values.items()}


def _clamp(x: float, limit: float) -> float:
    """``x`` limited to [-limit, limit]; a scalar min/max, as np.clip costs several us per frame."""
    return min(max(x, -limit), limit)


def _joint_index(motor_id: int) -> int:
    for i, spec in enumerate(ARM_JOINTS.values()):
        if spec.motor_id == motor_id:
            return i
    raise ConfigError(f"motor id {motor_id} drives no arm joint")


__all__ = [
    "ExternalWrench",
    "GRIPPER_RAD_PER_M",
    "SendFailingBus",
    "VirtualArm",
    "VirtualArmConfig",
    "VirtualArmStats",
]
