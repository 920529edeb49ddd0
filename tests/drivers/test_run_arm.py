"""`python -m drivers.run_arm`: a full episode against the virtual arm, observation contract, clear errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from robot_loop import run_arm
from robots.arx_r5 import HOME_QPOS_RAD

REPO = Path(__file__).resolve().parents[2]
FAST = ["--shutdown-damping-s", "0.1"]


def test_sim_episode_completes_in_a_subprocess():
    proc = subprocess.run(
        [sys.executable, "-m", "drivers.run_arm", "--can", "sim", "--policy", "scripted:home-wave",
         "--task", "stack", "--max-seconds", "20", *FAST],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    out = dict(line.split(": ", 1) for line in proc.stdout.strip().splitlines())
    assert out["end"] == "trajectory complete" and out["steps"] == "60"
    assert out["fault"] == "None" and out["final_mode"] == "active"
    assert out["success"] == "False"  # a wave does not stack cubes; the task metric is wired through
    assert "Traceback" not in proc.stderr


def test_trajectory_file_is_replayed(tmp_path, capsys):
    actions = np.tile(np.append(HOME_QPOS_RAD, 0.05), (12, 1)).astype(np.float32)
    actions[:, 0] += np.linspace(0.0, 0.2, 12)
    path = tmp_path / "traj.npy"
    np.save(path, actions)
    assert run_arm.main(["--can", "sim", "--trajectory", str(path), "--hz", "20", *FAST]) == 0
    out = capsys.readouterr().out
    assert "steps: 12" in out and "end: trajectory complete" in out


class RecordingPolicy:
    """Stands in for `meco_policy.load_policy`'s result; records what it is shown."""

    def __init__(self) -> None:
        self.observations = []
        self.resets = 0

    def reset(self) -> None:
        self.resets += 1

    def select_action(self, obs):
        self.observations.append(obs)
        return np.append(HOME_QPOS_RAD, 0.06).astype(np.float32)


def test_run_dir_goes_through_load_policy_with_env_observations(tmp_path, monkeypatch, capsys):
    import meco_policy
    from meco_envs.observations import ObsConfig, observation_space

    import torch

    policy = RecordingPolicy()
    seen, threads = [], []
    monkeypatch.setattr(meco_policy, "load_policy", lambda path: seen.append(path) or policy)
    monkeypatch.setattr(torch, "set_num_threads", threads.append)
    code = run_arm.main(["--can", "sim", "--policy", str(tmp_path), "--task", "sort", "--max-seconds", "1.5", *FAST])
    assert code == 0, capsys.readouterr().err
    assert seen == [tmp_path] and policy.resets == 3 and len(policy.observations) >= 5  # warm-up: 2 resets
    assert threads == [run_arm.POLICY_THREADS] == [1]  # a core stays free for the control loop
    obs = policy.observations[-1]
    from meco_envs.tasks import INSTRUCTIONS

    assert obs["task"] == INSTRUCTIONS["sort"]
    env_obs = {k: v for k, v in obs.items() if k != "task"}
    space = observation_space(ObsConfig("pixels_agent_pos", ("front",), 96, 96))
    assert space.contains(env_obs)  # exactly the env's observation dict
    np.testing.assert_allclose(obs["agent_pos"][:6], HOME_QPOS_RAD, atol=0.02)


def test_a_policy_that_reads_the_camera_pose_gets_it_from_the_virtual_arm(tmp_path, monkeypatch, capsys):
    import meco_policy

    policy = RecordingPolicy()
    policy.reads_camera_pose = True  # a localiser in the camera or image frame
    monkeypatch.setattr(meco_policy, "load_policy", lambda path: policy)
    code = run_arm.main(["--can", "sim", "--policy", str(tmp_path), "--task", "stack", "--max-seconds", "1", *FAST])
    assert code == 0, capsys.readouterr().err
    intrinsics, extrinsics = policy.observations[-1]["camera"]["front"]["intrinsics"], \
        policy.observations[-1]["camera"]["front"]["extrinsics"]
    assert intrinsics.shape == (3, 3) and extrinsics.shape == (4, 4) and intrinsics[0, 0] > 0
    explicit = run_arm.RunConfig(obs_type="pixels_agent_pos_state")
    assert run_arm.with_policy_obs_type(explicit, policy) is explicit  # a chosen --obs-type stands
    assert run_arm.with_policy_obs_type(run_arm.RunConfig(), RecordingPolicy()).obs_type == "pixels_agent_pos"


