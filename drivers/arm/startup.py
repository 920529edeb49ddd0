"""The start-up protocol on an open bus: register checks, then clear-error / enable until every motor answers.

`StartupProtocol` reads each motor's CTRL_MODE, PMAX/VMAX/TMAX and OT_Value registers and refuses a
motor that is not in MIT mode, runs other ranges than the driver encodes with (unless told to adopt
them), or would cut out before the driver damps; it writes and reads back the TIMEOUT register. Then
it clears errors and enables (or, in a dry run, refreshes) until every motor has answered. A stop
request aborts either step. It raises on any refusal; the state machine (`drivers.arm.driver`)
damps and disables.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Callable, Mapping

from drivers.arm.types import ALL_MOTOR_IDS, MOTOR_NAMES, motor_list
from drivers.bus import CanBus, TimedFeedback
from drivers.config import ArmConfig
from drivers.damiao import (
    REGISTER_ARBITRATION_ID,
    TIMEOUT_UNIT_S,
    CtrlMode,
    MotorError,
    Register,
    SpecialCommand,
    encode_refresh,
    encode_special,
)
from drivers.errors import NotConnected, RegisterError, StartupError
from drivers.motors import MitRanges

LOG = logging.getLogger(__name__)

_STARTUP_RESEND_S = 0.1


class StartupProtocol:
    """Register checks and the enable handshake of one driver.

    Args:
        bus: The open bus.
        config: Driver settings (timeouts, ranges policy, TIMEOUT to write).
        check_stop: Raises `StartupError` once a stop was requested; called before each request.
    """

    def __init__(self, bus: CanBus, config: ArmConfig, check_stop: Callable[[], None]) -> None:
        self._bus, self.config, self._check_stop = bus, config, check_stop

    def _read_register(self, motor_id: int, rid: Register) -> float | int:
        self._check_stop()
        try:
            return self._bus.read_register(motor_id, rid, self.config.startup_timeout_s)
        except RegisterError as exc:
            raise NotConnected(
                f"motor {motor_id} ({MOTOR_NAMES[motor_id]}) did not answer a read of register {rid.name} ({int(rid)}) "
                f"within {self.config.startup_timeout_s:.2f} s; check power, wiring and motor ids"
            ) from exc

    def verify_registers(self, ranges: Mapping[int, MitRanges]) -> dict[int, MitRanges]:
        """Every motor in MIT mode with the configured PMAX/VMAX/TMAX; write and read back TIMEOUT.

        Returns:
            Motor id -> the motor's own ranges, for motors whose registers differ (``adopt_register_ranges``).
        """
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
            configured = ranges[m]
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
        return adopted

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

    def handshake(self) -> dict[int, TimedFeedback]:
        """Clear errors and enable (or, in a dry run, refresh); wait for every motor."""
        torque = self.config.send_torque
        if torque:
            for motor_id in ALL_MOTOR_IDS:
                self._bus.send(motor_id, encode_special(SpecialCommand.CLEAR_ERROR))
        sent_s = time.monotonic()
        deadline_s = sent_s + self.config.startup_timeout_s
        next_send_s = sent_s
        while True:
            self._check_stop()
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
        not_enabled = [m for m in fresh if fresh[m].feedback.error_code is not MotorError.ENABLED]
        codes = motor_list(not_enabled, lambda m: fresh[m].feedback.error_code.name)
        raise StartupError(f"motors did not enable within {self.config.startup_timeout_s:.2f} s: {codes}")


__all__ = ["StartupProtocol"]
