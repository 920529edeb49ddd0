"""Safety rules: unit tests of each rule, then one fault-injection test per rule on the virtual arm.

Every fault-injection test ends in the safe state (damping: kp = 0, raised kd,
reaching the motors), with the reason logged, and with no joint beyond its
limits (sampled from the physics throughout).
"""

from __future__ import annotations

import logging
import os
import signal
import time

import numpy as np
import pytest

from drivers import safety
from drivers.arm import JOINT_MOTOR_IDS, ArxR5, ControlMode
from drivers.bus import BusStats
from drivers.damiao import MotorError, quantum
from drivers.errors import ConfigError, SafetyViolation, StartupError
from drivers.safety import FaultRule, Watchdog, WatchdogStatus
from drivers.virtual_arm import SendFailingBus, VirtualArm, VirtualArmConfig
from robots.arx_r5 import HOME_QPOS_RAD, JOINT_LOWER_RAD, JOINT_UPPER_RAD, JOINT_VMAX_RAD_S

from _driver_helpers import LIMIT_TOLERANCE_RAD, LimitMonitor, arm_config, wait_for

# -- unit tests of the rules ---------------------------------------------------------


def test_clamp_to_limits_rule():
    q = np.array([-10.0, 10.0, 0.0, 1.55, -1.6, np.pi])
    out = safety.clamp_to_limits(q, JOINT_LOWER_RAD, JOINT_UPPER_RAD)
    np.testing.assert_allclose(out, [JOINT_LOWER_RAD[0], JOINT_UPPER_RAD[1], 0.0, 1.55, -1.57, 2.0])


def test_limit_step_rule():
    out = safety.limit_step(np.zeros(3), np.array([1.0, -1.0, 0.001]), np.full(3, 0.01))
    np.testing.assert_allclose(out, [0.01, -0.01, 0.001])


def test_non_finite_rule():
    assert safety.is_finite_target(np.ones(7))
    assert not safety.is_finite_target(np.array([0.0, np.nan]))
    assert not safety.is_finite_target(np.array([np.inf, 0.0]))


def test_watchdog_rule():
    wd = Watchdog(hold_after_s=0.1, damp_after_s=0.5)
    assert wd.status(0.0) is WatchdogStatus.IDLE
    wd.feed(1.0)
    assert [wd.status(t) for t in (1.05, 1.2, 1.6)] == [WatchdogStatus.OK, WatchdogStatus.HOLD, WatchdogStatus.DAMP]
    with pytest.raises(ConfigError):
        Watchdog(0.5, 0.1)


def test_stale_feedback_rule():
    assert safety.stale_motors({1: 9.99, 2: 9.0, 4: None}, now_s=10.0, max_age_s=0.05) == [2, 4]


def test_motor_error_rule():
    codes = {1: MotorError.ENABLED, 2: MotorError.OVER_CURRENT, 4: MotorError.DISABLED}
    assert safety.faulted_motors(codes) == {2: MotorError.OVER_CURRENT, 4: MotorError.DISABLED}
    assert safety.faulted_motors(codes, expect_enabled=False) == {2: MotorError.OVER_CURRENT}


def test_over_current_rule_needs_consecutive_cycles():
    counter = safety.OverCurrentCounter({1: 10.0}, cycles=3)
    assert counter.update({1: 11.0}) == [] and counter.update({1: -11.0}) == []
    assert counter.update({1: 5.0}) == []  # a dip resets the count
    assert [counter.update({1: 12.0}) for _ in range(3)] == [[], [], [1]]


def test_bus_rule():
    base = dict(rx_frames=0, tx_frames=0, rx_rate_hz=0, tx_rate_hz=0, decode_errors=0, error_frames=0,
                foreign_frames=0, receive_alive=True, last_error="x")
    assert safety.bus_fault(BusStats(send_errors=0, bus_off=False, **base), 0) is None
    assert "bus-off" in safety.bus_fault(BusStats(send_errors=0, bus_off=True, **base), 0)
    assert "send failed" in safety.bus_fault(BusStats(send_errors=3, bus_off=False, **base), 1)


def test_far_from_command_rule():
    assert safety.joints_far_from_command(np.array([0.0, 0.25, 0.1]), np.zeros(3), 0.2) == [1]
    assert safety.joints_far_from_command(np.array([np.nan]), np.zeros(1), 0.2) == [0]