def test_dry_run_prints_state(capsys):
    assert run_arm.main(["--can", "sim", "--dry-run", "--max-seconds", "0.6", *FAST]) == 0
    out = capsys.readouterr().out
    assert "joint1=" in out and "motors=DISABLED" in out and "mode: dry-run" in out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--can", "sim", "--policy", "/nonexistent/run"], "policy checkpoint /nonexistent/run does not exist"),
        (["--can", "sim", "--policy", "scripted:moonwalk"], "unknown scripted policy 'moonwalk'"),
        (["--can", "can9", "--dry-run"], "cannot open CAN interface 'socketcan' channel 'can9'"),
        (["--can", "sim", "--policy", "scripted:home-wave", "--camera", "9"], "cannot open camera 9"),
        (["--can", "sim"], "nothing to do: give --policy"),
    ],
)
def test_expected_failures_give_one_clear_line_and_exit_2(argv, message, capsys):
    assert run_arm.main(argv + FAST) == run_arm.EXIT_ERROR
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_bad_trajectory_shape_is_rejected(tmp_path, capsys):
    path = tmp_path / "bad.npy"
    np.save(path, np.zeros((5, 6)))
    assert run_arm.main(["--can", "sim", "--trajectory", str(path), *FAST]) == run_arm.EXIT_ERROR
    assert "shape (T, 7)" in capsys.readouterr().err


def test_home_wave_starts_at_home_and_stays_inside_the_action_space():
    from meco_envs.env import action_space

    actions = run_arm.home_wave(hz=10.0)
    np.testing.assert_allclose(actions[0, :6], HOME_QPOS_RAD)
    space = action_space()
    assert all(space.contains(a) for a in actions)


def test_several_sim_episodes_report_a_success_rate(tmp_path, capsys):
    path = tmp_path / "hold.npy"
    np.save(path, np.tile(np.append(HOME_QPOS_RAD, 0.08), (5, 1)).astype(np.float32))
    results = tmp_path / "out" / "can_sim.json"
    argv = ["--can", "sim", "--trajectory", str(path), "--task", "stack", "--episodes", "2", "--hz", "20",
            "--results-json", str(results), *FAST]
    assert run_arm.main(argv) == 0
    doc = json.loads(results.read_text())
    assert doc["path"] == "can_sim" and doc["task"] == "stack" and doc["success_rate"] == 0.0
    assert [e["end"] for e in doc["episodes"]] == ["trajectory complete"] * 2
    for episode in doc["episodes"]:  # the control loop's own record of the episode
        assert episode["loop_cycles"] > 0 and 0 <= episode["missed_feedback_cycles"] <= episode["loop_cycles"]
        assert 100 < episode["loop_hz"] < 600 and episode["loop_p99_period_error_ms"] >= 0
    out = capsys.readouterr().out
    assert "episode: 0 seed 0" in out and "episode: 1 seed 1" in out
    assert out.count("end: trajectory complete") == 2
    assert "success_rate: 0.000 (0/2)" in out  # holding at home stacks nothing


def test_a_signal_ends_the_whole_run_not_only_its_episode(tmp_path, monkeypatch, capsys):
    import os
    import signal

    class SignallingSource(run_arm.TrajectorySource):
        """Holds home; its third action arrives with a SIGTERM, as from `kill` or a closed terminal."""

        def select_action(self, obs):
            if self._step == 2:
                os.kill(os.getpid(), signal.SIGTERM)
            return super().select_action(obs)

    source = SignallingSource(np.tile(np.append(HOME_QPOS_RAD, 0.08), (50, 1)))
    monkeypatch.setattr(run_arm, "load_source", lambda *args: source)
    results = tmp_path / "can_sim.json"
    argv = ["--can", "sim", "--policy", "unused", "--obs-type", "state", "--task", "stack", "--episodes", "3",
            "--hz", "20", "--results-json", str(results), *FAST]
    assert run_arm.main(argv) == run_arm.EXIT_SAFETY_STOP
    doc = json.loads(results.read_text())
    assert len(doc["episodes"]) == 1  # episodes 2 and 3 never enabled the motors
    assert doc["episodes"][0]["end"] == "safety stop: SIGTERM received"
    assert doc["episodes"][0]["stopped_by"] == "SIGTERM received"
    assert "run stopped (SIGTERM received) after 1 of 3 episodes" in capsys.readouterr().out


def test_several_episodes_need_the_simulator(capsys):
    argv = ["--can", "can0", "--policy", "scripted:home-wave", "--episodes", "3"]
    assert run_arm.main(argv) == run_arm.EXIT_ERROR
    assert "--episodes > 1 needs --can sim" in capsys.readouterr().err


