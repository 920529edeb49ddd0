"""Damiao motor protocol in MIT mode: pure encode / decode, no I/O.

Frame layouts (classical CAN, 11-bit ids, DLC 8):

Command, arbitration id = motor id::

    byte  0        1       2         3                  4        5         6                  7
          p[15:8]  p[7:0]  v[11:4]   v[3:0]<<4|kp[11:8]  kp[7:0]  kd[11:4]  kd[3:0]<<4|t[11:8]  t[7:0]

Feedback, arbitration id = motor id + master id offset::

    byte  0                1        2       3        4                 5       6          7
          err<<4|id[3:0]   p[15:8]  p[7:0]  v[11:4]  v[3:0]<<4|t[11:8]  t[7:0]  T_mos (C)  T_rotor (C)

Special commands: ``FF FF FF FF FF FF FF xx`` on the motor id (xx = FC enable,
FD disable, FE set zero, FB clear error). Register requests go to id 0x7FF as
``[id_lo, id_hi, op, rid, value (4 bytes LE)]``: op 0x33 read, 0x55 write,
0xAA save (rid byte 0x01), 0xCC refresh (one feedback frame, no enable needed).
A read is answered, and a write echoed, on the motor's feedback id as
``[id_lo, id_hi, op, rid, value]``; the value is float32 or uint32 by register
(`REGISTER_IS_UINT32`). A reply shares the feedback id with the feedback
frames; it is told apart by bytes 0-2 (`register_reply_of`). A feedback frame
of a disabled motor reading p = -PMAX + 51 counts would look the same; the
joints never get there (-12.48 rad).

Fixed point: ``u = int((x - lo) * (2**bits - 1) / (hi - lo))`` (truncation),
``x = u * (hi - lo) / (2**bits - 1) + lo``. Field ranges come from
`drivers.motors.MitRanges`, one per motor.
"""

from __future__ import annotations

import math
import struct
from enum import IntEnum
from typing import Mapping, NamedTuple

from drivers.errors import CodecError
from drivers.motors import MitRanges
from robots.arx_r5 import MASTER_ID_OFFSET

FRAME_LENGTH: int = 8
POSITION_BITS: int = 16
VELOCITY_BITS: int = 12
GAIN_BITS: int = 12
TORQUE_BITS: int = 12
REGISTER_ARBITRATION_ID: int = 0x7FF
MAX_STANDARD_ID: int = 0x7FF
_SPECIAL_PREFIX: bytes = b"\xff" * 7


class SpecialCommand(IntEnum):
    """Last byte of a special command frame."""

    CLEAR_ERROR = 0xFB
    ENABLE = 0xFC
    DISABLE = 0xFD
    SET_ZERO = 0xFE


class RegisterOp(IntEnum):
    """Operation byte of a register request on id 0x7FF."""

    READ = 0x33
    WRITE = 0x55
    SAVE = 0xAA
    REFRESH = 0xCC


class Register(IntEnum):
    """Register ids (rid) the driver and the virtual motors use, from the maker's register table."""

    OT_VALUE = 2
    """Over-temperature protection line (float32, deg C, [80, 200))."""
    MST_ID = 7
    """Feedback (master) id (uint32)."""
    ESC_ID = 8
    """Receive (motor) id (uint32)."""
    TIMEOUT = 9
    """Communication timeout (uint32, units of `TIMEOUT_UNIT_S`; 0 = off)."""
    CTRL_MODE = 10
    """Control mode (uint32, `CtrlMode`)."""
    PMAX = 21
    """Position range of the MIT frames (float32, rad)."""
    VMAX = 22
    """Velocity range of the MIT frames (float32, rad/s)."""
    TMAX = 23
    """Torque range of the MIT frames (float32, N m)."""


class CtrlMode(IntEnum):
    """Values of register CTRL_MODE."""

    MIT = 1
    POS_VEL = 2
    VEL = 3
    FORCE_POS = 4


