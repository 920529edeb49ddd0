"""Damiao register protocol: frame layouts, the virtual motors' read / write / save, and the driver's start-up checks."""

from __future__ import annotations

import struct
import time

import can
import numpy as np
import pytest

from drivers.arm import ALL_MOTOR_IDS, ArxR5, ControlMode
from drivers.damiao import (
    REGISTER_ARBITRATION_ID,
    CtrlMode,
    MotorError,
    MotorFeedback,
    Register,
    RegisterOp,
    SpecialCommand,
    encode_feedback,
    encode_mit,
    encode_register_request,
    encode_special,
    register_reply_of,
)
from drivers.errors import CodecError, RegisterError, StartupError
from drivers.motors import MitRanges
from drivers.virtual_arm import VirtualArm, VirtualArmConfig

from _driver_helpers import J4310, J4340, SIM_COMM_TIMEOUT_S, arm_config, wait_for



# -- codec ---------------------------------------------------------------------------


def test_request_layouts_are_the_damiao_ones():
    # [id_lo id_hi op rid value(4, LE)] on id 0x7FF, as the damiao-motor package builds them.
    assert encode_register_request(2, RegisterOp.READ, Register.CTRL_MODE) == bytes.fromhex("0200330a00000000")
    assert encode_register_request(2, RegisterOp.WRITE, Register.VMAX, 8.0) == b"\x02\x00\x55\x16" + struct.pack("<f", 8.0)
    assert encode_register_request(2, RegisterOp.WRITE, Register.TIMEOUT, 4000) == bytes.fromhex("020055"
                                                                                                    "09a00f0000")
    assert encode_register_request(0x102, RegisterOp.READ, 21)[:2] == b"\x02\x01"  # 11-bit ids: both bytes
    with pytest.raises(CodecError, match="uint32"):
        encode_register_request(2, RegisterOp.WRITE, Register.CTRL_MODE, 1.5)
    with pytest.raises(CodecError, match="needs a value"):
        encode_register_request(2, RegisterOp.WRITE, Register.TIMEOUT)


def test_a_register_reply_is_told_apart_from_a_feedback_frame():
    reply = register_reply_of(b"\x04\x00\x33\x16" + struct.pack("<f", 8.0), motor_id=4)
    assert reply is not None and reply.op is RegisterOp.READ and reply.rid == 22 and reply.value == 8.0
    _, feedback = encode_feedback(MotorFeedback(4, MotorError.ENABLED, 0.3, 0.1, 1.0, 35, 30), J4340)
    assert register_reply_of(feedback, motor_id=4) is None  # byte 0 carries the error nibble (1 = enabled)
    _, disabled = encode_feedback(MotorFeedback(4, MotorError.DISABLED, 0.3, 0.1, 1.0, 35, 30), J4340)
    assert register_reply_of(disabled, motor_id=4) is None  # byte 2 is p[7:0], not an op


# -- the virtual motors ----------------------------------------------------------------


@pytest.fixture
def sim(fast_timeout_sim):
    return fast_timeout_sim


@pytest.fixture
def bus(raw_bus):
    return raw_bus


def test_reads_are_answered_on_the_feedback_id_with_the_register_value(sim, channel):
    with can.Bus(interface="virtual", channel=channel) as raw:
        raw.send(can.Message(arbitration_id=REGISTER_ARBITRATION_ID, is_extended_id=False,
                             data=encode_register_request(4, RegisterOp.READ, Register.VMAX)))
        reply = raw.recv(timeout=1.0)
    assert reply.arbitration_id == 4 + 0x10  # motor 4's feedback id (MST_ID)
    assert bytes(reply.data) == b"\x04\x00\x33\x16" + struct.pack("<f", 8.0)  # DM-J4340 factory VMAX


def test_every_register_the_driver_needs_reads_back(sim, bus):
    read = {rid: bus.read_register(2, rid, 1.0) for rid in Register}
    assert read == {Register.OT_VALUE: 120.0, Register.MST_ID: 0x12, Register.ESC_ID: 2, Register.TIMEOUT: 1000,
                    Register.CTRL_MODE: 1, Register.PMAX: 12.5, Register.VMAX: 8.0, Register.TMAX: 28.0}
    assert bus.read_register(8, Register.VMAX, 1.0) == 30.0  # the gripper's DM-J4310


