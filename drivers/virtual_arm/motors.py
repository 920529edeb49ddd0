"""The emulated Damiao motors' protocol: registers, special commands, MIT frames, feedback replies.

`MotorProtocol` holds the seven `EmulatedMotor` states and answers each frame as the firmware does:
clear-error / enable / disable / set-zero and refresh with a feedback frame, an MIT frame (taken only
while enabled, ignored outside MIT mode) with a feedback frame in the real encoding, register reads
with the value and writes with their echo (PMAX/VMAX/TMAX rescale the frames, MST_ID/ESC_ID move the
ids, TIMEOUT sets the communication timeout), and a save while disabled by copying RAM to "flash". It
switches off an enabled motor that hears nothing for its timeout (LOST_COMMUNICATION). Readings
come from `drivers.virtual_arm.physics.ArmPhysics`; frames leave through the ``send`` it is given.
It takes no lock; `VirtualArm` holds one around every call.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Mapping

import can
import numpy as np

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
from drivers.errors import CodecError, ConfigError
from drivers.motors import MitRanges
from drivers.virtual_arm.config import VirtualArmConfig
from drivers.virtual_arm.physics import ArmPhysics
from robots.arx_r5 import MASTER_ID_OFFSET

LOG = logging.getLogger(__name__)

Send = Callable[[int, bytes], None]
"""(arbitration id, payload) -> put one frame on the bus."""

_ZERO_COMMAND = MitCommand(0.0, 0.0, 0.0, 0.0, 0.0)
_HISTORY = 5000
"""Accepted MIT commands kept per motor for tests (10 s at 500 Hz)."""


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
class EmulatedMotor:
    """Emulated state of one Damiao motor."""

    motor_id: int
    ranges: MitRanges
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


class MotorProtocol:
    """The seven motors behind one bus.

    Args:
        ranges: Motor id -> power-on MIT ranges.
        config: Power-on registers, temperatures, control modes.
        physics: Where readings come from.
        rng: Draws for the injected drop probabilities.
        send: Puts a frame on the bus.
    """

    def __init__(
        self, ranges: Mapping[int, MitRanges], config: VirtualArmConfig, physics: ArmPhysics,
        rng: np.random.Generator, send: Send,
    ) -> None:
        self._physics, self._rng, self._send = physics, rng, send
        self.motors = {
            m: EmulatedMotor(m, ranges[m], temp_mos_c=config.temp_mos_c, temp_rotor_c=config.temp_rotor_c)
            for m in ranges
        }
        modes = dict(config.ctrl_mode_by_id or {})
        for m, motor in self.motors.items():
            motor.load_registers(_power_on_registers(m, ranges[m], modes.get(m, CtrlMode.MIT), config))
            motor.flash = dict(motor.registers)
        self.reindex()
        self.delay_s = 0.0
        """Injected delay of every feedback reply (s)."""
        self.pending: list[tuple[float, int, bytes]] = []
        """Delayed replies: (due time s, arbitration id, payload)."""
        self.counts = dict(frames_rx=0, mit=0, undecodable=0, timeouts=0)

    def reindex(self) -> None:
        """Address the motors by their ESC_ID registers (after a write or a power cycle)."""
        self._by_esc_id = {int(m.registers[Register.ESC_ID]): m for m in self.motors.values()}

    def select(self, motor_ids: Iterable[int] | None) -> list[EmulatedMotor]:
        """The motors with these ids (all if None).

        Raises:
            ConfigError: An id is not one of the motors.
        """
        ids = list(self.motors) if motor_ids is None else list(motor_ids)
        unknown = [m for m in ids if m not in self.motors]
        if unknown:
            raise ConfigError(f"unknown motor ids {unknown}; motors are {sorted(self.motors)}")
        return [self.motors[m] for m in ids]

    def expire(self, now_s: float) -> None:
        """Switch off every enabled motor that heard no command for its TIMEOUT."""
        for motor in self.motors.values():
            timeout_s = motor.comm_timeout_s
            if motor.enabled and timeout_s > 0 and now_s - motor.last_command_s > timeout_s:
                motor.enabled = False
                motor.error = MotorError.LOST_COMMUNICATION
                self.counts["timeouts"] += 1
                LOG.warning("virtual motor %d: communication timeout, output off", motor.motor_id)

    # -- frames in -------------------------------------------------------------------
    def handle(self, message: can.Message, now_s: float) -> None:
        """Answer one frame from the bus."""
        self.counts["frames_rx"] += 1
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
                self.counts["undecodable"] += 1
                return
            self.counts["mit"] += 1
            if motor.enabled:
                motor.command = command
                motor.last_command_s = now_s
                motor.history.append(now_s, command)
        self._reply(motor)

    def _handle_register(self, data: bytes) -> None:
        try:
            request = decode_register_request(data)
        except CodecError:
            self.counts["undecodable"] += 1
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

    def _write_register(self, motor: EmulatedMotor, rid: int, raw: bytes) -> bool:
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
        self.reindex()
        return True

    def _apply_special(self, motor: EmulatedMotor, special: SpecialCommand, now_s: float) -> None:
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
            motor.zero_offset_rad = self._physics.motor_angle(motor.motor_id)

    # -- frames out ------------------------------------------------------------------
    def _feedback(self, motor: EmulatedMotor) -> MotorFeedback:
        reading = self._physics.motor_reading(motor.motor_id)
        torque = reading.torque_nm if motor.torque_override_nm is None else motor.torque_override_nm
        position = reading.angle_rad - motor.zero_offset_rad
        if motor.position_override_rad is not None:
            position = motor.position_override_rad
        r = motor.ranges
        return MotorFeedback(
            motor_id=motor.motor_id,
            error_code=motor.error,
            position_rad=_clamp(position, r.p_max_rad),
            velocity_rad_s=_clamp(reading.velocity_rad_s, r.v_max_rad_s),
            torque_nm=_clamp(torque, r.t_max_nm),
            temp_mos_c=motor.temp_mos_c,
            temp_rotor_c=motor.temp_rotor_c,
        )

    def _reply(self, motor: EmulatedMotor) -> None:
        if motor.feedback_drop_p and self._rng.random() < motor.feedback_drop_p:
            return
        esc_id, mst_id = int(motor.registers[Register.ESC_ID]), int(motor.registers[Register.MST_ID])
        feedback = self._feedback(motor)._replace(motor_id=esc_id)
        arbitration_id, data = encode_feedback(feedback, motor.ranges, mst_id - esc_id)
        if self.delay_s > 0:
            self.pending.append((time.monotonic() + self.delay_s, arbitration_id, data))
        else:
            self._send(arbitration_id, data)

    def release_pending(self, now_s: float) -> None:
        """Send the delayed replies that are due."""
        due = [p for p in self.pending if p[0] <= now_s]
        if not due:
            return
        self.pending = [p for p in self.pending if p[0] > now_s]
        for _, arbitration_id, data in due:
            self._send(arbitration_id, data)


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


__all__ = ["EmulatedMotor", "MotorProtocol"]