TIMEOUT_UNIT_S: float = 50e-6
"""One count of register TIMEOUT (s)."""
REGISTER_IS_UINT32: frozenset[int] = frozenset({7, 8, 9, 10, 13, 14, 15, 16, 35, 36})
"""Registers holding a uint32 (ids, timeout, mode, versions, baud code); every other register is a float32."""
SAVE_RID: int = 0x01
"""The rid byte of a save request."""


class MotorError(IntEnum):
    """Error / state nibble of a feedback frame, as the motor maker documents it."""

    DISABLED = 0x0
    ENABLED = 0x1
    OVER_VOLTAGE = 0x8
    UNDER_VOLTAGE = 0x9
    OVER_CURRENT = 0xA
    MOS_OVER_TEMPERATURE = 0xB
    ROTOR_OVER_TEMPERATURE = 0xC
    LOST_COMMUNICATION = 0xD
    OVERLOAD = 0xE

    @property
    def is_fault(self) -> bool:
        """True for every code except the two plain states (disabled, enabled)."""
        return self not in (MotorError.DISABLED, MotorError.ENABLED)


class MitCommand(NamedTuple):
    """Decoded MIT command (what a motor sees)."""

    position_rad: float
    velocity_rad_s: float
    kp: float
    kd: float
    torque_nm: float


class MotorFeedback(NamedTuple):
    """Decoded feedback frame of one motor."""

    motor_id: int
    error_code: MotorError
    position_rad: float
    velocity_rad_s: float
    torque_nm: float
    temp_mos_c: int
    temp_rotor_c: int


class RegisterRequest(NamedTuple):
    """Decoded register request sent to id 0x7FF."""

    motor_id: int
    op: RegisterOp
    rid: int
    value: int
    """The 4 value bytes as a little-endian uint32 (see `register_value` for the typed value)."""


class RegisterReply(NamedTuple):
    """A motor's answer to a register read or write, on its feedback id."""

    motor_id: int
    op: RegisterOp
    rid: int
    raw: bytes
    """The 4 value bytes, little endian."""

    @property
    def value(self) -> float | int:
        """The typed value (float32 or uint32 by register)."""
        return register_value(self.rid, self.raw)


def float_to_uint(x: float, lo: float, hi: float, bits: int) -> int:
    """Quantise ``x`` in [lo, hi] to an unsigned ``bits``-bit integer (truncation).

    Raises:
        CodecError: ``x`` is not finite or lies outside [lo, hi].
    """
    x = float(x)
    if not math.isfinite(x):
        raise CodecError(f"field value must be finite, got {x!r}")
    if x < lo or x > hi:
        raise CodecError(f"field value {x!r} outside its frame range [{lo}, {hi}]")
    full_scale = (1 << bits) - 1
    return min(int((x - lo) * full_scale / (hi - lo)), full_scale)


def uint_to_float(u: int, lo: float, hi: float, bits: int) -> float:
    """Map an unsigned ``bits``-bit integer back into [lo, hi]."""
    return u * (hi - lo) / ((1 << bits) - 1) + lo


def quantum(lo: float, hi: float, bits: int) -> float:
    """Size of one count of a ``bits``-bit field spanning [lo, hi]."""
    return (hi - lo) / ((1 << bits) - 1)


