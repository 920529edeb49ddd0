"""`python -m drivers.record`: keys, episode layout, the emulated hand, and a recorded session end to end."""

from __future__ import annotations

import io
import os
import sys
import time
import uuid
from pathlib import Path

import mujoco
import numpy as np
import pytest

from drivers.errors import ConfigError, RecordError
from robot_loop.record import (
    Action,
    EpisodeControl,
    EpisodeWriter,
    Sample,
    ScriptedKeys,
    TerminalKeys,
    build_episode,
    main,
    parse_args,
    parse_keys,
    run_recording,
)
from drivers.sim_hand import HAND_BODY, ScriptedHand, distance_to_path
from drivers.virtual_arm import VirtualArm, VirtualArmConfig
from robots.arx_r5 import GRIPPER_STROKE_M, JOINT_NAMES

from _driver_helpers import wait_for

PATH_TOLERANCE_M = 0.06
"""Largest distance of the recorded link6 trajectory (FK of the recorded joints) from the hand's path. The hand
is a spring (400 N/m) and damper pulling a compliant arm, so it cuts corners. Measured on the loaded 2-core
machine (load average 8-11): 2.2-2.8 cm sampling the bare arm's physics at 10 Hz (2 runs), 1.1 cm and 4.8 cm
for recorded episodes in the stack scene (2 runs; the cause of the 4.8 cm run was not established)."""
WAYPOINT_REACH_M = 0.04
"""Every waypoint after the start is passed within this distance: 3-14 mm measured on an idle machine, 35 mm with
the test process held to 0.4 of a core (a cgroup CPU quota), where the arm lags the hand by more."""
# On this shared 2-core machine the whole process stalls for a few hundred ms at times (stale-feedback faults
# at 250 ms were seen while developing); the session test uses looser timeouts than --can sim's.
# It runs the driver at 200 Hz for the same reason as FAST_TIMINGS (one interpreter at 500 Hz needs 0.7 core).
LOADED_MACHINE = {"feedback_timeout_s": 0.6, "motor_comm_timeout_s": 1.5, "gain_ramp_s": 0.2, "control_hz": 200.0}


# -- keys ------------------------------------------------------------------------------
def test_keys_start_stop_save_and_discard_episodes():
    control = EpisodeControl()
    assert control.press("s").action is None  # nothing to save yet
    assert control.press("e").action is None  # not recording
    assert control.press("r").action is Action.START and control.recording
    assert control.press("r").action is None  # already holding an episode
    assert control.press("e").action is Action.STOP and not control.recording and control.pending
    assert control.press("s").action is Action.SAVE and not control.pending
    control.press("r")
    assert control.press("d").action is Action.DISCARD and not (control.recording or control.pending)
    control.press("r")
    assert control.press("S").action is Action.SAVE  # save stops a running episode first, any case
    assert control.press("g").action is Action.GRIPPER and control.press("h").action is Action.HELP
    assert control.press("x").action is None and "unknown key" in control.press("x").message
    control.press("r")
    quit_result = control.press("q")
    assert quit_result.action is Action.QUIT and "discarded" in quit_result.message


def test_scripted_keys_are_released_at_their_times():
    keys = ScriptedKeys(parse_keys("0.5:r, 0:g,1.5:s"))
    assert keys.poll(10.0) == "g"
    assert keys.poll(10.4) == ""
    assert keys.poll(10.6) == "r"
    assert keys.poll(20.0) == "s" and keys.poll(30.0) == ""


@pytest.mark.parametrize("text", ["r", "x:r", "-1:r", "1:z", "1:rs"])
def test_bad_scripted_keys_name_the_entry_and_the_format(text):
    with pytest.raises(ConfigError, match="SECONDS:KEY"):
        parse_keys(text)