def test_signal_rule_calls_back_and_restores_handlers():
    seen = []
    previous = signal.getsignal(signal.SIGTERM)
    with safety.SignalStop(seen.append) as stop:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.01)
    assert seen == ["SIGTERM"] and stop.received == "SIGTERM"
    assert signal.getsignal(signal.SIGTERM) is previous


# -- fault injection on the virtual arm ----------------------------------------------


def assert_safe_state(arm: ArxR5, sim: VirtualArm, rule: FaultRule, caplog, skip_motors=()) -> None:
    """Damping latched for ``rule``, damping frames reach the motors, reason logged."""
    assert wait_for(lambda: arm.fault is not None), "no fault latched"
    assert arm.fault.rule is rule, arm.fault
    assert arm.mode is ControlMode.DAMPING
    kd_damp = arm.config.damping_kd

    def damping_reaches_motors() -> bool:
        cmds = sim.last_commands()
        return all(
            cmds[m].kp == 0.0 and cmds[m].kd >= 0.99 * kd_damp[i] - 0.01
            for i, m in enumerate(JOINT_MOTOR_IDS)
            if m not in skip_motors
        )

    assert wait_for(damping_reaches_motors), sim.last_commands()
    assert f"arm -> damping ({rule.value})" in caplog.text
    assert arm.fault.message in caplog.text
    with pytest.raises(SafetyViolation, match="damping after a fault"):
        arm.set_target(HOME_QPOS_RAD)


def finish(arm: ArxR5, sim: VirtualArm, limits: LimitMonitor) -> None:
    """Shut down (damping, then disable) and check no joint went beyond its limits."""
    arm.close()
    assert wait_for(lambda: not any(sim.motor_enabled().values()))
    assert limits.stop() <= LIMIT_TOLERANCE_RAD, f"joint{limits.worst_joint} {limits.worst_violation_rad:.4f} rad"
    assert limits.samples > 10


def stream(arm: ArxR5, q: np.ndarray, seconds: float, gripper_width_m: float | None = None) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        arm.set_target(q, gripper_width_m)
        time.sleep(0.02)


def test_targets_beyond_limits_are_clamped(arm, sim, limits, caplog):
    q = HOME_QPOS_RAD.copy()
    q[4] = 3.0  # joint5 upper limit 1.57
    q[1] = -1.0  # joint2 lower limit -0.05
    # Approach the limits slowly, as a careful bring-up would; the full 5 rad/s is not what this rule is about.
    arm.set_speed_limit(1.5)
    deadline = time.monotonic() + 6.0  # about 1.1 s normally; generous for a loaded, shared machine
    while time.monotonic() < deadline and abs(sim.last_commands()[6].position_rad - JOINT_UPPER_RAD[4]) > 1e-3:
        arm.set_target(q)
        time.sleep(0.02)
    stream(arm, q, 0.2)
    assert "target clamped to joint limits" in caplog.text and "joint5 3.000 -> 1.570" in caplog.text
    p_joint5 = [c.position_rad for _, c in sim.command_history(6)]
    p_joint2 = [c.position_rad for _, c in sim.command_history(2)]
    # The commands went right up to the limits and not beyond.
    assert max(p_joint5) == pytest.approx(JOINT_UPPER_RAD[4], abs=1e-3)
    assert min(p_joint2) == pytest.approx(JOINT_LOWER_RAD[1], abs=1e-3)
    assert arm.state().q_rad[4] > 1.3
    finish(arm, sim, limits)


def test_command_step_is_limited_to_vmax_dt(arm, sim, limits):
    start = arm.state().q_rad
    goal = start.copy()
    goal[0] += 1.0
    stream(arm, goal, 0.6)
    history = sim.command_history(1)
    p = np.array([c.position_rad for _, c in history])
    max_step = JOINT_VMAX_RAD_S[0] * arm.config.period_s + 2 * quantum(-12.5, 12.5, 16)
    assert np.max(np.abs(np.diff(p))) <= max_step
    assert p[-1] == pytest.approx(goal[0], abs=1e-3)  # it does get there, at vmax
    finish(arm, sim, limits)


