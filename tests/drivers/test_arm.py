"""ArxR5 driver on the virtual arm: start-up handshake and refusals, closed-loop tracking, gripper, dry run, shutdown."""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest

from drivers.arm import ALL_MOTOR_IDS, ArxR5, ControlMode
from drivers.damiao import MotorError
from drivers.errors import NotConnected, SafetyViolation, StartupError, TargetError
from drivers.virtual_arm import VirtualArm, VirtualArmConfig
from robots.arx_r5 import GRIPPER_STROKE_M, HOME_QPOS_RAD

from _driver_helpers import SIM_COMM_TIMEOUT_S, arm_config, wait_for


def test_start_enables_every_motor_and_reads_state(arm, sim):
    assert arm.mode is ControlMode.ACTIVE and arm.fault is None
    assert all(sim.motor_enabled().values())
    # The arm may still settle from the gain ramp: the reading must agree with the physics once it has.
    assert wait_for(lambda: np.allclose(arm.state().q_rad, sim.joint_positions(), atol=2e-3))
    state = arm.state()
    assert state.gripper_width_m == pytest.approx(sim.gripper_width(), abs=1e-3)
    assert set(state.motor_errors.values()) == {MotorError.ENABLED}
    obs = arm.agent_pos()
    assert obs.dtype == np.float32 and obs.shape == (7,)


def test_start_refuses_when_every_position_reads_zero(channel, gravity_model):
    with VirtualArm(VirtualArmConfig(channel=channel, comm_timeout_s=SIM_COMM_TIMEOUT_S)) as sim:
        sim.override_position_reading(None, 0.0)  # encoders report nothing but zeros
        arm = ArxR5(arm_config(channel), gravity_model=gravity_model)
        with pytest.raises(StartupError, match="every motor position reads 0"):
            arm.start()
        assert wait_for(lambda: not any(sim.motor_enabled().values()))  # left disabled
        # Damped before the disable, without stiffness or feed-forward computed from readings it refused.
        commands = [c for m in ALL_MOTOR_IDS for _, c in sim.command_history(m)]
        assert commands and all(c.kp == 0.0 and c.torque_nm == pytest.approx(0.0, abs=0.01) for c in commands)


def test_start_refuses_a_motor_in_fault(channel, gravity_model):
    with VirtualArm(VirtualArmConfig(channel=channel, comm_timeout_s=SIM_COMM_TIMEOUT_S)) as sim:
        sim.inject_error(4, MotorError.ROTOR_OVER_TEMPERATURE)  # persists through clear-error
        arm = ArxR5(arm_config(channel, startup_timeout_s=0.3), gravity_model=gravity_model)
        with pytest.raises(StartupError, match=r"4 \(joint3\): ROTOR_OVER_TEMPERATURE"):
            arm.start()
        assert wait_for(lambda: not any(sim.motor_enabled().values()))


def test_start_clears_a_stale_lost_communication_error(channel, gravity_model):
    with VirtualArm(VirtualArmConfig(channel=channel, comm_timeout_s=SIM_COMM_TIMEOUT_S)) as sim:
        sim.inject_error(2, MotorError.LOST_COMMUNICATION, persistent=False)  # left over from a previous run
        with ArxR5(arm_config(channel), gravity_model=gravity_model) as arm:
            assert arm.mode is ControlMode.ACTIVE


def test_start_names_the_motors_that_do_not_answer(channel, gravity_model):
    with VirtualArm(VirtualArmConfig(channel=channel, comm_timeout_s=SIM_COMM_TIMEOUT_S)) as sim:
        sim.drop_feedback([7, 8])
        arm = ArxR5(arm_config(channel, startup_timeout_s=0.3), gravity_model=gravity_model)
        with pytest.raises(NotConnected, match=r"7 \(joint6\), 8 \(gripper\) did not answer"):
            arm.start()


def test_missing_interface_is_a_clear_not_connected_error(gravity_model):
    arm = ArxR5(arm_config("x").__class__(bus=arm_config("x").bus.__class__(interface="no_such_interface")),
                gravity_model=gravity_model)
    with pytest.raises(NotConnected, match="cannot open CAN interface 'no_such_interface'"):
        arm.start()


