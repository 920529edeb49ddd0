"""`python -m drivers.run_arm`: a full episode against the virtual arm, observation contract, clear errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drivers import run_arm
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

    policy = RecordingPolicy()
    seen = []
    monkeypatch.setattr(meco_policy, "load_policy", lambda path: seen.append(path) or policy)
    code = run_arm.main(["--can", "sim", "--policy", str(tmp_path), "--task", "sort", "--max-seconds", "1.0", *FAST])
    assert code == 0, capsys.readouterr().err
    assert seen == [tmp_path] and policy.resets == 1 and len(policy.observations) >= 5
    obs = policy.observations[-1]
    from meco_envs.tasks import INSTRUCTIONS

    assert obs["task"] == INSTRUCTIONS["sort"]
    env_obs = {k: v for k, v in obs.items() if k != "task"}
    space = observation_space(ObsConfig("pixels_agent_pos", ("front",), 96, 96))
    assert space.contains(env_obs)  # exactly the env's observation dict
    np.testing.assert_allclose(obs["agent_pos"][:6], HOME_QPOS_RAD, atol=0.02)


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
        (["--can", "sim", "--policy", "scripted:home-wave", "--hz", "0"], "--hz and --max-seconds must be > 0"),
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


def test_several_episodes_need_the_simulator(capsys):
    argv = ["--can", "can0", "--policy", "scripted:home-wave", "--episodes", "3"]
    assert run_arm.main(argv) == run_arm.EXIT_ERROR
    assert "--episodes > 1 needs --can sim" in capsys.readouterr().err


def test_a_fault_latched_between_check_and_target_ends_the_episode_as_a_safety_stop():
    from types import SimpleNamespace

    from drivers.errors import SafetyViolation
    from drivers.run_arm import TrajectorySource, parse_args, run_episode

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
    from drivers.run_arm import arm_config_for, parse_args

    default, _ = parse_args(["--can", "sim"])
    config = arm_config_for(default, "chan")
    assert config.control_priority == config.bus.receive_priority == REALTIME_PRIORITY
    normal, _ = parse_args(["--can", "sim", "--rt-priority", "0"])
    config = arm_config_for(normal, "chan")
    assert config.control_priority is None and config.bus.receive_priority is None
    with pytest.raises(ConfigError, match="--rt-priority"):
        parse_args(["--can", "sim", "--rt-priority", "120"])