def test_a_fault_latched_between_check_and_target_ends_the_episode_as_a_safety_stop():
    from types import SimpleNamespace

    from drivers.errors import SafetyViolation
    from robot_loop.run_arm import TrajectorySource, parse_args, run_episode

    class FaultingArm:
        """Accepts two targets, then latches a fault inside set_target (the control thread's race)."""

        fault = None
        stop_requested = None
        targets = 0

        def agent_pos(self):
            return np.zeros(7)

        def set_target(self, q, width):
            self.targets += 1
            if self.targets == 3:
                self.fault = SimpleNamespace(message="over-current for 20 cycles: 4 (joint3)")
                raise SafetyViolation("arm is damping after a fault and accepts no targets")

    class StateOnly:
        def __init__(self, arm):
            self.arm = arm

        def agent_pos(self):
            return self.arm.agent_pos()

        def environment_state(self):
            return np.zeros(21)

    run, _ = parse_args(["--can", "sim", "--obs-type", "state", "--max-seconds", "5"])
    arm = FaultingArm()
    result = run_episode(run, arm, TrajectorySource(np.zeros((10, 7))), StateOnly(arm), sim=None)
    assert result["end"] == "safety stop: over-current for 20 cycles: 4 (joint3)"
    assert result["steps"] == 2