def test_closed_loop_tracking_on_the_virtual_arm(arm, sim):
    """Track a 0.25 Hz sine on all six joints (peak 0.47 rad/s) streamed at 50 Hz.

    Stated tolerance, measured on the true physics state after 0.5 s:
    joints 1-3 within 0.06 rad, wrist joints 4-6 within 0.12 rad (their MJCF
    viscous damping of 5 N m s/rad against kp 30/20 costs ~0.08 rad of lag at this
    speed), RMS over all joints within 0.06 rad; and at rest, after 1 s at the
    last target, within 0.005 rad (gravity feed-forward leaves no sag).
    """
    amplitude = np.array([0.3, 0.25, 0.25, 0.3, 0.3, 0.3])
    t0 = time.monotonic()
    errors = []
    while (t := time.monotonic() - t0) < 2.5:
        q_ref = HOME_QPOS_RAD + amplitude * np.sin(2 * np.pi * 0.25 * t)
        arm.set_target(q_ref, gripper_width_m=0.04)
        if t > 0.5:
            errors.append(sim.joint_positions() - q_ref)
        time.sleep(0.02)
    errors = np.abs(np.array(errors))
    assert len(errors) > 50
    assert errors[:, :3].max() <= 0.06, errors.max(axis=0)
    assert errors[:, 3:].max() <= 0.12, errors.max(axis=0)
    assert np.sqrt(np.mean(errors**2)) <= 0.06
    for _ in range(50):  # keep the final target for 1 s
        arm.set_target(q_ref, gripper_width_m=0.04)
        time.sleep(0.02)
    np.testing.assert_allclose(sim.joint_positions(), q_ref, atol=0.005)
    assert arm.fault is None


def test_gravity_feed_forward_removes_the_sag(channel, gravity_model):
    sag = {}
    for ff in (True, False):
        with VirtualArm(VirtualArmConfig(channel=f"{channel}-{ff}", comm_timeout_s=SIM_COMM_TIMEOUT_S)) as sim:
            config = arm_config(f"{channel}-{ff}", gravity_ff=ff, gain_ramp_s=0.3)
            with ArxR5(config, gravity_model=gravity_model if ff else None) as arm:
                # Stream the home target until the arm has settled (0.5 s on an idle machine, longer when
                # the process gets a slice of a core), then read the steady sag.
                t0 = time.monotonic()
                while (elapsed := time.monotonic() - t0) < 0.5 or (
                    elapsed < 3.0 and np.abs(arm.state().dq_rad_s).max() > 0.01
                ):
                    arm.set_target(HOME_QPOS_RAD)
                    time.sleep(0.02)
                sag[ff] = np.abs(sim.joint_positions() - HOME_QPOS_RAD).max()
    assert sag[True] < 0.003
    # Without it, joint3 (5.4 N m of gravity at home against kp 70) sags by about 5.4 / 70 = 0.08 rad.
    assert sag[False] > 0.05


def test_gripper_width_maps_to_the_motor_and_back(arm, sim):
    for width in (0.02, 0.07):
        deadline = time.monotonic() + 6.0  # about 0.4 s normally; generous for a loaded, shared machine
        while time.monotonic() < deadline and abs(sim.gripper_width() - width) > 1e-3:
            arm.set_target(HOME_QPOS_RAD, gripper_width_m=width)
            time.sleep(0.02)
        for _ in range(5):
            arm.set_target(HOME_QPOS_RAD, gripper_width_m=width)
            time.sleep(0.02)
        assert sim.gripper_width() == pytest.approx(width, abs=2e-3)
        assert arm.state().gripper_width_m == pytest.approx(width, abs=2e-3)
    # Width 0.07 m is 0.07 / 0.088 * 5.03 = 4.001 rad at the motor.
    assert sim.last_commands()[8].position_rad == pytest.approx(0.07 / GRIPPER_STROKE_M * 5.03, abs=1e-3)


def test_gripper_target_is_clamped_to_the_stroke(arm, sim):
    for _ in range(30):
        arm.set_target(HOME_QPOS_RAD, gripper_width_m=0.5)
        time.sleep(0.02)
    assert max(c.position_rad for _, c in sim.command_history(8)) <= 5.03 + 1e-3


def test_target_shape_is_checked(arm):
    with pytest.raises(TargetError, match=r"shape \(6,\)"):
        arm.set_target(np.zeros(7))


