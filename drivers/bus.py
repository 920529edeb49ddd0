"""CAN bus layer on python-can: a receive thread, the latest state per motor, health counters.

The bus knows frames and motors, not arms: it sends raw frames, decodes every
frame that arrives on a motor's feedback id with `drivers.damiao`, keeps the
newest `MotorFeedback` of each motor stamped with `time.monotonic()`, and
counts what happened (frames, rates, decode errors, send errors, error frames,
bus-off). A malformed frame is counted and logged, never allowed to stop the
receive thread.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable, Iterable, Mapping, NamedTuple

import can

from drivers.config import BusConfig
from drivers.damiao import (
    REGISTER_ARBITRATION_ID,
    MotorFeedback,
    RegisterOp,
    RegisterReply,
    decode_feedback,
    encode_register_request,
    register_bytes,
    register_reply_of,
)
from drivers.errors import BusError, CodecError, ConfigError, NotConnected, RegisterError, StaleFeedback
from drivers.motors import MitRanges
from drivers.realtime import promote_current_thread

LOG = logging.getLogger(__name__)

CAN_ERR_BUSOFF: int = 0x040
"""Error-class bit a SocketCAN error frame sets in its id when the controller went bus-off."""

_RATE_WINDOW_S: float = 1.0
_LOG_FIRST_DECODE_ERRORS: int = 5
_LOG_DECODE_ERROR_EVERY: int = 1000


class TimedFeedback(NamedTuple):
    """Latest feedback of one motor with its arrival time."""

    feedback: MotorFeedback
    stamp_s: float
    """`time.monotonic()` when the frame was received (s)."""
    count: int
    """Number of feedback frames received from this motor so far."""


@dataclass(frozen=True)
class BusStats:
    """Snapshot of the bus health counters."""

    rx_frames: int
    tx_frames: int
    rx_rate_hz: float
    tx_rate_hz: float
    decode_errors: int
    send_errors: int
    error_frames: int
    foreign_frames: int
    bus_off: bool
    receive_alive: bool
    last_error: str | None


class _RateMeter:
    """Frame rate over the last complete window of about one second."""

    def __init__(self) -> None:
        self.count = 0
        self.rate_hz = 0.0
        self._window_start_s = time.monotonic()
        self._window_count = 0

    def tick(self, now_s: float, n: int = 1) -> None:
        self.count += n
        elapsed = now_s - self._window_start_s
        if elapsed >= _RATE_WINDOW_S:
            self.rate_hz = (self.count - self._window_count) / elapsed
            self._window_start_s = now_s
            self._window_count = self.count


class CanBus:
    """One CAN interface with a receive thread that tracks every motor's latest feedback.

    Args:
        config: Interface settings.
        ranges_by_id: Motor id -> MIT ranges; only these ids are decoded.
        bus_factory: Optional callable returning an opened `can.BusABC`
            (tests wrap a virtual bus to inject send failures). Defaults to
            ``can.Bus(interface=..., channel=..., bitrate=...)``.
    """

    def __init__(
        self,
        config: BusConfig,
        ranges_by_id: Mapping[int, MitRanges],
        bus_factory: Callable[[], can.BusABC] | None = None,
    ) -> None:
        if not ranges_by_id:
            raise ConfigError("CanBus needs at least one motor in ranges_by_id")
        self.config = config
        self._ranges = dict(ranges_by_id)
        self._feedback_ids = {motor_id + config.master_id_offset: motor_id for motor_id in self._ranges}
        self._bus_factory = bus_factory
        self._bus: can.BusABC | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._latest: dict[int, TimedFeedback] = {}
        self._replies: dict[tuple[int, RegisterOp, int], tuple[RegisterReply, float]] = {}
        self._rx = _RateMeter()
        self._tx = _RateMeter()
        self._send_lock = threading.Lock()
        self._decode_errors = 0
        self._send_errors = 0
        self._error_frames = 0
        self._foreign_frames = 0
        self._bus_off = False
        self._last_error: str | None = None

    # -- life cycle -----------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        """True between a successful `open()` and `close()`."""
        return self._bus is not None

    @property
    def receive_thread(self) -> threading.Thread | None:
        """The receive thread while the bus is open (for its scheduling policy)."""
        return self._thread

    def open(self) -> None:
        """Open the interface and start the receive thread.

        Raises:
            NotConnected: python-can cannot open the interface (missing
                device, unknown interface name, missing permissions).
        """
        if self._bus is not None:
            return
        try:
            self._bus = self._bus_factory() if self._bus_factory else self._open_python_can()
        except (can.CanError, OSError, ImportError, ValueError) as exc:
            raise NotConnected(
                f"cannot open CAN interface {self.config.interface!r} channel {self.config.channel!r}: {exc}"
            ) from exc
        self._stop.clear()
        self._thread = threading.Thread(target=self._receive_loop, name="can-rx", daemon=True)
        self._thread.start()

    def _open_python_can(self) -> can.BusABC:
        return can.Bus(interface=self.config.interface, channel=self.config.channel, bitrate=self.config.bitrate)

    def close(self) -> None:
        """Stop the receive thread and shut the interface down (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0 * self.config.receive_poll_s + 1.0)
            self._thread = None
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def __enter__(self) -> CanBus:
        self.open()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # -- sending --------------------------------------------------------------------
    def send(self, arbitration_id: int, data: bytes) -> None:
        """Send one classical frame with an 11-bit id.

        Raises:
            NotConnected: The bus is not open.
            BusError: python-can reported a send failure (counted).
        """
        bus = self._bus
        if bus is None:
            raise NotConnected("CAN bus is not open; call open() first")
        message = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
        try:
            with self._send_lock:
                bus.send(message, timeout=self.config.send_timeout_s)
        except (can.CanError, OSError) as exc:
            with self._cond:
                self._send_errors += 1
                self._last_error = f"send on id 0x{arbitration_id:03X} failed: {exc}"
            raise BusError(f"CAN send on id 0x{arbitration_id:03X} failed: {exc}") from exc
        with self._cond:
            self._tx.tick(time.monotonic())

    # -- state ----------------------------------------------------------------------
    def latest(self, motor_id: int) -> TimedFeedback | None:
        """Newest feedback of ``motor_id``, or None if it never answered."""
        with self._cond:
            return self._latest.get(motor_id)

    def snapshot(self) -> dict[int, TimedFeedback]:
        """Newest feedback of every motor that has answered (copy)."""
        with self._cond:
            return dict(self._latest)

    def wait_for_feedback(
        self, motor_ids: Iterable[int], newer_than_s: float, timeout_s: float
    ) -> dict[int, TimedFeedback]:
        """Block until every motor in ``motor_ids`` sent feedback after ``newer_than_s``.

        Args:
            motor_ids: Motors to wait for.
            newer_than_s: `time.monotonic()` instant the feedback must be newer than.
            timeout_s: Longest wait (s).

        Returns:
            motor id -> fresh `TimedFeedback`.

        Raises:
            StaleFeedback: Some motors did not answer in time (named in the message).
        """
        wanted = set(motor_ids)
        deadline = time.monotonic() + timeout_s

        def fresh() -> set[int]:
            return {m for m in wanted if m in self._latest and self._latest[m].stamp_s > newer_than_s}

        with self._cond:
            while fresh() != wanted:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    missing = sorted(wanted - fresh())
                    raise StaleFeedback(f"no feedback within {timeout_s:.3f} s from motor ids {missing}")
                self._cond.wait(remaining)
            return {m: self._latest[m] for m in wanted}

    def read_register(self, motor_id: int, rid: int, timeout_s: float) -> float | int:
        """Read one register of a motor (op 0x33) and wait for its answer.

        Raises:
            RegisterError: No answer within ``timeout_s`` (s).
            NotConnected, BusError: As `send`.
        """
        return self._register_request(motor_id, RegisterOp.READ, rid, None, timeout_s).value

    def write_register(self, motor_id: int, rid: int, value: float | int, timeout_s: float) -> None:
        """Write one register (op 0x55, RAM only) and check the motor's echo.

        Raises:
            RegisterError: No echo within ``timeout_s`` (s), or an echo of other bytes.
            CodecError: The register cannot hold ``value``.
        """
        reply = self._register_request(motor_id, RegisterOp.WRITE, rid, value, timeout_s)
        if reply.raw != register_bytes(rid, value):
            raise RegisterError(
                f"motor {motor_id} echoed register {rid} as {reply.value!r} after a write of {value!r}"
            )

    def _register_request(
        self, motor_id: int, op: RegisterOp, rid: int, value: float | int | None, timeout_s: float
    ) -> RegisterReply:
        data = encode_register_request(motor_id, op, rid, value)
        sent_s = time.monotonic()
        self.send(REGISTER_ARBITRATION_ID, data)
        key = (motor_id, op, rid)
        deadline_s = sent_s + timeout_s
        with self._cond:
            while key not in self._replies or self._replies[key][1] < sent_s:
                remaining_s = deadline_s - time.monotonic()
                if remaining_s <= 0:
                    raise RegisterError(
                        f"motor {motor_id} did not answer a register {op.name.lower()} of rid {rid} within "
                        f"{timeout_s:.3f} s"
                    )
                self._cond.wait(remaining_s)
            return self._replies[key][0]

    def set_ranges(self, motor_id: int, ranges: MitRanges) -> None:
        """Decode ``motor_id``'s feedback with new ranges (after adopting its PMAX/VMAX/TMAX registers)."""
        with self._cond:
            if motor_id not in self._ranges:
                raise ConfigError(f"motor id {motor_id} is not on this bus; motors are {sorted(self._ranges)}")
            self._ranges[motor_id] = ranges

    def stats(self) -> BusStats:
        """Current health counters."""
        with self._cond:
            return BusStats(
                rx_frames=self._rx.count,
                tx_frames=self._tx.count,
                rx_rate_hz=self._rx.rate_hz,
                tx_rate_hz=self._tx.rate_hz,
                decode_errors=self._decode_errors,
                send_errors=self._send_errors,
                error_frames=self._error_frames,
                foreign_frames=self._foreign_frames,
                bus_off=self._bus_off,
                receive_alive=self._thread is not None and self._thread.is_alive(),
                last_error=self._last_error,
            )

    # -- receive thread -------------------------------------------------------------
    def _receive_loop(self) -> None:
        promote_current_thread(self.config.receive_priority, "CAN receive")
        bus = self._bus
        while not self._stop.is_set() and bus is not None:
            try:
                message = bus.recv(timeout=self.config.receive_poll_s)
            except (can.CanError, OSError) as exc:
                with self._cond:
                    self._last_error = f"receive failed, receive thread stopped: {exc}"
                    self._cond.notify_all()
                LOG.error("CAN receive on %s failed; receive thread stops: %s", self.config.channel, exc)
                return
            now_s = time.monotonic()
            with self._cond:
                if message is None:
                    self._rx.tick(now_s, 0)
                    continue
                self._rx.tick(now_s)
                self._handle(message, now_s)
                self._cond.notify_all()

    def _handle(self, message: can.Message, now_s: float) -> None:
        """Book one received frame (called with the condition held)."""
        if message.is_error_frame:
            self._error_frames += 1
            if message.arbitration_id & CAN_ERR_BUSOFF and not self._bus_off:
                self._bus_off = True
                self._last_error = "CAN controller reported bus-off"
                LOG.error("CAN controller on %s reported bus-off", self.config.channel)
            return
        motor_id = self._feedback_ids.get(message.arbitration_id)
        if motor_id is None or message.is_extended_id or message.is_remote_frame:
            self._foreign_frames += 1
            return
        reply = register_reply_of(bytes(message.data), motor_id)
        if reply is not None:
            self._replies[(motor_id, reply.op, reply.rid)] = (reply, now_s)
            return
        try:
            feedback = decode_feedback(
                message.arbitration_id, bytes(message.data), self._ranges, self.config.master_id_offset
            )
        except CodecError as exc:
            self._decode_errors += 1
            self._last_error = f"decode error: {exc}"
            n = self._decode_errors
            if n <= _LOG_FIRST_DECODE_ERRORS or n % _LOG_DECODE_ERROR_EVERY == 0:
                LOG.warning("dropped malformed feedback frame (%d so far): %s", n, exc)
            return
        previous = self._latest.get(motor_id)
        self._latest[motor_id] = TimedFeedback(feedback, now_s, 1 if previous is None else previous.count + 1)


__all__ = ["BusStats", "CAN_ERR_BUSOFF", "CanBus", "TimedFeedback"]