def test_an_unknown_register_gets_no_answer(sim, bus):
    with pytest.raises(RegisterError, match="did not answer a register read of rid 99"):
        bus.read_register(2, 99, 0.2)
    with pytest.raises(RegisterError):
        bus.write_register(2, 99, 1.0, 0.2)
    assert bus.read_register(2, Register.CTRL_MODE, 1.0) == 1  # and the motor still answers the rest


def test_a_write_is_echoed_and_the_timeout_follows_it(sim, bus):
    bus.write_register(5, Register.TIMEOUT, 8000, 1.0)  # 8000 x 50 us = 0.4 s (the power-on value is 0.05 s)
    assert sim.registers(5)[Register.TIMEOUT] == 8000 and bus.read_register(5, Register.TIMEOUT, 1.0) == 8000
    bus.send(5, encode_special(SpecialCommand.ENABLE))
    bus.send(5, encode_mit(0.0, 0.0, 0.0, 1.0, 0.0, J4310))
    t0 = time.monotonic()
    time.sleep(0.2)
    assert sim.motor_errors()[5] is MotorError.ENABLED  # 0.2 s without a command: still within 0.4 s
    assert wait_for(lambda: sim.motor_errors()[5] is MotorError.LOST_COMMUNICATION, timeout_s=2.0)
    assert time.monotonic() - t0 >= 0.4


def test_an_invalid_write_is_not_applied_and_not_echoed(sim, bus):
    with pytest.raises(RegisterError):
        bus.write_register(2, Register.CTRL_MODE, 7, 0.2)  # modes are 1..4
    assert sim.registers(2)[Register.CTRL_MODE] == 1


def test_save_keeps_registers_over_a_power_cycle_only_when_saved_while_disabled(sim, bus):
    bus.write_register(2, Register.VMAX, 10.0, 1.0)
    sim.power_cycle()
    assert bus.read_register(2, Register.VMAX, 1.0) == 8.0  # RAM only: lost
    bus.send(2, encode_special(SpecialCommand.ENABLE))
    assert wait_for(lambda: sim.motor_enabled()[2])
    bus.write_register(2, Register.VMAX, 10.0, 1.0)
    bus.send(REGISTER_ARBITRATION_ID, encode_register_request(2, RegisterOp.SAVE, 0x01))
    time.sleep(0.05)
    sim.power_cycle()
    assert bus.read_register(2, Register.VMAX, 1.0) == 8.0  # saved while enabled: ignored
    bus.write_register(2, Register.VMAX, 10.0, 1.0)
    bus.send(REGISTER_ARBITRATION_ID, encode_register_request(2, RegisterOp.SAVE, 0x01))
    time.sleep(0.05)
    sim.power_cycle()
    assert bus.read_register(2, Register.VMAX, 1.0) == 10.0  # saved while disabled: kept


def test_ranges_follow_the_registers(sim, bus):
    bus.write_register(2, Register.VMAX, 10.0, 1.0)
    bus.send(2, encode_special(SpecialCommand.ENABLE))
    assert wait_for(lambda: sim.motor_enabled()[2])
    bus.send(2, encode_mit(0.0, 8.0, 0.0, 0.0, 0.0, J4340))  # a client assuming VMAX 8 commands 8 rad/s ...
    assert wait_for(lambda: sim.last_commands()[2].velocity_rad_s != 0.0)
    assert sim.last_commands()[2].velocity_rad_s == pytest.approx(10.0, abs=0.01)  # ... the motor reads 10


def test_a_motor_outside_mit_mode_ignores_mit_frames(channel, bus):
    with VirtualArm(VirtualArmConfig(channel=channel, ctrl_mode_by_id={4: CtrlMode.POS_VEL})) as sim:
        bus.send(4, encode_special(SpecialCommand.ENABLE))
        assert wait_for(lambda: sim.motor_enabled()[4])
        bus.send(4, encode_mit(0.1, 0.0, 5.0, 0.5, 0.0, J4340))
        time.sleep(0.05)
        assert sim.command_history(4) == []
        assert bus.read_register(4, Register.CTRL_MODE, 1.0) == CtrlMode.POS_VEL