def test_move_to_reaches_the_goal_slowly(arm, sim):
    goal = HOME_QPOS_RAD + np.array([0.3, 0.0, 0.1, 0.0, -0.2, 0.0])
    t0 = time.monotonic()
    error = arm.move_to(goal, speed_rad_s=1.0, tolerance_rad=0.02, timeout_s=5.0)
    assert error <= 0.02 and time.monotonic() - t0 >= 0.3 / 1.0
    velocities = np.diff([c.position_rad for _, c in sim.command_history(1)])
    assert np.abs(velocities).max() <= 1.0 * arm.config.period_s + 1e-3


def test_dry_run_never_enables_or_commands(channel, sim, gravity_model):
    with ArxR5(arm_config(channel, send_torque=False), gravity_model=gravity_model) as arm:
        assert arm.mode is ControlMode.MONITOR
        # Unpowered, the arm slumps under gravity; compare reading and physics once it rests.
        assert wait_for(lambda: np.abs(arm.state().dq_rad_s).max() < 0.05, timeout_s=3.0)
        np.testing.assert_allclose(arm.state().q_rad, sim.joint_positions(), atol=0.01)
        with pytest.raises(SafetyViolation, match="dry run"):
            arm.set_target(HOME_QPOS_RAD)
    assert not any(sim.motor_enabled().values())
    assert sim.stats().mit_frames == 0


def test_shutdown_damps_for_the_configured_time_then_disables(channel, sim, gravity_model, caplog):
    caplog.set_level(logging.INFO, logger="drivers.arm")
    arm = ArxR5(arm_config(channel, shutdown_damping_s=0.3), gravity_model=gravity_model)
    arm.start()
    for _ in range(10):
        arm.set_target(HOME_QPOS_RAD)
        time.sleep(0.02)
    t_close = time.monotonic()
    arm.close()
    assert time.monotonic() - t_close >= 0.3
    assert wait_for(lambda: not any(sim.motor_enabled().values()))
    history = sim.command_history(2)
    during = [c for t, c in history if t > t_close + 0.05]
    assert during and all(c.kp == 0.0 for c in during)  # damping throughout the shutdown
    assert "shutdown: damping for 0.3 s, then disable" in caplog.text
    arm.close()  # idempotent
    with pytest.raises(NotConnected):
        arm.set_target(HOME_QPOS_RAD)


def test_every_frame_is_answered_and_received(arm, sim):
    time.sleep(0.5)
    stats = arm.loop_stats()
    assert stats.cycles > 100
    # Every frame the driver sends is answered by the motor it addresses ...
    assert wait_for(lambda: sim.stats().frames_tx >= sim.stats().frames_rx - 7)
    # ... and every answer reaches the driver (up to the frames in flight).
    assert wait_for(lambda: arm.bus.stats().rx_frames >= sim.stats().frames_tx - 14)
    assert arm.bus.stats().decode_errors == 0
    assert set(arm.bus.snapshot()) == set(ALL_MOTOR_IDS)
    # Late answers (a cycle starting before the previous cycle's replies arrived) happen when this
    # shared machine deschedules the process; benchmarks/bench_control_loop.py reports the rate.
    assert stats.missed_feedback_cycles < 0.5 * stats.cycles


def test_gripper_squeeze_on_an_object_is_capped_at_the_hold_torque(arm, sim):
    """Closing on an object stops the command the hold torque's worth of kp inside the fingers' angle."""
    open_rad = 0.08 / GRIPPER_STROKE_M * 5.03

    def gripper_command() -> float:
        return sim.last_commands()[8].position_rad

    def drive(width: float, seconds: float) -> None:
        for _ in range(int(seconds / 0.02)):
            arm.set_target(HOME_QPOS_RAD, gripper_width_m=width)
            time.sleep(0.02)

    def drive_until_open() -> bool:
        deadline = time.monotonic() + 6.0  # generous for a loaded, shared machine
        while time.monotonic() < deadline and abs(gripper_command() - open_rad) > 1e-3:
            drive(0.08, 0.02)
        return abs(gripper_command() - open_rad) <= 1e-3

    assert drive_until_open()
    # The fingers stop on an object at 2.0 rad. The reading slides there (0.04 rad per step): a jump in one
    # reading would be implausible (faster than the motor's VMAX) and trip the position-jump rule.
    for position_rad in np.linspace(open_rad, 2.0, 60):
        sim.override_position_reading([8], float(position_rad))
        arm.set_target(HOME_QPOS_RAD, gripper_width_m=0.08)
        time.sleep(0.004)
    drive(0.0, 0.5)
    hold_rad = 2.0 - 0.5 * 1.5 / arm.config.gripper_kp  # kp * (command - angle) = -0.75 N m
    assert gripper_command() == pytest.approx(hold_rad, abs=1e-3)
    assert arm.fault is None  # the over-current line (95 % of 1.5 N m) is never reached
    sim.override_position_reading([8], None)
    assert drive_until_open()  # opening is not held back