def test_terminal_keys_read_lines_when_stdin_is_not_a_terminal():
    read_fd, write_fd = os.pipe()
    with os.fdopen(read_fd) as stream, os.fdopen(write_fd, "w") as writer:
        keys = TerminalKeys(stream)
        writer.write("r\n g s\n")
        writer.flush()
        got = ""
        deadline = time.monotonic() + 2.0
        while len(got) < 3 and time.monotonic() < deadline:
            got += keys.poll(time.monotonic())
            time.sleep(0.01)
        assert got == "rgs"
        keys.close()


# -- episodes --------------------------------------------------------------------------
def _sample(q0: float, gripper_m: float) -> Sample:
    pos = np.append(np.full(6, q0), 0.05).astype(np.float32)
    return Sample({"agent_pos": pos, "pixels": {"front": np.full((8, 8, 3), int(10 * q0), np.uint8)}}, gripper_m)


def test_action_is_the_next_joint_state_plus_the_gripper_command():
    samples = [_sample(0.0, 0.09), _sample(0.1, 0.09), _sample(0.3, 0.0)]
    buffer = build_episode(samples, ["front"])
    assert len(buffer) == 2  # the last sample has no next state
    f_bytes = buffer.to_bytes({"task": "t"})
    import h5py

    with h5py.File.in_memory(f_bytes) as f:
        np.testing.assert_allclose(f["action"][:, :6], [[0.1] * 6, [0.3] * 6], atol=1e-6)
        np.testing.assert_allclose(f["action"][:, 6], [0.09, 0.09])  # the command at t, not the measured width
        np.testing.assert_allclose(f["obs/agent_pos"][:, 0], [0.0, 0.1], atol=1e-6)
        assert list(f["info/is_success"][()]) == [False, True]
        assert "obs/depth/front" not in f
    with pytest.raises(RecordError, match="at least 2 samples"):
        build_episode(samples[:1], ["front"])


def test_writer_appends_after_existing_episodes_and_refuses_another_task(tmp_path):
    attrs = {"task": "stack them", "env_id": "real", "seed": -1, "success": True, "control_hz": 10.0}
    samples = [_sample(0.0, 0.09), _sample(0.1, 0.09)]
    first = EpisodeWriter(tmp_path, attrs)
    assert first.save(samples, ["front"]).name == "episode_000000.h5"
    (tmp_path / ".episode_000001.h5.123.part").write_bytes(b"torn")  # a crash mid-write
    second = EpisodeWriter(tmp_path, attrs)
    assert second.save(samples, ["front"]).name == "episode_000001.h5"
    assert not list(tmp_path.glob(".*.part"))
    with pytest.raises(RecordError, match="holds episodes of task 'stack them'"):
        EpisodeWriter(tmp_path, {**attrs, "task": "sort them"})


# -- the emulated hand -----------------------------------------------------------------
def test_scripted_hand_moves_its_target_along_the_path_and_caps_its_force():
    path = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.1, 0.1, 0.0]])
    hand = ScriptedHand(path, speed_m_s=0.05, kp_n_per_m=100.0, kd_n_s_per_m=0.0, max_force_n=5.0)
    assert hand.duration_s == pytest.approx(4.0)
    np.testing.assert_allclose(hand.target(1.0)[0], [0.05, 0.0, 0.0])
    np.testing.assert_allclose(hand.target(3.0)[0], [0.1, 0.05, 0.0])
    np.testing.assert_allclose(hand.target(9.0), [[0.1, 0.1, 0.0], [0.0, 0.0, 0.0]])
    wrench = hand(7.0, np.array([0.0, 0.0, 0.0]), np.zeros(6))  # first call: the path starts now
    np.testing.assert_allclose(wrench, 0.0)
    wrench = hand(8.0, np.array([0.0, 0.0, 0.0]), np.zeros(6))  # target 5 cm ahead: 5 N, at the cap
    np.testing.assert_allclose(wrench[:3], [5.0, 0.0, 0.0])
    assert np.linalg.norm(hand(11.0, np.array([0.0, -1.0, 0.0]), np.zeros(6))[:3]) == pytest.approx(5.0)
    np.testing.assert_allclose(distance_to_path(np.array([[0.05, 0.02, 0.0], [0.2, 0.1, 0.0]]), path), [0.02, 0.1])
    with pytest.raises(ConfigError, match="waypoints_m"):
        ScriptedHand(path[:1])


