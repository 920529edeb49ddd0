"""The virtual arm as a set of motors: protocol answers, MIT law, communication timeout, cameras, task scene."""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers.damiao import REGISTER_ARBITRATION_ID, MotorError, SpecialCommand, encode_mit, encode_refresh, encode_special
from drivers.virtual_arm import GRIPPER_RAD_PER_M, VirtualArm, VirtualArmConfig

from _driver_helpers import J4310, wait_for



def fresh_feedback(bus, motor_id):
    sent_s = time.monotonic()
    bus.send(REGISTER_ARBITRATION_ID, encode_refresh(motor_id))
    return bus.wait_for_feedback([motor_id], newer_than_s=sent_s, timeout_s=1.0)[motor_id].feedback


def test_special_frames_are_answered(fast_timeout_sim, raw_bus):
    sim, bus = fast_timeout_sim, raw_bus
    bus.send(5, encode_special(SpecialCommand.ENABLE))
    assert wait_for(lambda: bus.latest(5) is not None and bus.latest(5).feedback.error_code is MotorError.ENABLED)
    assert sim.motor_enabled()[5]
    bus.send(5, encode_special(SpecialCommand.DISABLE))
    assert wait_for(lambda: bus.latest(5).feedback.error_code is MotorError.DISABLED)
    bus.send(6, encode_special(SpecialCommand.SET_ZERO))
    time.sleep(0.02)
    assert fresh_feedback(bus, 6).position_rad == pytest.approx(0.0, abs=2e-3)


def test_motor_times_out_without_commands_and_clear_error_recovers(fast_timeout_sim, raw_bus):
    sim, bus = fast_timeout_sim, raw_bus
    bus.send(5, encode_special(SpecialCommand.ENABLE))
    bus.send(5, encode_mit(0.0, 0.0, 0.0, 1.0, 0.0, J4310))
    assert wait_for(lambda: sim.motor_errors()[5] is MotorError.LOST_COMMUNICATION, timeout_s=1.0)
    assert not sim.motor_enabled()[5]  # output off
    assert fresh_feedback(bus, 5).error_code is MotorError.LOST_COMMUNICATION
    bus.send(5, encode_special(SpecialCommand.CLEAR_ERROR))
    assert wait_for(lambda: sim.motor_errors()[5] is MotorError.DISABLED)


def test_mit_law_torque_is_what_the_motor_reports(channel, raw_bus):
    # A joint5 (z axis, no gravity load at home) command: kp (p - q) + kd (v - dq) + t_ff.
    with VirtualArm(VirtualArmConfig(channel=channel, comm_timeout_s=0.0)) as sim:
        bus = raw_bus
        bus.send(6, encode_special(SpecialCommand.ENABLE))
        q = fresh_feedback(bus, 6).position_rad
        bus.send(6, encode_mit(q + 0.1, 0.0, 8.0, 0.0, 0.5, J4310))
        time.sleep(0.01)
        fb = fresh_feedback(bus, 6)
        expected = 8.0 * (q + 0.1 - fb.position_rad) + 0.5
        assert fb.torque_nm == pytest.approx(expected, abs=0.05)
        # The physics responds: the joint moves toward the commanded position.
        time.sleep(0.3)
        assert sim.joint_positions()[4] > q + 0.03


def test_gripper_transmission_maps_torque_to_tendon_force(channel, raw_bus):
    with VirtualArm(VirtualArmConfig(channel=channel, comm_timeout_s=0.0)) as sim:
        bus = raw_bus
        bus.send(8, encode_special(SpecialCommand.ENABLE))
        width = sim.gripper_width()
        target_rad = (width - 0.03) * GRIPPER_RAD_PER_M
        bus.send(8, encode_mit(target_rad, 0.0, 5.0, 0.2, 0.0, J4310))
        assert wait_for(lambda: abs(sim.gripper_width() - (width - 0.03)) < 2e-3, timeout_s=2.0)


