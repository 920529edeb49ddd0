"""Helpers and fixtures of the driver tests: a virtual arm on a unique virtual CAN channel, fast timings."""

from __future__ import annotations

import threading
import time
import uuid
from typing import Callable

import numpy as np
import pytest

from drivers.arm import ALL_MOTOR_IDS, ArxR5, load_gravity_model
from drivers.bus import CanBus
from drivers.config import ArmConfig, BusConfig
from drivers.motors import DAMIAO_FACTORY_RANGES
from drivers.virtual_arm import VirtualArm, VirtualArmConfig
from robots.arx_r5 import JOINT_LOWER_RAD, JOINT_UPPER_RAD

# MuJoCo's joint limits are soft constraints: allow this much penetration under load (rad). Held against its
# lower limit under gravity, joint2 measured 0.0105-0.0121 rad once the passive joint damping became
# friction-level (1 N m s/rad instead of 5, the torque-parity revision); the commands themselves are checked
# to stop exactly at the limits.
LIMIT_TOLERANCE_RAD = 0.015

# Short ramps and shutdowns keep the suite fast. Timeouts are looser than the defaults because this
# 2-core machine is shared: the whole test process can be descheduled for a few hundred ms, which
# real motors (separate hardware) would not suffer. The loop runs at 200 Hz, not the default 500: driver,
# virtual arm and test share one interpreter, and at 500 Hz (3500 frames/s each way) they need 0.7 of a
# core here, so a machine half as fast saturates and the test thread starves (the CI run of 2026-12-16).
# benchmarks/bench_control_loop.py measures the 500 Hz loop and its CPU share.
FAST_TIMINGS = dict(
    control_hz=200.0,
    gain_ramp_s=0.1,
    shutdown_damping_s=0.05,
    startup_timeout_s=1.0,
    watchdog_hold_s=0.15,
    watchdog_damp_s=0.8,
    feedback_timeout_s=0.25,
)
SIM_COMM_TIMEOUT_S = 0.5

J4310 = DAMIAO_FACTORY_RANGES["DM-J4310"]
J4340 = DAMIAO_FACTORY_RANGES["DM-J4340"]
RANGES = {m: J4310 if m >= 5 else J4340 for m in ALL_MOTOR_IDS}
"""Factory MIT ranges of each motor of the arm (joints 4-6 and the gripper are DM-J4310s)."""


@pytest.fixture(scope="session")
def gravity_model():
    return load_gravity_model()


@pytest.fixture
def channel() -> str:
    return f"test-{uuid.uuid4().hex[:10]}"


def arm_config(channel: str, **overrides) -> ArmConfig:
    """Driver config on the virtual bus with test-speed timings (the motors' timeout, written at start-up, too)."""
    values = {**FAST_TIMINGS, "motor_comm_timeout_s": SIM_COMM_TIMEOUT_S, **overrides}
    return ArmConfig(bus=BusConfig(interface="virtual", channel=channel), **values)


@pytest.fixture
def sim(channel):
    with VirtualArm(VirtualArmConfig(channel=channel, comm_timeout_s=SIM_COMM_TIMEOUT_S)) as virtual_arm:
        yield virtual_arm


@pytest.fixture
def fast_timeout_sim(channel):
    """A virtual arm whose motors time out after 50 ms without commands."""
    with VirtualArm(VirtualArmConfig(channel=channel, comm_timeout_s=0.05)) as virtual_arm:
        yield virtual_arm


@pytest.fixture
def raw_bus(channel):
    """The driver's bus layer alone on the test channel (no arm driver), normal scheduling."""
    with CanBus(BusConfig(interface="virtual", channel=channel, receive_priority=None), RANGES) as bus:
        yield bus


@pytest.fixture
def arm(sim, channel, gravity_model):
    with ArxR5(arm_config(channel), gravity_model=gravity_model) as driver:
        yield driver


def wait_for(predicate: Callable[[], bool], timeout_s: float = 2.0, poll_s: float = 0.005) -> bool:
    """Poll ``predicate`` until it holds or ``timeout_s`` passes; return its last value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return bool(predicate())


class LimitMonitor:
    """Samples the virtual arm's true joint positions in the background and records limit violations."""

    def __init__(self, sim: VirtualArm, period_s: float = 0.004) -> None:
        self._sim = sim
        self._period_s = period_s
        self._stop = threading.Event()
        self.worst_violation_rad = 0.0
        self.worst_joint: int | None = None
        self.samples = 0
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            q = self._sim.joint_positions()
            per_joint = np.maximum(JOINT_LOWER_RAD - q, q - JOINT_UPPER_RAD)
            if per_joint.max() > self.worst_violation_rad:
                self.worst_violation_rad, self.worst_joint = float(per_joint.max()), int(per_joint.argmax()) + 1
            self.samples += 1
            time.sleep(self._period_s)

    def stop(self) -> float:
        self._stop.set()
        self._thread.join()
        return self.worst_violation_rad


@pytest.fixture
def limits(sim):
    monitor = LimitMonitor(sim)
    yield monitor
    monitor.stop()