def test_external_force_hook_applies_the_wrench_and_can_be_removed():
    with VirtualArm(VirtualArmConfig(channel=f"hook-{uuid.uuid4().hex[:8]}", comm_timeout_s=0.0)) as sim:
        calls = []

        def push(time_s, position_m, velocity):
            calls.append((time_s, position_m.copy(), velocity.copy()))
            return np.array([0.0, 0.0, 1.5, 0.0, 0.0, 0.0])

        sim.set_external_force(HAND_BODY, push)
        assert wait_for(lambda: len(calls) > 20)
        np.testing.assert_allclose(sim.external_wrench(HAND_BODY), [0, 0, 1.5, 0, 0, 0])
        times = [c[0] for c in calls[:20]]
        assert np.all(np.diff(times) > 0) and calls[0][1].shape == (3,) and calls[0][2].shape == (6,)
        assert np.linalg.norm(calls[-1][1] - sim.body_com_position(HAND_BODY)) < 0.05  # the body's COM
        sim.set_external_force(HAND_BODY, None)
        n = len(calls)
        time.sleep(0.1)
        assert len(calls) == n and not sim.external_wrench(HAND_BODY).any()
        sim.set_external_force(HAND_BODY, lambda *_: np.array([np.nan] * 6))  # malformed: dropped, not applied
        time.sleep(0.1)
        assert not sim.external_wrench(HAND_BODY).any()
        with pytest.raises(ConfigError, match="no_such_link"):
            sim.set_external_force("no_such_link", push)


# -- a recorded session, end to end ----------------------------------------------------
@pytest.fixture(scope="module")
def recorded(tmp_path_factory, gravity_model):
    out = tmp_path_factory.mktemp("rec") / "sim-stack"
    cfg, _ = parse_args(["--can", "sim", "--task", "stack", "--out", str(out), "--rt-priority", "0",
                         "--shutdown-damping-s", "0.2", "--keys", "0.1:r,3.3:s,3.4:r,3.6:g,6.8:e,6.9:s,7.0:q"])
    result = run_recording(cfg, gravity_model=gravity_model, arm_overrides=LOADED_MACHINE, out=io.StringIO())
    return cfg, result


def _link6_com(model: mujoco.MjModel, q_rad: np.ndarray) -> np.ndarray:
    data = mujoco.MjData(model)
    body = model.body(HAND_BODY).id
    joints = [model.jnt_qposadr[model.joint(n).id] for n in JOINT_NAMES]
    points = []
    for q in q_rad:
        data.qpos[joints] = q
        mujoco.mj_kinematics(model, data)
        points.append(data.xipos[body].copy())
    return np.array(points)


