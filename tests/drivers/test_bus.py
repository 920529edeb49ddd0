"""CAN bus layer against the virtual arm: latest state per motor, counters, malformed frames, errors."""

from __future__ import annotations

import time

import can
import pytest

from drivers.bus import CAN_ERR_BUSOFF, CanBus
from drivers.config import BusConfig
from drivers.damiao import REGISTER_ARBITRATION_ID, MotorError, SpecialCommand, encode_refresh, encode_special
from drivers.errors import NotConnected, StaleFeedback
from drivers.motors import DAMIAO_FACTORY_RANGES

from _driver_helpers import wait_for

RANGES = {m: DAMIAO_FACTORY_RANGES["DM-J4310" if m >= 5 else "DM-J4340"] for m in (1, 2, 4, 5, 6, 7, 8)}


@pytest.fixture
def bus(channel):
    with CanBus(BusConfig(interface="virtual", channel=channel), RANGES) as b:
        yield b


def refresh_all(bus: CanBus) -> float:
    sent_s = time.monotonic()
    for motor_id in RANGES:
        bus.send(REGISTER_ARBITRATION_ID, encode_refresh(motor_id))
    return sent_s


def test_latest_state_per_motor_with_monotonic_stamps(bus, sim):
    sent_s = refresh_all(bus)
    fresh = bus.wait_for_feedback(RANGES, newer_than_s=sent_s, timeout_s=1.0)
    assert set(fresh) == set(RANGES)
    assert all(sent_s < f.stamp_s <= time.monotonic() for f in fresh.values())
    assert fresh[2].feedback.error_code is MotorError.DISABLED
    assert fresh[2].feedback.position_rad == pytest.approx(sim.joint_positions()[1], abs=0.01)
    bus.send(2, encode_special(SpecialCommand.ENABLE))
    assert wait_for(lambda: bus.latest(2).feedback.error_code is MotorError.ENABLED)
    assert bus.latest(2).count >= 2
    stats = bus.stats()
    assert stats.tx_frames == len(RANGES) + 1 and stats.rx_frames >= len(RANGES) + 1


def test_wait_for_feedback_names_silent_motors(bus, sim):
    sim.drop_feedback([6])
    sent_s = refresh_all(bus)
    with pytest.raises(StaleFeedback, match=r"motor ids \[6\]"):
        bus.wait_for_feedback(RANGES, newer_than_s=sent_s, timeout_s=0.2)


def test_garbage_frames_are_counted_and_never_stop_the_receive_thread(bus, sim):
    sim.send_garbage(3000, seed=7)
    assert wait_for(lambda: bus.stats().rx_frames >= 3000)
    stats = bus.stats()
    assert stats.decode_errors > 100 and stats.foreign_frames > 10
    assert stats.receive_alive
    # Valid feedback still decodes afterwards.
    sent_s = refresh_all(bus)
    assert set(bus.wait_for_feedback(RANGES, newer_than_s=sent_s, timeout_s=1.0)) == set(RANGES)


def test_bus_off_error_frame_is_flagged(bus, sim):
    sim.inject_bus_off()
    assert wait_for(lambda: bus.stats().bus_off)
    stats = bus.stats()
    assert stats.error_frames == 1 and "bus-off" in stats.last_error


def test_rates_are_measured(bus, sim):
    end = time.monotonic() + 1.3
    while time.monotonic() < end:
        refresh_all(bus)  # 7 frames out, 7 back, every 10 ms -> about 700 frames/s each way
        time.sleep(0.01)
    stats = bus.stats()
    assert 300 < stats.tx_rate_hz < 800 and 300 < stats.rx_rate_hz < 800


def test_unknown_interface_raises_not_connected():
    with pytest.raises(NotConnected, match="cannot open CAN interface 'nope'"):
        CanBus(BusConfig(interface="nope", channel="x"), RANGES).open()


def test_send_before_open_raises_not_connected():
    with pytest.raises(NotConnected, match="not open"):
        CanBus(BusConfig(interface="virtual", channel="closed"), RANGES).send(1, bytes(8))


def test_send_failure_is_counted_and_typed(channel):
    from drivers.errors import BusError
    from drivers.virtual_arm import SendFailingBus

    inner = SendFailingBus(channel)
    with CanBus(BusConfig(interface="virtual", channel=channel), RANGES, bus_factory=lambda: inner) as b:
        inner.fail_sends.set()
        with pytest.raises(BusError, match="transmit buffer full"):
            b.send(1, bytes(8))
        assert b.stats().send_errors == 1


def test_error_frame_constant_matches_socketcan():
    # linux/can/error.h: #define CAN_ERR_BUSOFF 0x00000040U
    assert CAN_ERR_BUSOFF == 0x40
    assert can.Message(is_error_frame=True, arbitration_id=CAN_ERR_BUSOFF).is_error_frame