def test_rt_priority_flag_reaches_the_driver_threads_and_is_checked():
    from drivers.config import REALTIME_PRIORITY
    from drivers.errors import ConfigError
    from robot_loop.run_arm import arm_config_for, parse_args

    default, _ = parse_args(["--can", "sim"])
    config = arm_config_for(default, "chan")
    assert config.control_priority == config.bus.receive_priority == REALTIME_PRIORITY
    normal, _ = parse_args(["--can", "sim", "--rt-priority", "0"])
    config = arm_config_for(normal, "chan")
    assert config.control_priority is None and config.bus.receive_priority is None
    with pytest.raises(ConfigError, match="--rt-priority"):
        parse_args(["--can", "sim", "--rt-priority", "120"])


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--hz", "inf"], "argument --hz: must be a finite number > 0 in [2, 100], got inf"),
        (["--hz", "nan"], "argument --hz: must be a finite number > 0 in [2, 100], got nan"),
        (["--hz", "0"], "argument --hz: must be a finite number > 0"),
        (["--hz", "-3"], "argument --hz: must be a finite number > 0"),
        (["--hz", "0.01"], "argument --hz: 0.01 is outside [2, 100]: at 1 Hz the 1 s target watchdog"),
        (["--hz", "1e6"], "argument --hz: 1e+06 is outside [2, 100]"),
        (["--hz", "ten"], "argument --hz: expected a number in [2, 100], got 'ten'"),
        (["--max-seconds", "inf"], "argument --max-seconds: must be a finite number > 0 in [0.1, 3600]"),
        (["--max-seconds", "0"], "argument --max-seconds: must be a finite number > 0"),
        (["--max-seconds", "1e9"], "argument --max-seconds: 1e+09 is outside [0.1, 3600]: one episode"),
        (["--hz", "4", "--watchdog-damp-s", "0.2"], "a period of 0.25 s is not below the target watchdog's 0.2 s"),
    ],
)
def test_hz_and_max_seconds_are_validated_with_one_line_errors(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        run_arm.main(["--can", "sim", "--policy", "scripted:home-wave", *argv])
    assert exit_info.value.code == run_arm.EXIT_ERROR
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "usage" not in err, err


def test_max_seconds_is_honoured_within_one_policy_period(tmp_path, capsys):
    path = tmp_path / "hold.npy"
    np.save(path, np.tile(np.append(HOME_QPOS_RAD, 0.05), (40, 1)).astype(np.float32))  # 20 s at 2 Hz
    assert run_arm.main(["--can", "sim", "--trajectory", str(path), "--hz", "2", "--max-seconds", "0.7", *FAST]) == 0
    out = dict(line.split(": ", 1) for line in capsys.readouterr().out.strip().splitlines())
    # Targets at 0 s and 0.5 s (one, when the first render is slow), then the episode ends at 0.7 s, not at 1.0 s:
    # the last sleep stops at --max-seconds.
    assert out["end"] == "max-seconds" and out["steps"] in ("1", "2")
    assert 0.7 <= float(out["seconds"]) < 0.95


class NanPolicy(RecordingPolicy):
    """A diverged checkpoint: every action is NaN."""

    def select_action(self, obs):
        super().select_action(obs)
        return np.full(7, np.nan, dtype=np.float32)


def test_a_policy_that_returns_nan_is_a_safety_stop(tmp_path, monkeypatch, capsys):
    import meco_policy

    policy = NanPolicy()
    monkeypatch.setattr(meco_policy, "load_policy", lambda path: policy)
    results = tmp_path / "nan.json"
    argv = ["--can", "sim", "--policy", str(tmp_path), "--max-seconds", "5", "--results-json", str(results), *FAST]
    assert run_arm.main(argv) == run_arm.EXIT_SAFETY_STOP
    episode = json.loads(results.read_text())["episodes"][0]
    assert episode["fault"].startswith("invalid_target: non-finite target before the first valid one")
    assert episode["end"].startswith("safety stop: non-finite target") and episode["final_mode"] == "damping"
    assert episode["steps"] <= 1  # stopped at the first NaN, not after the 1 s watchdog


class ExplodingPolicy(RecordingPolicy):
    """Raises from inside the control loop on its fourth call (warm-up is the first)."""

    def select_action(self, obs):
        if len(self.observations) == 3:
            raise RuntimeError("CUDA error: an illegal memory access")
        return super().select_action(obs)


def test_a_policy_exception_ends_damped_then_disabled(tmp_path, monkeypatch):
    import meco_policy
    from drivers import virtual_arm

    sims = []

    class RecordedArm(virtual_arm.VirtualArm):
        def __init__(self, config):
            super().__init__(config)
            sims.append(self)

    monkeypatch.setattr(meco_policy, "load_policy", lambda path: ExplodingPolicy())
    monkeypatch.setattr(virtual_arm, "VirtualArm", RecordedArm)
    with pytest.raises(RuntimeError, match="illegal memory access"):
        run_arm.main(["--can", "sim", "--policy", str(tmp_path), "--max-seconds", "5", "--shutdown-damping-s", "0.2"])
    (sim,) = sims
    assert not any(sim.motor_enabled().values())
    from drivers.arm import ALL_MOTOR_IDS

    for motor_id in ALL_MOTOR_IDS:
        kps = [c.kp for _, c in sim.command_history(motor_id)]
        assert kps[-1] == 0.0  # the last command before the disable was damping ...
        trailing = len(kps) - max(i for i, kp in enumerate(kps) if kp > 0) - 1
        assert trailing >= 5, trailing  # ... for more than a cycle or two (fewer than 100 on a loaded machine)


def test_the_policy_is_warmed_up_before_the_motors_are_enabled(tmp_path, monkeypatch, capsys, caplog):
    import logging

    import meco_policy
    from meco_envs.observations import ObsConfig, observation_space

    caplog.set_level(logging.INFO)
    policy = RecordingPolicy()
    monkeypatch.setattr(meco_policy, "load_policy", lambda path: policy)
    results = tmp_path / "warm.json"
    argv = ["--can", "sim", "--policy", str(tmp_path), "--task", "stack", "--max-seconds", "0.5",
            "--results-json", str(results), *FAST]
    assert run_arm.main(argv) == 0
    warm = policy.observations[0]  # the first call is the dummy observation, before any enable
    assert not warm["pixels"]["front"].any() and warm["task"]
    space = observation_space(ObsConfig("pixels_agent_pos", ("front",), 96, 96))
    assert space.contains({k: v for k, v in warm.items() if k != "task"})
    log = caplog.text
    assert log.index("policy warm-up:") < log.index("gain ramp:")
    assert "policy_warmup_s: " in capsys.readouterr().out
    assert json.loads(results.read_text())["policy_warmup_s"] >= 0.0
    assert policy.resets >= 2  # reset after the warm-up, and at the episode start


def test_fields_that_do_not_apply_are_null(tmp_path, capsys):
    results = tmp_path / "wave.json"
    argv = ["--can", "sim", "--policy", "scripted:home-wave", "--max-seconds", "0.5", "--results-json", str(results),
            *FAST]
    assert run_arm.main(argv) == 0  # a bare scene: no task, so no success metric
    doc = json.loads(results.read_text())
    assert doc["success_rate"] is None and doc["task"] is None
    assert doc["episodes"][0]["success"] is None and doc["episodes"][0]["progress"] is None


def test_results_json_keeps_finished_episodes_when_a_later_one_crashes(tmp_path, monkeypatch):
    path = tmp_path / "hold.npy"
    np.save(path, np.tile(np.append(HOME_QPOS_RAD, 0.08), (5, 1)).astype(np.float32))
    results = tmp_path / "can_sim.json"
    real_execute, calls = run_arm.execute, []

    def crash_on_second(run, source, out=None):
        calls.append(run.seed)
        if len(calls) == 2:
            raise RuntimeError("machine lost")
        return real_execute(run, source, out)

    monkeypatch.setattr(run_arm, "execute", crash_on_second)
    argv = ["--can", "sim", "--trajectory", str(path), "--task", "stack", "--episodes", "3", "--hz", "20",
            "--results-json", str(results), *FAST]
    cfg, _ = run_arm.parse_args(argv)
    with pytest.raises(RuntimeError, match="machine lost"):
        run_arm.run_episodes(cfg)
    doc = json.loads(results.read_text())
    assert doc["episodes_requested"] == 3 and len(doc["episodes"]) == 1
    assert doc["episodes"][0]["end"] == "trajectory complete" and doc["success_rate"] == 0.0
    assert not results.with_name(results.name + ".tmp").exists()
