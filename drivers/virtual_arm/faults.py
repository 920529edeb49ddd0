"""Fault injection on the virtual arm: what a test makes the motors or the bus do wrong.

`FaultInjection` is mixed into `drivers.virtual_arm.arm.VirtualArm` (it uses its ``_lock``,
``_protocol`` and ``_send``): dropped or delayed feedback, dropped commands, motor error codes,
torque, position and temperature readings, register state and power cycles, bus-off error frames
and garbage frames. `SendFailingBus` makes the driver's own sends fail.
"""

from __future__ import annotations

import threading
from typing import Iterable

import can
import numpy as np

from drivers.bus import CAN_ERR_BUSOFF
from drivers.damiao import MotorError
from robots.arx_r5 import MASTER_ID_OFFSET


class FaultInjection:
    """The virtual arm's fault-injection methods (a mixin of `VirtualArm`)."""

    def drop_feedback(self, motor_ids: Iterable[int] | None = None, probability: float = 1.0) -> None:
        """Drop each feedback reply of the given motors (all if None) with ``probability``."""
        with self._lock:
            for motor in self._protocol.select(motor_ids):
                motor.feedback_drop_p = float(probability)

    def drop_commands(self, motor_ids: Iterable[int] | None = None, probability: float = 1.0) -> None:
        """Lose each incoming frame to the given motors with ``probability`` (they do not see it)."""
        with self._lock:
            for motor in self._protocol.select(motor_ids):
                motor.command_drop_p = float(probability)

    def delay_feedback(self, delay_s: float) -> None:
        """Hold every feedback reply back by ``delay_s`` seconds (0 restores)."""
        with self._lock:
            self._protocol.delay_s = float(delay_s)

    def inject_error(self, motor_id: int, code: MotorError, persistent: bool = True) -> None:
        """Make a motor report ``code``; a fault code also switches its output off."""
        with self._lock:
            motor = self._protocol.select([motor_id])[0]
            motor.error = code
            motor.persistent_error = persistent and code.is_fault
            if code.is_fault:
                motor.enabled = False

    def override_torque_reading(self, motor_id: int, torque_nm: float | None) -> None:
        """Report ``torque_nm`` instead of the physics torque (None restores)."""
        with self._lock:
            self._protocol.select([motor_id])[0].torque_override_nm = torque_nm

    def override_position_reading(self, motor_ids: Iterable[int] | None, position_rad: float | None) -> None:
        """Report ``position_rad`` for the given motors (all if None) instead of the physics (None restores)."""
        with self._lock:
            for motor in self._protocol.select(motor_ids):
                motor.position_override_rad = position_rad

    def registers(self, motor_id: int) -> dict[int, float | int]:
        """RAM register values of a motor (rid -> value)."""
        with self._lock:
            return dict(self._protocol.select([motor_id])[0].registers)

    def power_cycle(self) -> None:
        """Power the motors off and on: disabled, errors cleared, registers back to their saved values."""
        with self._lock:
            for motor in self._protocol.motors.values():
                motor.enabled, motor.error, motor.persistent_error = False, MotorError.DISABLED, False
                motor.load_registers(motor.flash)
            self._protocol.reindex()

    def set_temperature(self, motor_ids: Iterable[int] | None, mos_c: int, rotor_c: int) -> None:
        """Report these MOS and rotor temperatures (deg C, 0..255) for the given motors (all if None)."""
        with self._lock:
            for motor in self._protocol.select(motor_ids):
                motor.temp_mos_c, motor.temp_rotor_c = int(mos_c), int(rotor_c)

    def inject_bus_off(self) -> None:
        """Put a bus-off error frame (SocketCAN error class) on the bus."""
        with self._lock:
            self._send(CAN_ERR_BUSOFF, bytes(8), is_error_frame=True)

    def send_garbage(self, n_frames: int, seed: int = 0) -> None:
        """Put ``n_frames`` random frames on the bus, mostly on the feedback ids."""
        rng = np.random.default_rng(seed)
        feedback_ids = [m + MASTER_ID_OFFSET for m in self._protocol.motors]
        with self._lock:
            for _ in range(n_frames):
                arbitration_id = int(rng.choice(feedback_ids)) if rng.random() < 0.8 else int(rng.integers(0, 0x7FF))
                length = 8 if rng.random() < 0.7 else int(rng.integers(0, 9))
                self._send(arbitration_id, rng.integers(0, 256, size=length, dtype=np.uint8).tobytes())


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


__all__ = ["FaultInjection", "SendFailingBus"]
