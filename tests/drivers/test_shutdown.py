"""Every exit after the first enable ends damped, then disabled: signals at each start-up phase, a dead
control thread, KeyboardInterrupt, and SIGINT / SIGTERM sent to a `run_arm --can sim` process."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import can
import numpy as np
import pytest

from drivers.arm import ALL_MOTOR_IDS, JOINT_MOTOR_IDS, ArxR5, ControlMode
from drivers.damiao import SpecialCommand, decode_mit, encode_special, special_command_of
from drivers.errors import StartupError
from drivers.motors import DAMIAO_FACTORY_RANGES
from drivers.safety import FaultRule, SignalStop
from drivers.virtual_arm import VirtualArm, VirtualArmConfig
from robots.arx_r5 import ARM_JOINTS, GRIPPER_MOTOR_ID, GRIPPER_MOTOR_MODEL, HOME_QPOS_RAD

from _driver_helpers import SIM_COMM_TIMEOUT_S, arm_config, wait_for

REPO = Path(__file__).resolve().parents[2]
SHUTDOWN_S = 0.2
# A loaded machine can hold the process between enable and the first damping frame long enough for a joint to
# sag past the ramp's 0.2 rad guard (a different refusal); these tests are about the signal, so the guard is wider.
START_UP = dict(gain_ramp_s=0.5, shutdown_damping_s=SHUTDOWN_S, max_start_error_rad=0.8)
_MODELS = {**{s.motor_id: s.motor_model for s in ARM_JOINTS.values()}, GRIPPER_MOTOR_ID: GRIPPER_MOTOR_MODEL}


def _is_mit(msg: can.Message) -> bool:
    return msg.arbitration_id in _MODELS and special_command_of(bytes(msg.data)) is None


def _kp(msg: can.Message) -> float:
    return decode_mit(bytes(msg.data), DAMIAO_FACTORY_RANGES[_MODELS[msg.arbitration_id]]).kp


PHASES: dict[str, Callable[[can.Message], bool]] = {
    "clear": lambda m: bytes(m.data) == encode_special(SpecialCommand.CLEAR_ERROR),
    "enable": lambda m: bytes(m.data) == encode_special(SpecialCommand.ENABLE),
    "damping": lambda m: _is_mit(m),  # the control thread's first frame, before the ramp
    "ramp": lambda m: _is_mit(m) and _kp(m) > 0.0,  # the first frame with stiffness: mid-ramp
}


class SignalOnFrame(can.BusABC):
    """A virtual bus that sends ``sig`` to this process when the driver first sends a matching frame."""

    def __init__(self, channel: str, match: Callable[[can.Message], bool], sig: int) -> None:
        super().__init__(channel=channel)
        self._inner = can.Bus(interface="virtual", channel=channel)
        self._match, self._sig = match, sig
        self.fired_s: float | None = None
        self.channel_info = f"signal-on-frame virtual bus {channel}"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._inner.send(msg, timeout)
        if self.fired_s is None and self._match(msg):
            self.fired_s = time.monotonic()
            os.kill(os.getpid(), self._sig)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self._inner.recv(timeout), False

    def shutdown(self) -> None:
        self._inner.shutdown()
        super().shutdown()


def assert_damped_then_disabled(sim: VirtualArm, since_s: float, min_damping_s: float, slack_s: float = 0.1) -> None:
    """All motors end disabled; each motor's last commands were damping (kp 0) for ``min_damping_s``, and no
    command with stiffness arrived later than ``slack_s`` after ``since_s``."""
    assert wait_for(lambda: not any(sim.motor_enabled().values())), sim.motor_enabled()
    for m in ALL_MOTOR_IDS:
        history = sim.command_history(m)
        stiff_late = [t - since_s for t, c in history if c.kp > 0.0 and t > since_s + slack_s]
        assert not stiff_late, (m, stiff_late[:3])
        if min_damping_s > 0:
            trailing = []
            for t, c in reversed(history):
                if c.kp != 0.0:
                    break
                trailing.append(t)
            assert trailing and trailing[0] - trailing[-1] >= min_damping_s, (m, len(trailing))


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("phase", list(PHASES))
def test_a_signal_during_start_up_ends_damped_then_disabled(channel, gravity_model, phase, sig):
    holder: dict[str, SignalOnFrame] = {}

    def bus_factory() -> can.BusABC:
        holder["bus"] = SignalOnFrame(channel, PHASES[phase], sig)
        return holder["bus"]

    config = arm_config(channel, **START_UP)
    with VirtualArm(VirtualArmConfig(channel=channel, comm_timeout_s=SIM_COMM_TIMEOUT_S)) as sim:
        arm = ArxR5(config, gravity_model=gravity_model, bus_factory=bus_factory)
        name = signal.Signals(sig).name
        with SignalStop(lambda n: arm.request_stop(f"{n} received")):
            with pytest.raises(StartupError, match=f"start-up aborted: {name} received"):
                arm.start()
        fired_s = holder["bus"].fired_s
        assert fired_s is not None
        # Frames sent between the signal and its handler running in the main thread may still ramp; from
        # the moment the control thread latched the stop, only damping.
        latched = [f.stamp_s for f in arm.faults if f.rule is FaultRule.SIGNAL]
        since_s = latched[0] if latched else fired_s
        assert arm.mode is ControlMode.STOPPED
        if phase == "clear":  # aborted before any enable: no motor ever took a command
            assert not any(sim.motor_enabled().values())
            assert all(not sim.command_history(m) for m in ALL_MOTOR_IDS)
        else:
            assert_damped_then_disabled(sim, since_s, min_damping_s=0.5 * SHUTDOWN_S)


def test_keyboard_interrupt_during_the_ramp_ends_damped_then_disabled(channel, gravity_model):
    # A process started in the background of a non-interactive shell inherits SIGINT ignored, and Python then
    # installs no KeyboardInterrupt handler (that is how this test failed under `.ci/run &`): install it here.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        _keyboard_interrupt_during_the_ramp(channel, gravity_model)
    finally:
        signal.signal(signal.SIGINT, previous)


def _keyboard_interrupt_during_the_ramp(channel, gravity_model) -> None:
    holder: dict[str, SignalOnFrame] = {}

    def bus_factory() -> can.BusABC:
        holder["bus"] = SignalOnFrame(channel, PHASES["ramp"], signal.SIGINT)  # Python's default handler
        return holder["bus"]

    config = arm_config(channel, **START_UP)
    with VirtualArm(VirtualArmConfig(channel=channel, comm_timeout_s=SIM_COMM_TIMEOUT_S)) as sim:
        arm = ArxR5(config, gravity_model=gravity_model, bus_factory=bus_factory)
        with pytest.raises(KeyboardInterrupt):
            arm.start()
        assert_damped_then_disabled(sim, holder["bus"].fired_s, min_damping_s=0.5 * SHUTDOWN_S)


def test_a_stop_requested_before_start_enables_nothing(channel, gravity_model):
    with VirtualArm(VirtualArmConfig(channel=channel, comm_timeout_s=SIM_COMM_TIMEOUT_S)) as sim:
        arm = ArxR5(arm_config(channel), gravity_model=gravity_model)
        arm.request_stop("SIGTERM received")  # e.g. during the policy warm-up
        with pytest.raises(StartupError, match="start-up aborted: SIGTERM received"):
            arm.start()
        assert sim.stats().frames_rx == 0


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_a_dead_control_thread_leaves_the_motors_damping(channel, gravity_model):
    calls = {"n": 0}

    def failing_gravity(q: np.ndarray) -> np.ndarray:
        calls["n"] += 1
        if calls["n"] > 150:  # after the ramp (0.1 s = 50 cycles) and some tracking
            raise RuntimeError("model evaluation failed")
        return gravity_model(q)

    with VirtualArm(VirtualArmConfig(channel=channel, comm_timeout_s=SIM_COMM_TIMEOUT_S)) as sim:
        arm = ArxR5(arm_config(channel, shutdown_damping_s=SHUTDOWN_S), gravity_model=failing_gravity)
        arm.start()
        assert wait_for(lambda: arm.fault is not None, timeout_s=3.0)
        assert arm.fault.rule is FaultRule.CONTROL_THREAD and "model evaluation failed" in arm.fault.message
        assert wait_for(lambda: not arm.control_thread.is_alive())
        kd_damp = arm.config.damping_kd
        assert wait_for(lambda: all(
            sim.last_commands()[m].kp == 0.0 and sim.last_commands()[m].kd >= 0.99 * kd_damp[i] - 0.01
            for i, m in enumerate(JOINT_MOTOR_IDS)
        ))
        closed_s = time.monotonic()
        arm.close()  # damping from the calling thread, then disable
        assert time.monotonic() - closed_s >= SHUTDOWN_S
        assert_damped_then_disabled(sim, closed_s, min_damping_s=0.5 * SHUTDOWN_S)


def _run_arm_process(*extra: str) -> subprocess.Popen:
    argv = [sys.executable, "-m", "drivers.run_arm", "--can", "sim", "--policy", "scripted:home-wave",
            "--max-seconds", "20", "--shutdown-damping-s", str(SHUTDOWN_S), "-v", *extra]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(argv, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _signal_when(proc: subprocess.Popen, line_part: str, sig: int) -> str:
    """Read stderr until a line contains ``line_part``, then send ``sig``; return the stderr read so far."""
    seen = []
    deadline = time.monotonic() + 60.0
    for line in proc.stderr:
        seen.append(line)
        if line_part in line:
            proc.send_signal(sig)
            return "".join(seen)
        if time.monotonic() > deadline:
            break
    proc.kill()
    raise AssertionError(f"never saw {line_part!r}: {''.join(seen)}")


@pytest.mark.parametrize(
    ("line_part", "sig", "expect"),
    [
        ("gain ramp:", signal.SIGINT, "run_arm: safety stop: start-up aborted: SIGINT received"),
        ("arm active", signal.SIGTERM, "fault: signal: SIGTERM received"),
    ],
    ids=["SIGINT-in-ramp", "SIGTERM-while-running"],
)
def test_a_signalled_run_arm_process_exits_3_with_every_motor_disabled(line_part, sig, expect):
    proc = _run_arm_process()
    before = _signal_when(proc, line_part, sig)
    out, err = proc.communicate(timeout=60)
    err = before + err
    assert proc.returncode == 3, err
    assert expect in out + err
    assert "virtual motors at exit: all disabled" in err
    assert "shutdown: damping" in err or "start-up failed: damping" in err
    assert "Traceback" not in err


def test_a_lost_bus_ends_with_the_motors_cutting_out_on_the_written_timeout(channel, gravity_model, caplog):
    """The driver can no longer send anything (not even the disable): each motor's TIMEOUT register, written at
    start-up, switches its output off."""
    from drivers.damiao import MotorError
    from drivers.virtual_arm import SendFailingBus

    holder = {}

    def factory() -> can.BusABC:
        holder["bus"] = SendFailingBus(channel)
        return holder["bus"]

    with VirtualArm(VirtualArmConfig(channel=channel, comm_timeout_s=0.0)) as sim:  # power-on: no timeout
        config = arm_config(channel, motor_comm_timeout_s=0.3, shutdown_damping_s=0.05)
        arm = ArxR5(config, gravity_model=gravity_model, bus_factory=factory)
        arm.start()
        arm.set_target(HOME_QPOS_RAD)
        holder["bus"].fail_sends.set()  # the adapter is unplugged
        assert wait_for(lambda: arm.fault is not None) and arm.fault.rule is FaultRule.BUS
        lost_s = time.monotonic()
        arm.close()
        assert "could not disable motor" in caplog.text
        assert wait_for(lambda: set(sim.motor_errors().values()) == {MotorError.LOST_COMMUNICATION}, timeout_s=2.0)
        assert not any(sim.motor_enabled().values()) and time.monotonic() - lost_s >= 0.3 - 0.05


class RecvFailingBus(can.BusABC):
    """A virtual bus whose receive raises an unexpected error once ``fail`` is set (a driver bug, say)."""

    def __init__(self, channel: str) -> None:
        super().__init__(channel=channel)
        self._inner = can.Bus(interface="virtual", channel=channel)
        self.fail = False
        self.channel_info = f"recv-failing virtual bus {channel}"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.fail:
            raise RuntimeError("receive path broke")
        return self._inner.recv(timeout), False

    def shutdown(self) -> None:
        self._inner.shutdown()
        super().shutdown()


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_a_dead_receive_thread_ends_damped_then_disabled(channel, gravity_model):
    holder = {}

    def factory() -> can.BusABC:
        holder["bus"] = RecvFailingBus(channel)
        return holder["bus"]

    with VirtualArm(VirtualArmConfig(channel=channel, comm_timeout_s=SIM_COMM_TIMEOUT_S)) as sim:
        arm = ArxR5(arm_config(channel, shutdown_damping_s=SHUTDOWN_S), gravity_model=gravity_model, bus_factory=factory)
        arm.start()
        arm.set_target(HOME_QPOS_RAD)
        holder["bus"].fail = True
        assert wait_for(lambda: arm.fault is not None, timeout_s=2.0)
        assert arm.fault.rule is FaultRule.BUS and "receive thread stopped" in arm.fault.message
        failed_s = time.monotonic()
        arm.close()
        assert_damped_then_disabled(sim, failed_s, min_damping_s=0.5 * SHUTDOWN_S)