def test_dropped_commands_never_reach_the_motor(fast_timeout_sim, raw_bus):
    sim, bus = fast_timeout_sim, raw_bus
    sim.drop_commands([1])
    bus.send(1, encode_special(SpecialCommand.ENABLE))
    time.sleep(0.05)
    assert not sim.motor_enabled()[1] and bus.latest(1) is None


def test_garbage_sent_to_the_motors_is_ignored(fast_timeout_sim, raw_bus):
    sim, bus = fast_timeout_sim, raw_bus
    for length in range(8):
        bus.send(2, bytes(length))
    bus.send(REGISTER_ARBITRATION_ID, bytes([2, 0, 0x99, 0, 0, 0, 0, 0]))
    time.sleep(0.05)
    assert sim.stats().undecodable_frames == 9  # 8 short MIT frames + 1 unknown register op
    assert sim.stats().frames_tx == 0  # none of them is answered
    assert fresh_feedback(bus, 2).error_code is MotorError.DISABLED  # still answering


def test_bare_scene_renders_the_front_camera(fast_timeout_sim):
    image = fast_timeout_sim.render("front", 48, 64)
    assert image.shape == (48, 64, 3) and image.dtype == np.uint8
    assert image.std() > 5  # not a blank frame
    k, pose = fast_timeout_sim.camera_params("front", 48, 64)
    assert k.shape == (3, 3) and pose.shape == (4, 4)


def test_task_scene_is_the_envs_scene_with_real_gravity(channel):
    from meco_envs.scene import build_task_model

    with VirtualArm(VirtualArmConfig(channel=channel, task="stack", seed=3)) as sim:
        reference = build_task_model("stack")
        assert sim.model.nbody == reference.nbody and sim.model.ngeom == reference.ngeom
        assert float(reference.body_gravcomp.max()) == 1.0 and float(sim.model.body_gravcomp.max()) == 0.0
        state = sim.environment_state()
        assert state.shape == (24,) and np.all(state[2::8] > 0)  # per cube x y z qw qx qy qz edge: on the table
        assert sim.render("front", 32, 32).shape == (32, 32, 3)
        assert sim.task_metrics().is_success is False


def test_command_history_keeps_accepted_commands_in_order(fast_timeout_sim, raw_bus):
    sim, bus = fast_timeout_sim, raw_bus
    bus.send(5, encode_special(SpecialCommand.ENABLE))
    assert wait_for(lambda: sim.motor_enabled()[5])
    positions = [0.1 * k for k in range(5)]
    for p in positions:
        bus.send(5, encode_mit(p, 0.0, 0.0, 1.0, 0.0, J4310))
    assert wait_for(lambda: len(sim.command_history(5)) == len(positions))
    history = sim.command_history(5)
    assert [c.position_rad for _, c in history] == pytest.approx(positions, abs=J4310.p_max_rad * 2 / 65535)
    stamps = [t for t, _ in history]
    assert stamps == sorted(stamps)


def test_command_history_ring_drops_the_oldest_and_allocates_no_tracked_objects():
    import gc

    from drivers.damiao import MitCommand
    from drivers.virtual_arm.motors import _CommandHistory

    history = _CommandHistory(4)
    for k in range(6):
        history.append(float(k), MitCommand(k, 0.0, 1.0, 0.1, 0.0))
    assert [t for t, _ in history.items()] == [2.0, 3.0, 4.0, 5.0]
    assert [c.position_rad for _, c in history.items()] == [2.0, 3.0, 4.0, 5.0]
    # A deque of (time, command) tuples kept two GC-tracked objects per command alive; the oldest GC
    # generation then filled at 3500 commands/s and its collections stalled the process for ~30 ms.
    history = _CommandHistory(5000)
    commands = [MitCommand(0.1, 0.0, 1.0, 0.1, 0.0) for _ in range(2000)]
    gc.collect()
    gc.disable()
    try:
        before = len(gc.get_objects())
        for k, command in enumerate(commands):
            history.append(float(k), command)
        grown = len(gc.get_objects()) - before
    finally:
        gc.enable()
    assert grown < 50
