"""SCHED_FIFO for the driver's threads: granted where allowed, a warning and normal scheduling where not."""

from __future__ import annotations

import logging
import os
import threading
from dataclasses import replace

import pytest

from _driver_helpers import arm_config
from drivers import realtime
from drivers.arm import ArxR5
from drivers.config import ArmConfig, BusConfig
from drivers.errors import ConfigError
from drivers.realtime import promote_current_thread, thread_policy
from drivers.virtual_arm import VirtualArm, VirtualArmConfig


def _can_use_fifo() -> bool:
    """Whether this process may raise a thread to SCHED_FIFO (tried in a throw-away thread)."""
    if not hasattr(os, "sched_setscheduler"):
        return False
    result = []

    def attempt() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            result.append(True)
        except OSError:
            result.append(False)

    thread = threading.Thread(target=attempt)
    thread.start()
    thread.join()
    return result[0]


needs_fifo = pytest.mark.skipif(not _can_use_fifo(), reason="this process may not use SCHED_FIFO")


def _in_thread(fn):
    out = {}
    thread = threading.Thread(target=lambda: out.update(value=fn(), policy=os.sched_getscheduler(0)))
    thread.start()
    thread.join()
    return out["value"], out["policy"]


@pytest.mark.parametrize("bad", [0, 100, -1, 1.5, True, "50"])
def test_bad_priorities_are_config_errors(bad):
    with pytest.raises(ConfigError, match="SCHED_FIFO"):
        ArmConfig(control_priority=bad)
    with pytest.raises(ConfigError, match="SCHED_FIFO"):
        BusConfig(receive_priority=bad)
    with pytest.raises(ConfigError, match="SCHED_FIFO"):
        VirtualArmConfig(realtime_priority=bad)


def test_none_leaves_the_thread_alone():
    granted, policy = _in_thread(lambda: promote_current_thread(None, "test"))
    assert granted is False
    assert policy == os.SCHED_OTHER


@needs_fifo
def test_granted_priority_applies_to_the_calling_thread_only():
    def promote():
        ok = promote_current_thread(7, "test")
        return ok, os.sched_getparam(0).sched_priority

    (granted, priority), policy = _in_thread(promote)
    assert granted is True and policy == os.SCHED_FIFO and priority == 7
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # the test's own thread is untouched


def test_refused_priority_warns_once_and_keeps_normal_scheduling(monkeypatch, caplog):
    def refuse(*_args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(realtime, "_warned", set())
    with caplog.at_level(logging.WARNING, logger="drivers.realtime"):
        first, policy = _in_thread(lambda: promote_current_thread(50, "refused role"))
        second, _ = _in_thread(lambda: promote_current_thread(50, "refused role"))
    assert first is False and second is False
    assert policy == os.SCHED_OTHER
    warnings = [r for r in caplog.records if "refused role" in r.getMessage()]
    assert len(warnings) == 1
    assert "Operation not permitted" in warnings[0].getMessage()


@needs_fifo
def test_driver_and_virtual_arm_threads_run_at_their_configured_priorities(channel, gravity_model):
    base = arm_config(channel)
    config = replace(base, control_priority=11, bus=replace(base.bus, receive_priority=12))
    with VirtualArm(VirtualArmConfig(channel=channel, realtime_priority=13)) as sim:
        with ArxR5(config, gravity_model=gravity_model) as arm:
            assert thread_policy(arm.control_thread) == "SCHED_FIFO 11"
            assert thread_policy(arm.bus.receive_thread) == "SCHED_FIFO 12"
            assert thread_policy(sim.motor_thread) == "SCHED_FIFO 13"
    assert thread_policy(arm.control_thread) == "not running"


def test_priority_none_runs_the_driver_threads_normally(channel, gravity_model):
    base = arm_config(channel)
    config = replace(base, control_priority=None, bus=replace(base.bus, receive_priority=None))
    with VirtualArm(VirtualArmConfig(channel=channel)) as sim:
        with ArxR5(config, gravity_model=gravity_model) as arm:
            assert thread_policy(arm.control_thread) == "SCHED_OTHER"
            assert thread_policy(arm.bus.receive_thread) == "SCHED_OTHER"
            assert thread_policy(sim.motor_thread) == "SCHED_OTHER"