def encode_mit(p: float, v: float, kp: float, kd: float, tau: float, ranges: MitRanges) -> bytes:
    """Encode one MIT command frame.

    Args:
        p: Position target (rad).
        v: Velocity target (rad/s).
        kp: Stiffness (N m/rad).
        kd: Damping (N m s/rad).
        tau: Feed-forward torque (N m).
        ranges: The motor's field ranges.

    Returns:
        The 8 data bytes.

    Raises:
        CodecError: A field is non-finite or outside its range, or the frame
            would read as a special command.
    """
    p_u = float_to_uint(p, -ranges.p_max_rad, ranges.p_max_rad, POSITION_BITS)
    v_u = float_to_uint(v, -ranges.v_max_rad_s, ranges.v_max_rad_s, VELOCITY_BITS)
    kp_u = float_to_uint(kp, 0.0, ranges.kp_max, GAIN_BITS)
    kd_u = float_to_uint(kd, 0.0, ranges.kd_max, GAIN_BITS)
    t_u = float_to_uint(tau, -ranges.t_max_nm, ranges.t_max_nm, TORQUE_BITS)
    frame = bytes(
        (
            p_u >> 8,
            p_u & 0xFF,
            v_u >> 4,
            ((v_u & 0xF) << 4) | (kp_u >> 8),
            kp_u & 0xFF,
            kd_u >> 4,
            ((kd_u & 0xF) << 4) | (t_u >> 8),
            t_u & 0xFF,
        )
    )
    if frame[:7] == _SPECIAL_PREFIX:
        raise CodecError(f"MIT command {frame.hex(' ')} would be read as a special command; lower a field")
    return frame


def decode_mit(data: bytes, ranges: MitRanges) -> MitCommand:
    """Decode a MIT command frame (the motor side; used by the virtual arm).

    Raises:
        CodecError: Wrong length, or the frame is a special command.
    """
    data = _check_length(data)
    if special_command_of(data) is not None:
        raise CodecError(f"frame {data.hex(' ')} is a special command, not a MIT command")
    p_u = (data[0] << 8) | data[1]
    v_u = (data[2] << 4) | (data[3] >> 4)
    kp_u = ((data[3] & 0xF) << 8) | data[4]
    kd_u = (data[5] << 4) | (data[6] >> 4)
    t_u = ((data[6] & 0xF) << 8) | data[7]
    return MitCommand(
        position_rad=uint_to_float(p_u, -ranges.p_max_rad, ranges.p_max_rad, POSITION_BITS),
        velocity_rad_s=uint_to_float(v_u, -ranges.v_max_rad_s, ranges.v_max_rad_s, VELOCITY_BITS),
        kp=uint_to_float(kp_u, 0.0, ranges.kp_max, GAIN_BITS),
        kd=uint_to_float(kd_u, 0.0, ranges.kd_max, GAIN_BITS),
        torque_nm=uint_to_float(t_u, -ranges.t_max_nm, ranges.t_max_nm, TORQUE_BITS),
    )


def encode_special(command: SpecialCommand) -> bytes:
    """Data bytes of a special command (enable, disable, set zero, clear error)."""
    return _SPECIAL_PREFIX + bytes((SpecialCommand(command).value,))


def special_command_of(data: bytes) -> SpecialCommand | None:
    """The special command a frame carries, or None for any other frame."""
    data = bytes(data)
    if len(data) != FRAME_LENGTH or data[:7] != _SPECIAL_PREFIX:
        return None
    try:
        return SpecialCommand(data[7])
    except ValueError:
        return None


def encode_refresh(motor_id: int) -> bytes:
    """Register request (send on id 0x7FF) asking ``motor_id`` for one feedback frame."""
    _check_motor_id(motor_id)
    return bytes((motor_id & 0xFF, motor_id >> 8, RegisterOp.REFRESH, 0, 0, 0, 0, 0))


def register_bytes(rid: int, value: float | int) -> bytes:
    """The 4 little-endian value bytes of register ``rid`` (uint32 or float32 by register).

    Raises:
        CodecError: A uint32 register given a non-integer or a value outside 0..2**32-1, or a
            float register given a non-finite value.
    """
    if rid in REGISTER_IS_UINT32:
        if isinstance(value, bool) or int(value) != value or not 0 <= int(value) <= 0xFFFFFFFF:
            raise CodecError(f"register {rid} holds a uint32 (0..{0xFFFFFFFF}), got {value!r}")
        return struct.pack("<I", int(value))
    if not math.isfinite(float(value)):
        raise CodecError(f"register {rid} holds a finite float32, got {value!r}")
    return struct.pack("<f", float(value))