def test_non_finite_target_is_rejected_and_held(arm, sim, limits, caplog):
    stream(arm, HOME_QPOS_RAD, 0.2)
    before = sim.joint_positions()
    bad = HOME_QPOS_RAD.copy()
    bad[2] = np.nan
    assert arm.set_target(bad) is False
    assert arm.set_target(HOME_QPOS_RAD, gripper_width_m=float("inf")) is False
    assert "rejected non-finite target" in caplog.text
    time.sleep(0.05)
    np.testing.assert_allclose(sim.joint_positions(), before, atol=0.02)  # held
    assert arm.fault is None  # two in a row are tolerated (max_rejected_targets = 3) ...
    assert arm.set_target(HOME_QPOS_RAD) is True  # ... and a valid target resets the count
    assert arm.set_target(bad) is False and arm.set_target(bad) is False
    assert arm.fault is None
    assert arm.set_target(bad) is False  # the third in a row is a fault
    assert_safe_state(arm, sim, FaultRule.INVALID_TARGET, caplog)
    assert "3 non-finite targets in a row (limit 3)" in arm.fault.message
    assert arm.rejected_targets == 5
    finish(arm, sim, limits)


def test_a_non_finite_target_before_the_first_valid_one_is_a_fault(arm, sim, limits, caplog):
    assert arm.set_target(np.full(6, np.nan)) is False
    assert_safe_state(arm, sim, FaultRule.INVALID_TARGET, caplog)
    assert "before the first valid one" in arm.fault.message
    finish(arm, sim, limits)


def test_invalid_target_counter_rule():
    counter = safety.InvalidTargetCounter(max_in_a_row=2)
    assert counter.reject() == "non-finite target before the first valid one"
    counter = safety.InvalidTargetCounter(max_in_a_row=2)
    counter.accept()
    assert counter.reject() is None
    counter.accept()
    assert counter.reject() is None
    assert counter.reject() == "2 non-finite targets in a row (limit 2)"
    with pytest.raises(ConfigError):
        safety.InvalidTargetCounter(0)


def test_watchdog_holds_then_damps(arm, sim, limits, caplog):
    t0 = time.monotonic()
    while time.monotonic() - t0 < 0.4:
        # Stamped before the call: a sleep that oversleeps on a loaded machine must not shift the window below.
        last_target_s = time.monotonic()
        arm.set_target(HOME_QPOS_RAD + np.array([0.3 * np.sin(8 * (last_target_s - t0)), 0, 0, 0, 0, 0]))
        time.sleep(0.01)
    assert wait_for(lambda: "holding position" in caplog.text, 0.5)
    assert arm.fault is None  # hold first ...
    assert_safe_state(arm, sim, FaultRule.WATCHDOG, caplog)  # ... then damping
    # While holding (between hold and damp), the command did not move and kp stayed up.
    cfg = arm.config
    held = [c for t, c in sim.command_history(1) if last_target_s + cfg.watchdog_hold_s + 0.03 < t < last_target_s + cfg.watchdog_damp_s - 0.03]
    assert held and all(c.kp > 0 for c in held)
    assert np.ptp([c.position_rad for c in held]) <= 2 * quantum(-12.5, 12.5, 16)
    finish(arm, sim, limits)


def test_stale_feedback_leads_to_damping(arm, sim, limits, caplog):
    stream(arm, HOME_QPOS_RAD, 0.1)
    sim.drop_feedback([4])  # joint3 stops answering
    assert_safe_state(arm, sim, FaultRule.STALE_FEEDBACK, caplog)
    assert arm.fault.motor_ids == (4,) and "4 (joint3)" in arm.fault.message
    finish(arm, sim, limits)


def test_delayed_feedback_leads_to_damping(arm, sim, limits, caplog):
    stream(arm, HOME_QPOS_RAD, 0.1)
    sim.delay_feedback(2 * arm.config.feedback_timeout_s)
    assert_safe_state(arm, sim, FaultRule.STALE_FEEDBACK, caplog)
    sim.delay_feedback(0.0)
    finish(arm, sim, limits)


def test_motor_error_code_leads_to_damping_and_report(arm, sim, limits, caplog):
    stream(arm, HOME_QPOS_RAD, 0.1)
    sim.inject_error(5, MotorError.OVER_VOLTAGE)
    assert_safe_state(arm, sim, FaultRule.MOTOR_ERROR, caplog, skip_motors=(5,))
    assert "5 (joint4): OVER_VOLTAGE" in arm.fault.message
    assert arm.state().motor_errors[5] is MotorError.OVER_VOLTAGE
    finish(arm, sim, limits)