def test_recorded_trajectory_follows_the_hands_path(recorded):
    from meco_envs.dataset import EpisodeDataset, list_episodes, open_episode
    from meco_envs.tasks import INSTRUCTIONS

    cfg, result = recorded
    assert result.end == "quit" and [p.name for p in result.saved] == ["episode_000000.h5", "episode_000001.h5"]
    assert [p.name for p in list_episodes(cfg.out)] == ["episode_000000.h5", "episode_000001.h5"]
    q, actions, widths = [], [], []
    for index, path in enumerate(result.saved):
        with open_episode(path) as f:
            assert dict(f.attrs) | {"task": None} == {
                "task": None, "episode_index": index, "env_id": "MecoStackCubes-v0", "seed": -1, "success": True,
                "control_hz": 10.0, "noise": 0.0}
            assert f.attrs["task"] == INSTRUCTIONS["stack"]
            assert f["obs/pixels/front"].shape[1:] == (96, 96, 3) and f["obs/pixels/front"][()].std() > 5
            q.append(f["obs/agent_pos"][:, :6])
            actions.append(f["action"][()])
            widths.append(f["action"][:, 6])
            np.testing.assert_allclose(f["action"][:-1, :6], f["obs/agent_pos"][1:, :6])  # next recorded state
    assert 20 <= len(q[0]) <= 34 and 20 <= len(q[1]) <= 36  # 3.2 s and 3.5 s at 10 Hz, less any stall
    assert np.all(widths[0] == GRIPPER_STROKE_M) and widths[1][-1] == 0.0  # g pressed 0.2 s into episode 1
    scene = VirtualArm(VirtualArmConfig(channel="fk-only", task="stack"))  # the recording's scene, never started
    points = _link6_com(scene.model, np.concatenate(q))
    hand = result.hand
    distance = distance_to_path(points, hand.waypoints_m)
    assert distance.max() < PATH_TOLERANCE_M, distance.max()
    # Waypoints the hand's target passed at least 0.5 s of simulation time before the session ended (under load
    # the simulation runs behind the wall clock, so the keys' 7 s cover less of the 6 s path).
    arrival_s = np.linalg.norm(np.diff(hand.waypoints_m, axis=0), axis=1).cumsum() / hand.speed_m_s
    passed = hand.waypoints_m[1:][arrival_s < hand.elapsed_s - 0.5]
    assert len(passed) >= 1, (hand.elapsed_s, arrival_s)  # sim time ran at 40 % of wall time in one loaded run
    reach = [np.linalg.norm(points - w, axis=1).min() for w in passed]
    assert max(reach) < WAYPOINT_REACH_M, reach
    moved = np.linalg.norm(points[-1] - points[0])
    assert moved > 0.05  # the arm really was pulled along, not left standing

    dataset = EpisodeDataset(cfg.out, window=33, load_depth=False)
    assert dataset.num_episodes == 2 and dataset[0]["pixels"].shape == (33, 96, 96, 3)
    assert dataset[0]["task"] == INSTRUCTIONS["stack"]


def test_a_policy_trained_on_recorded_episodes_loads(recorded, tmp_path):
    sys.path.insert(0, str(Path(__file__).parents[1] / "meco_policy"))
    from _policy_fixtures import small_train_config

    import meco_policy
    from meco_policy.pipeline.training import train

    cfg, _ = recorded
    config = small_train_config(cfg.out, tmp_path / "run", variant="fastwam", steps=4, ckpt_every=4,
                                holdout_episodes=0.0, eval_episodes=0)
    result = train(config, quiet=True)
    assert result.steps_done == 4
    policy = meco_policy.load_policy(tmp_path / "run")
    policy.reset()
    obs = {"pixels": {"front": np.zeros((96, 96, 3), np.uint8)}, "agent_pos": np.zeros(7, np.float32),
           "task": "Stack the three sponge cubes vertically."}
    assert policy.select_action(obs).shape == (7,)


def test_command_line_errors_are_one_line_with_exit_2(tmp_path, capsys):
    assert main(["--can", "sim", "--task", "stack", "--out", str(tmp_path), "--keys", "1:z"]) == 2
    assert "record: error: --keys entry '1:z'" in capsys.readouterr().err
    assert main(["--can", "can0", "--task", "stack", "--out", str(tmp_path), "--cameras", "front,wrist"]) == 2
    assert "name exactly one camera" in capsys.readouterr().err
    (tmp_path / "file").write_text("")
    assert main(["--can", "sim", "--task", "stack", "--out", str(tmp_path / "file"), "--keys", "0:q"]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["--can", "sim", "--task", "stack", "--out", str(tmp_path), "--hz", "1000"])
    assert exc.value.code == 2