# -- the driver's start-up checks --------------------------------------------------------------


def test_start_refuses_a_motor_whose_vmax_differs(channel, gravity_model):
    config = VirtualArmConfig(channel=channel, comm_timeout_s=SIM_COMM_TIMEOUT_S,
                              range_overrides_by_id={2: MitRanges(12.5, 10.0, 28.0)})
    with VirtualArm(config) as sim:
        arm = ArxR5(arm_config(channel), gravity_model=gravity_model)
        with pytest.raises(StartupError, match=r"motor 2 \(joint2\): register VMAX \(22\) reads 10, expected 8 "):
            arm.start()
        assert not any(sim.motor_enabled().values()) and sim.stats().mit_frames == 0  # refused before any enable


def test_start_refuses_a_motor_outside_mit_mode(channel, gravity_model):
    config = VirtualArmConfig(channel=channel, comm_timeout_s=SIM_COMM_TIMEOUT_S, ctrl_mode_by_id={4: CtrlMode.VEL})
    with VirtualArm(config) as sim:
        arm = ArxR5(arm_config(channel), gravity_model=gravity_model)
        with pytest.raises(StartupError, match=r"motor 4 \(joint3\): register CTRL_MODE \(10\) reads 3 \(VEL\), "
                                               r"expected 1 \(MIT\)"):
            arm.start()
        assert not any(sim.motor_enabled().values())


def test_start_can_adopt_the_motors_ranges(channel, gravity_model):
    config = VirtualArmConfig(channel=channel, comm_timeout_s=SIM_COMM_TIMEOUT_S,
                              range_overrides_by_id={2: MitRanges(12.5, 10.0, 28.0)})
    with VirtualArm(config) as sim:
        with ArxR5(arm_config(channel, adopt_register_ranges=True), gravity_model=gravity_model) as arm:
            assert arm.mode is ControlMode.ACTIVE and arm.ranges[2].v_max_rad_s == 10.0
            assert arm.fault is None and set(arm.state().motor_errors.values()) == {MotorError.ENABLED}
            # Feedback still decodes to the physics (loose: the arm may still settle from the start-up on a
            # loaded machine); the velocity scaling itself is checked in test_ranges_follow_the_registers.
            np.testing.assert_allclose(arm.state().q_rad, sim.joint_positions(), atol=0.03)


def test_start_writes_the_communication_timeout_and_reads_it_back(channel, gravity_model):
    with VirtualArm(VirtualArmConfig(channel=channel, comm_timeout_s=0.05)) as sim:
        with ArxR5(arm_config(channel, motor_comm_timeout_s=0.75), gravity_model=gravity_model):
            assert {sim.registers(m)[Register.TIMEOUT] for m in ALL_MOTOR_IDS} == {15000}  # 0.75 s / 50 us
            time.sleep(0.1)  # longer than the 0.05 s power-on timeout: the written one holds
            assert set(sim.motor_errors().values()) == {MotorError.ENABLED}


def test_start_refuses_a_motor_whose_own_over_temperature_line_is_below_the_drivers(channel, gravity_model):
    # The maker's table allows OT_Value >= 80 deg C, above any valid temp_damp_c; a motor that reports less
    # (firmware outside the table) would cut out before the driver damps.
    with VirtualArm(VirtualArmConfig(channel=channel, comm_timeout_s=SIM_COMM_TIMEOUT_S, ot_value_c=70.0)) as sim:
        arm = ArxR5(arm_config(channel), gravity_model=gravity_model)
        with pytest.raises(StartupError, match=r"motor 1 \(joint1\): register OT_VALUE \(2\) reads 70 deg C"):
            arm.start()
        assert not any(sim.motor_enabled().values())


def test_the_written_timeout_is_checked_in_the_config():
    from drivers.errors import ConfigError

    with pytest.raises(ConfigError, match="motor_comm_timeout_s must be in"):
        arm_config("x", motor_comm_timeout_s=0.0)
    assert arm_config("x", motor_comm_timeout_s=None).motor_comm_timeout_s is None