def test_over_current_for_n_cycles_leads_to_damping(arm, sim, limits, caplog):
    stream(arm, HOME_QPOS_RAD, 0.1)
    limit = arm.config.overcurrent_fraction * 28.0  # joint2: DM-J4340, frame T max 28 N m
    sim.override_torque_reading(2, limit + 0.5)
    t0 = time.monotonic()
    assert_safe_state(arm, sim, FaultRule.OVER_CURRENT, caplog)
    # It took at least N cycles (N * 2 ms) to trip.
    assert arm.fault.stamp_s - t0 >= (arm.config.overcurrent_cycles - 1) * arm.config.period_s
    assert "2 (joint2)" in arm.fault.message
    sim.override_torque_reading(2, None)
    finish(arm, sim, limits)


def test_send_errors_lead_to_damping_with_clear_message(sim, channel, gravity_model, caplog):
    buses = []

    def factory():
        buses.append(SendFailingBus(channel))
        return buses[-1]

    arm = ArxR5(arm_config(channel), gravity_model=gravity_model, bus_factory=factory)
    arm.start()
    limits = LimitMonitor(sim)
    stream(arm, HOME_QPOS_RAD, 0.1)
    buses[0].fail_sends.set()
    assert wait_for(lambda: arm.fault is not None)
    assert "CAN send" in arm.fault.message and "transmit buffer full" in arm.fault.message
    buses[0].fail_sends.clear()  # the link recovers: the latched damping frames now reach the motors
    assert_safe_state(arm, sim, FaultRule.BUS, caplog)
    finish(arm, sim, limits)


def test_bus_off_leads_to_damping(arm, sim, limits, caplog):
    stream(arm, HOME_QPOS_RAD, 0.1)
    sim.inject_bus_off()
    assert_safe_state(arm, sim, FaultRule.BUS, caplog)
    assert "bus-off" in arm.fault.message and arm.bus.stats().bus_off
    finish(arm, sim, limits)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_leads_to_damping_then_disable(arm, sim, limits, caplog, sig):
    caplog.set_level(logging.INFO, logger="drivers.arm")
    stream(arm, HOME_QPOS_RAD, 0.1)
    with safety.SignalStop(lambda name: arm.request_stop(f"{name} received")):
        os.kill(os.getpid(), sig)
        assert_safe_state(arm, sim, FaultRule.SIGNAL, caplog)
    assert signal.Signals(sig).name in arm.fault.message
    finish(arm, sim, limits)
    assert "shutdown: damping" in caplog.text


def test_reading_far_outside_limits_leads_to_damping(arm, sim, caplog):
    stream(arm, HOME_QPOS_RAD, 0.1)
    q = sim.joint_positions()
    q[4] = JOINT_UPPER_RAD[4] + 0.3  # e.g. a slipped encoder: joint5 reads beyond its range
    sim.set_joint_positions(q)
    assert_safe_state(arm, sim, FaultRule.POSITION_LIMIT, caplog)
    assert "joint5" in arm.fault.message
    # No command ever left the limits, even though the reading did.
    p = [c.position_rad for _, c in sim.command_history(6)]
    assert max(p) <= JOINT_UPPER_RAD[4] + 1e-3


def test_gain_ramp_refused_when_a_joint_sags_too_far(channel, gravity_model, caplog):
    # Without gravity feed-forward the arm sags while kp ramps up slowly: the ramp must stop.
    with VirtualArm(VirtualArmConfig(channel=channel)) as sim:
        limits = LimitMonitor(sim)
        arm = ArxR5(arm_config(channel, gravity_ff=False, gain_ramp_s=2.0))
        with pytest.raises(StartupError, match="more than 0.2 rad from command"):
            arm.start()
        assert arm.mode is ControlMode.STOPPED
        assert wait_for(lambda: not any(sim.motor_enabled().values()))
        assert limits.stop() <= LIMIT_TOLERANCE_RAD, f"joint{limits.worst_joint} {limits.worst_violation_rad:.4f} rad"
    assert "arm -> damping (command_error)" in caplog.text


def test_fault_logging_goes_through_the_driver_logger(arm, sim, caplog):
    caplog.set_level(logging.ERROR, logger="drivers.arm")
    arm.request_damping("operator pressed stop")
    assert_safe_state(arm, sim, FaultRule.REQUESTED, caplog)


# -- feedback plausibility -----------------------------------------------------------