def register_value(rid: int, raw: bytes) -> float | int:
    """Decode 4 little-endian value bytes of register ``rid``."""
    if len(raw) != 4:
        raise CodecError(f"a register value is 4 bytes, got {len(raw)}")
    return struct.unpack("<I" if rid in REGISTER_IS_UINT32 else "<f", bytes(raw))[0]


def encode_register_request(motor_id: int, op: RegisterOp, rid: int, value: float | int | None = None) -> bytes:
    """A register request (send on id 0x7FF): read, write (with ``value``), save or refresh.

    Raises:
        CodecError: Bad motor id or rid, a write without a value, or a value the register cannot hold.
    """
    _check_motor_id(motor_id)
    if not 0 <= rid <= 0xFF:
        raise CodecError(f"register id must be in 0..255, got {rid!r}")
    op = RegisterOp(op)
    if op is RegisterOp.WRITE:
        if value is None:
            raise CodecError(f"a write of register {rid} needs a value")
        raw = register_bytes(rid, value)
    else:
        raw = bytes(4)
    return bytes((motor_id & 0xFF, motor_id >> 8, op, rid)) + raw


def encode_register_reply(motor_id: int, op: RegisterOp, rid: int, raw: bytes) -> bytes:
    """A motor's answer to a read or write (the motor side; used by the virtual arm)."""
    return bytes((motor_id & 0xFF, motor_id >> 8, RegisterOp(op), rid)) + bytes(raw)


def register_reply_of(data: bytes, motor_id: int) -> RegisterReply | None:
    """The register reply a frame on ``motor_id``'s feedback id carries, or None for a feedback frame."""
    data = bytes(data)
    if len(data) != FRAME_LENGTH or data[0] | (data[1] << 8) != motor_id:
        return None
    if data[2] not in (RegisterOp.READ, RegisterOp.WRITE, RegisterOp.SAVE):
        return None
    return RegisterReply(motor_id, RegisterOp(data[2]), data[3], data[4:8])


def decode_register_request(data: bytes) -> RegisterRequest:
    """Decode a register request sent to id 0x7FF.

    Raises:
        CodecError: Wrong length or unknown operation byte.
    """
    data = _check_length(data)
    try:
        op = RegisterOp(data[2])
    except ValueError as exc:
        raise CodecError(f"unknown register operation 0x{data[2]:02X}") from exc
    return RegisterRequest(
        motor_id=data[0] | (data[1] << 8), op=op, rid=data[3], value=int.from_bytes(data[4:8], "little")
    )


def encode_feedback(
    feedback: MotorFeedback, ranges: MitRanges, master_id_offset: int = MASTER_ID_OFFSET
) -> tuple[int, bytes]:
    """Encode a feedback frame (the motor side; used by the virtual arm).

    Returns:
        (arbitration id, data bytes).

    Raises:
        CodecError: Motor id beyond one nibble, a field out of range, or a
            temperature outside 0..255 deg C.
    """
    if not 0 <= feedback.motor_id <= 0xF:
        raise CodecError(f"feedback motor id must fit one nibble (0..15), got {feedback.motor_id}")
    for name in ("temp_mos_c", "temp_rotor_c"):
        value = getattr(feedback, name)
        if not (isinstance(value, int) and 0 <= value <= 0xFF):
            raise CodecError(f"{name} must be an int in 0..255 deg C, got {value!r}")
    p_u = float_to_uint(feedback.position_rad, -ranges.p_max_rad, ranges.p_max_rad, POSITION_BITS)
    v_u = float_to_uint(feedback.velocity_rad_s, -ranges.v_max_rad_s, ranges.v_max_rad_s, VELOCITY_BITS)
    t_u = float_to_uint(feedback.torque_nm, -ranges.t_max_nm, ranges.t_max_nm, TORQUE_BITS)
    data = bytes(
        (
            (MotorError(feedback.error_code).value << 4) | feedback.motor_id,
            p_u >> 8,
            p_u & 0xFF,
            v_u >> 4,
            ((v_u & 0xF) << 4) | (t_u >> 8),
            t_u & 0xFF,
            feedback.temp_mos_c,
            feedback.temp_rotor_c,
        )
    )
    return feedback.motor_id + master_id_offset, data