# -- gravity compensation (hand-guiding) -----------------------------------------------
LOADED = dict(feedback_timeout_s=0.6, motor_comm_timeout_s=1.5)  # this shared machine stalls for 100s of ms


def test_gravity_compensation_is_kp_zero_with_gravity_torque_and_no_target_watchdog(channel, gravity_model):
    with VirtualArm(VirtualArmConfig(channel=channel, comm_timeout_s=1.5)) as sim:
        with ArxR5(arm_config(channel, **LOADED), gravity_model=gravity_model) as arm:
            arm.enter_gravity_compensation()
            entered_s = time.monotonic()
            time.sleep(arm.config.watchdog_damp_s + 0.4)  # no targets for longer than the watchdog allows
            assert arm.mode is ControlMode.GRAVITY_COMP and arm.fault is None
            commands = [c for t, c in sim.command_history(2) if t > entered_s + 0.05]  # joint2
            assert commands and all(c.kp == 0.0 and c.kd == pytest.approx(0.3, abs=0.01) for c in commands)
            q = arm.state().q_rad
            assert commands[-1].torque_nm == pytest.approx(gravity_model(q)[1], abs=0.05)
            with pytest.raises(SafetyViolation, match="gravity compensation"):
                arm.set_target(q)
            arm.set_gripper_target(0.0)
            assert wait_for(lambda: sim.gripper_width() < 0.01, timeout_s=3.0)


def test_gravity_compensation_needs_an_active_arm_and_gripper_targets_need_it(channel, sim, gravity_model):
    with ArxR5(arm_config(channel, send_torque=False), gravity_model=gravity_model) as arm:
        with pytest.raises(SafetyViolation, match="needs mode active, the arm is monitor"):
            arm.enter_gravity_compensation()
    with ArxR5(arm_config(channel, **LOADED), gravity_model=gravity_model) as arm:
        with pytest.raises(SafetyViolation, match="needs gravity compensation"):
            arm.set_gripper_target(0.02)


def test_a_joint_past_its_soft_limit_is_pulled_back(channel, gravity_model):
    soft_upper = 2.618 - 0.05  # joint1's upper limit minus soft_limit_margin_rad
    start = (soft_upper + 0.04, *HOME_QPOS_RAD[1:])
    with VirtualArm(VirtualArmConfig(channel=channel, comm_timeout_s=1.5, initial_qpos_rad=start)) as sim:
        with ArxR5(arm_config(channel, **LOADED), gravity_model=gravity_model) as arm:
            arm.enter_gravity_compensation()
            entered_s = time.monotonic()
            # joint1 has no gravity load: left alone in gravity compensation it would stay put; the spring
            # (20 N m/rad x 0.04 rad = 0.8 N m) pushes it back inside the soft limit.
            assert wait_for(lambda: sim.joint_positions()[0] < soft_upper + 0.005, timeout_s=3.0)
            first = next(c for t, c in sim.command_history(1) if t > entered_s and c.kp == 0.0)
            assert first.torque_nm < -0.4
            assert arm.mode is ControlMode.GRAVITY_COMP


def test_a_reading_past_the_hard_limit_in_gravity_compensation_latches_damping(channel, gravity_model):
    with VirtualArm(VirtualArmConfig(channel=channel, comm_timeout_s=1.5)) as sim:
        with ArxR5(arm_config(channel, **LOADED), gravity_model=gravity_model) as arm:
            arm.enter_gravity_compensation()
            sim.override_position_reading([1], 2.618 + 0.15)  # past the limit + position_limit_margin_rad
            assert wait_for(lambda: arm.fault is not None)
            assert arm.fault.rule.value == "position_limit" and arm.mode is ControlMode.DAMPING