def test_position_jump_rule_allows_vmax_dt_with_margin():
    detector = safety.PositionJumpDetector({2: 8.0}, period_s=0.002, margin=2.0)
    assert detector.allowed_step_rad(2, 0.002) == pytest.approx(2.0 * 8.0 * 0.004)
    assert detector.update({2: (1, 0.0, 10.000)}) == {}  # first reading: nothing to compare
    assert detector.update({2: (2, 0.06, 10.002)}) == {}  # 0.06 rad <= 0.064 rad
    assert detector.update({2: (2, 5.0, 10.002)}) == {}  # same frame (count) again: not a new reading
    jumped = detector.update({2: (3, 0.2, 10.004)})  # 0.14 rad in 2 ms: 35 rad/s against VMAX 8
    assert set(jumped) == {2} and jumped[2][0] == pytest.approx(0.14)
    assert detector.update({2: (4, 0.7, 10.054)}) == {}  # 0.5 rad over 50 ms (10 rad/s) is within 2 x VMAX
    with pytest.raises(ConfigError):
        safety.PositionJumpDetector({2: 8.0}, period_s=0.002, margin=0.5)


def test_temperature_rule_warns_once_then_damps():
    monitor = safety.TemperatureMonitor(warn_c=65.0, damp_c=75.0)
    assert monitor.update({1: (40, 35)}) == ({}, {})
    assert monitor.update({1: (40, 66)}) == ({1: 66}, {})  # rotor over the warning line: reported once
    assert monitor.update({1: (41, 67)}) == ({}, {})
    assert monitor.update({1: (75, 60)}) == ({}, {1: 75})  # MOS at the damping line
    monitor.update({1: (40, 40)})  # cooled down: warns again next time
    assert monitor.update({1: (70, 40)})[0] == {1: 70}
    with pytest.raises(ConfigError):
        safety.TemperatureMonitor(warn_c=80.0, damp_c=70.0)


def test_temperature_damping_line_must_stay_below_the_motors_own_protection():
    with pytest.raises(ConfigError, match="temp_damp_c < 80.0"):
        arm_config("x", temp_damp_c=85.0)


def test_a_position_reading_that_jumps_inside_the_limits_leads_to_damping(arm, sim, limits, caplog):
    stream(arm, HOME_QPOS_RAD, 0.1)
    sim.override_position_reading([1], 2.5)  # joint1 "moves" 2.5 rad in one reading, still inside its limits
    assert_safe_state(arm, sim, FaultRule.POSITION_JUMP, caplog, skip_motors=(1,))
    assert arm.fault.motor_ids == (1,) and "1 (joint1): 2.50" in arm.fault.message
    assert abs(sim.joint_positions()[0]) < 0.05  # the joint itself never moved
    sim.override_position_reading([1], None)
    finish(arm, sim, limits)


def test_a_hot_motor_is_warned_about_then_damped(arm, sim, limits, caplog):
    stream(arm, HOME_QPOS_RAD, 0.1)
    sim.set_temperature([4], mos_c=50, rotor_c=68)  # over the 65 deg C warning line
    stream(arm, HOME_QPOS_RAD, 0.1)
    assert "motor 4 (joint3) at 68 deg C (MOS 50, rotor 68): above the warning line 65" in caplog.text
    assert arm.fault is None
    sim.set_temperature([4], mos_c=150, rotor_c=70)  # 150 deg C without an error code
    assert_safe_state(arm, sim, FaultRule.TEMPERATURE, caplog)
    assert arm.fault.motor_ids == (4,) and "4 (joint3): MOS 150 / rotor 70 deg C" in arm.fault.message
    finish(arm, sim, limits)


def test_soft_limit_torque_pulls_back_only_past_the_soft_limits():
    from drivers.safety import soft_limit_torque

    lower, upper, k = np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 1.0]), np.array([20.0, 20.0, 5.0])
    torque = soft_limit_torque(np.array([0.5, 1.1, -1.2]), lower, upper, k)
    np.testing.assert_allclose(torque, [0.0, -2.0, 1.0])  # zero inside, a spring toward the limit outside


def test_gain_ramp_scale_stays_in_zero_to_one():
    # A control cycle whose clock was read just before start() began the ramp must not get a negative gain
    # (it once encoded kp -1.1 and killed the control thread on a slow machine).
    assert safety.gain_ramp_scale(now_s=9.999, ramp_start_s=10.0, ramp_s=0.1) == 0.0
    assert safety.gain_ramp_scale(now_s=10.05, ramp_start_s=10.0, ramp_s=0.1) == pytest.approx(0.5)
    assert safety.gain_ramp_scale(now_s=11.0, ramp_start_s=10.0, ramp_s=0.1) == 1.0
    assert safety.gain_ramp_scale(now_s=10.0, ramp_start_s=10.0, ramp_s=0.0) == 1.0