def decode_feedback(
    arbitration_id: int,
    data: bytes,
    ranges: MitRanges | Mapping[int, MitRanges],
    master_id_offset: int = MASTER_ID_OFFSET,
) -> MotorFeedback:
    """Decode one feedback frame.

    Args:
        arbitration_id: CAN id the frame arrived on (motor id + master id offset).
        data: The 8 data bytes.
        ranges: The motor's field ranges, or a motor id -> ranges table.
        master_id_offset: Feedback id minus motor id.

    Returns:
        The decoded `MotorFeedback`.

    Raises:
        CodecError: Wrong length, an id that disagrees with the frame's motor
            nibble, a motor missing from ``ranges``, or an unknown error code.
    """
    data = _check_length(data)
    motor_id = data[0] & 0xF
    if arbitration_id != motor_id + master_id_offset:
        raise CodecError(
            f"feedback on id 0x{arbitration_id:03X} names motor {motor_id}; "
            f"expected id 0x{motor_id + master_id_offset:03X}"
        )
    if isinstance(ranges, MitRanges):
        motor_ranges = ranges
    elif motor_id in ranges:
        motor_ranges = ranges[motor_id]
    else:
        raise CodecError(f"feedback from motor {motor_id}, which has no configured ranges ({sorted(ranges)})")
    try:
        error_code = MotorError(data[0] >> 4)
    except ValueError as exc:
        raise CodecError(f"motor {motor_id} sent unknown error code 0x{data[0] >> 4:X}") from exc
    p_u = (data[1] << 8) | data[2]
    v_u = (data[3] << 4) | (data[4] >> 4)
    t_u = ((data[4] & 0xF) << 8) | data[5]
    return MotorFeedback(
        motor_id=motor_id,
        error_code=error_code,
        position_rad=uint_to_float(p_u, -motor_ranges.p_max_rad, motor_ranges.p_max_rad, POSITION_BITS),
        velocity_rad_s=uint_to_float(v_u, -motor_ranges.v_max_rad_s, motor_ranges.v_max_rad_s, VELOCITY_BITS),
        torque_nm=uint_to_float(t_u, -motor_ranges.t_max_nm, motor_ranges.t_max_nm, TORQUE_BITS),
        temp_mos_c=data[6],
        temp_rotor_c=data[7],
    )


def _check_length(data: bytes | bytearray) -> bytes:
    """Return ``data`` as bytes, or raise CodecError unless it holds 8 bytes."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CodecError(f"frame data must be bytes, got {type(data).__name__}")
    data = bytes(data)
    if len(data) != FRAME_LENGTH:
        raise CodecError(f"frame must hold {FRAME_LENGTH} bytes, got {len(data)}")
    return data


def _check_motor_id(motor_id: int) -> None:
    if not (isinstance(motor_id, int) and 0 < motor_id < MAX_STANDARD_ID):
        raise CodecError(f"motor id must be an int in 1..{MAX_STANDARD_ID - 1}, got {motor_id!r}")


__all__ = [
    "FRAME_LENGTH",
    "MitCommand",
    "MotorError",
    "MotorFeedback",
    "REGISTER_ARBITRATION_ID",
    "REGISTER_IS_UINT32",
    "Register",
    "RegisterOp",
    "RegisterReply",
    "RegisterRequest",
    "SAVE_RID",
    "TIMEOUT_UNIT_S",
    "CtrlMode",
    "encode_register_reply",
    "encode_register_request",
    "register_bytes",
    "register_reply_of",
    "register_value",
    "SpecialCommand",
    "decode_feedback",
    "decode_mit",
    "decode_register_request",
    "encode_feedback",
    "encode_mit",
    "encode_refresh",
    "encode_special",
    "float_to_uint",
    "quantum",
    "special_command_of",
    "uint_to_float",
]
