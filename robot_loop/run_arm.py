"""Run a policy on the ARX-R5 over CAN: ``python -m drivers.run_arm`` (the command name; the loop lives here).

The loop is the env's loop with hardware behind it: read the camera and the
arm state, build the same observation dict as `meco_envs` (one formatter,
`meco_envs.observations.format_observation`), ask the policy for an action
(six joint targets in rad + gripper width in m) and stream it to the driver.

    python -m drivers.run_arm --can can0 --policy runs/stack --camera 0 --task stack --home
    python -m drivers.run_arm --can sim --policy scripted:home-wave --task stack
    python -m drivers.run_arm --can can0 --dry-run          # read and print state, no torque

``--can sim`` runs a virtual arm (MuJoCo physics behind emulated motors on
python-can's virtual bus; the task scene when ``--task`` is given) in the same
process and renders its camera. Policy sources: a run folder for
`meco_policy.load_policy`, ``scripted:home-wave``, or ``--trajectory file.npy``
(T, 7). Every expected failure (no CAN interface, no camera, no checkpoint, a
safety stop) ends with one line on stderr and a non-zero exit code.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from gymnasium import spaces

from drivers.arm import ArxR5
from drivers.config import REALTIME_PRIORITY, ArmConfig
from drivers.errors import ConfigError, SafetyViolation, SourceError
from drivers.realtime import check_priority
from meco_envs.observations import ObsConfig, format_observation, observation_space
from meco_envs.tasks import INSTRUCTIONS
from robot_loop.cli import EXIT_ERROR, EXIT_OK, EXIT_SAFETY_STOP  # noqa: F401  (callers read the codes here)
from robot_loop.cli import HZ_RANGE, OneLineErrorParser, bounded_float, configure_logging, run_command
from robot_loop.session import OpenCvCamera, SessionSpec, arm_config_for_bus, open_session
from robots.arx_r5 import GRIPPER_STROKE_M, HOME_QPOS_RAD, JOINT_NAMES

LOG = logging.getLogger(__name__)

SCRIPTED_PREFIX = "scripted:"
HOME_SPEED_RAD_S = 0.3
MAX_START_DISTANCE_FROM_HOME_RAD = 0.3
POLICY_THREADS = 1
"""Torch threads of a trained policy: on 2 cores, 1 thread ran the demo's policy at 8.8 Hz beside a training
job where 2 threads managed 2.6 Hz (20 s episodes of `drivers.run_arm --can sim`)."""
MAX_SECONDS_RANGE = (0.1, 3600.0)
"""--max-seconds bounds (s): one episode; longer runs are several --episodes."""


# -- policy sources ------------------------------------------------------------------
class ActionSource(Protocol):
    """What the loop needs from a policy."""

    def reset(self) -> None: ...
    def select_action(self, obs: dict[str, Any]) -> np.ndarray: ...


class EndOfTrajectory(Exception):
    """A scripted source has no more actions (the episode is complete)."""


class TrajectorySource:
    """Replays a fixed (T, 7) action array, one row per control step.

    Args:
        actions: float (T, 7): six joint targets (rad) + gripper width (m).
    """

    def __init__(self, actions: np.ndarray) -> None:
        actions = np.asarray(actions, dtype=np.float32)
        if actions.ndim != 2 or actions.shape[1] != 7 or actions.shape[0] == 0:
            raise SourceError(f"trajectory must have shape (T, 7) with T >= 1, got {actions.shape}")
        if not np.all(np.isfinite(actions)):
            raise SourceError("trajectory contains non-finite values")
        self.actions = actions
        self._step = 0

    def reset(self) -> None:
        self._step = 0

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        if self._step >= len(self.actions):
            raise EndOfTrajectory
        action = self.actions[self._step]
        self._step += 1
        return action


def home_wave(hz: float, duration_s: float = 6.0) -> np.ndarray:
    """Scripted trajectory from home: waves joint1 and the wrist, opens and closes the gripper.

    Returns:
        float32 (T, 7) actions at ``hz``.
    """
    t = np.arange(int(round(duration_s * hz))) / hz
    ramp = np.minimum(1.0, t / 1.0)[:, None]  # ease in from the home pose over 1 s
    wave = np.sin(2 * np.pi * t / 3.0)[:, None]
    amplitude = np.array([0.4, 0.15, -0.15, 0.3, 0.4, 0.5])
    q = HOME_QPOS_RAD + ramp * wave * amplitude
    width = 0.5 * GRIPPER_STROKE_M * (1.0 + 0.6 * np.cos(2 * np.pi * t / 3.0))
    return np.column_stack([q, width]).astype(np.float32)


SCRIPTS = {"home-wave": home_wave}


def load_source(policy: str | None, trajectory: Path | None, hz: float,
                policy_threads: int = POLICY_THREADS) -> ActionSource:
    """Build the action source named on the command line (a trained policy infers on `policy_threads` torch
    threads).

    Raises:
        SourceError: Unknown script, unreadable trajectory, missing or broken checkpoint.
    """
    if trajectory is not None:
        if not trajectory.is_file():
            raise SourceError(f"trajectory file {trajectory} does not exist or is not a file")
        try:
            return TrajectorySource(np.load(trajectory))
        except (OSError, ValueError) as exc:
            raise SourceError(f"cannot read trajectory {trajectory}: {exc}") from exc
    if policy is None:
        raise SourceError("give --policy RUN_DIR, --policy scripted:NAME or --trajectory FILE.npy")
    if policy.startswith(SCRIPTED_PREFIX):
        name = policy[len(SCRIPTED_PREFIX):]
        if name not in SCRIPTS:
            raise SourceError(f"unknown scripted policy {name!r}; known: {sorted(SCRIPTS)}")
        return TrajectorySource(SCRIPTS[name](hz))
    return _load_trained_policy(Path(policy), policy_threads)


def _load_trained_policy(run_dir: Path, threads: int) -> ActionSource:
    if not run_dir.exists():
        raise SourceError(f"policy checkpoint {run_dir} does not exist")
    try:  # imported here: torch is heavy, and scripted sources, --home and --dry-run never need it
        from meco_policy import load_policy
        from meco_policy.errors import MecoPolicyError
    except ImportError as exc:
        raise SourceError(f"meco_policy.load_policy is not available: {exc}") from exc
    import torch

    # The control loop, the CAN receive thread and (in sim) the physics need a core of their own: on 2 cores a
    # 2-thread torch pool starves them, and a policy step can outlast the 1 s target watchdog.
    torch.set_num_threads(threads)
    try:
        return load_policy(run_dir)
    except MecoPolicyError as exc:
        raise SourceError(f"cannot load policy from {run_dir}: {exc}") from exc


# -- cameras and the observation source ------------------------------------------------
class ArmObservationSource:
    """The `meco_envs.observations.ObsSource` of a driven arm: state from CAN, images from a camera.

    Args:
        arm: The running driver (``agent_pos`` comes from its motor feedback).
        sim: The virtual arm under ``--can sim`` (renders, camera parameters, cube state), or None.
        camera: An OpenCV camera, or None to render ``sim``'s cameras.
    """

    def __init__(self, arm: ArxR5, sim: Any | None, camera: OpenCvCamera | None) -> None:
        if sim is None and camera is None:
            raise ConfigError("an observation source needs a camera or a virtual arm")
        self._arm, self._sim, self._camera = arm, sim, camera

    def render_camera(self, name: str, height: int | None = None, width: int | None = None) -> np.ndarray:
        if self._camera is not None:
            return self._camera.read(height, width)
        return self._sim.render(name, height, width)

    def render_depth(self, name: str, height: int | None = None, width: int | None = None) -> np.ndarray:
        if self._camera is not None:
            raise SourceError("depth observations need a depth camera; OpenCV cameras give colour only")
        return self._sim.render_depth(name, height, width)

    def camera_params(self, name: str, height: int | None = None, width: int | None = None):
        if self._camera is not None:
            raise SourceError("camera parameters need a calibration; not available for OpenCV cameras")
        return self._sim.camera_params(name, height, width)

    def agent_pos(self) -> np.ndarray:
        return self._arm.agent_pos()

    def environment_state(self) -> np.ndarray:
        if self._sim is None:
            raise SourceError("environment_state is privileged simulator state; not available on hardware")
        return self._sim.environment_state()


# -- the run -------------------------------------------------------------------------
CAMERA_POSE_OBS_TYPE = "pixels_camera_agent_pos"
"""The observation of a policy that reads each frame's camera pose (`meco_envs.observations`)."""


@dataclass(frozen=True)
class RunConfig:
    """One run of the robot-side loop; `build_parser` takes its command-line defaults from these."""

    can: str = "can0"
    interface: str = "socketcan"
    bitrate: int = 1_000_000
    policy: str | None = None
    trajectory: Path | None = None
    camera: int | None = None
    task: str | None = None
    randomized: bool = False
    seed: int = 0
    hz: float = 10.0
    max_seconds: float = 30.0
    dry_run: bool = False
    home: bool = False
    obs_type: str = "pixels_agent_pos"
    cameras: tuple[str, ...] = ("front",)
    image_size: int = 96
    shutdown_damping_s: float | None = None
    watchdog_damp_s: float | None = None
    episodes: int = 1
    results_json: Path | None = None
    rt_priority: int | None = REALTIME_PRIORITY
    policy_threads: int = POLICY_THREADS


class EpisodeSummary(dict):
    """Summary of one episode on the arm (printed as ``key: value`` lines); the CAN-path counterpart of
    `meco_policy.pipeline.episode_metrics.EpisodeResult`, with the bus and control-loop figures besides."""


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineErrorParser(prog="python -m drivers.run_arm", description=__doc__.split("\n\n")[0])
    d = RunConfig
    parser.add_argument("--can", default=d.can, help="CAN channel (e.g. can0), or 'sim' for the virtual arm")
    parser.add_argument("--interface", default=d.interface, help="python-can interface for a real bus")
    parser.add_argument("--bitrate", type=int, default=d.bitrate)
    parser.add_argument("--policy", default=d.policy, help="run folder, or scripted:home-wave")
    parser.add_argument("--trajectory", type=Path, default=d.trajectory, help="(T, 7) .npy of actions to replay")
    parser.add_argument("--camera", type=int, default=d.camera, help="OpenCV camera index (default 0; sim renders)")
    parser.add_argument("--task", choices=("stack", "sort"), default=d.task)
    parser.add_argument("--randomized", action="store_true", help="sim: randomized task scene")
    parser.add_argument("--seed", type=int, default=d.seed, help="sim: cube start poses / randomization")
    parser.add_argument("--episodes", type=int, default=d.episodes, help="sim: episodes with seeds seed, seed+1, ...")
    parser.add_argument("--results-json", type=Path, default=d.results_json,
                        help="also write the episodes' summaries and success rate to this JSON file")
    parser.add_argument(
        "--hz", default=d.hz, help="policy rate (Hz); the envs run at 10 Hz",
        type=bounded_float(*HZ_RANGE, "at 1 Hz the 1 s target watchdog damps between targets, above 100 Hz "
                                      "the render-and-infer loop cannot keep up"),
    )
    parser.add_argument(
        "--max-seconds", default=d.max_seconds, help="length of one episode (s)",
        type=bounded_float(*MAX_SECONDS_RANGE, "one episode is at most an hour; use --episodes for longer runs"),
    )
    parser.add_argument("--dry-run", action="store_true", help="read and print state; motors stay disabled")
    parser.add_argument("--home", action="store_true", help="move slowly to the home pose first")
    parser.add_argument("--obs-type", default=d.obs_type)
    parser.add_argument("--cameras", default=",".join(d.cameras), help="comma-separated camera names of the observation")
    parser.add_argument("--image-size", type=int, default=d.image_size)
    parser.add_argument("--shutdown-damping-s", type=float, default=d.shutdown_damping_s, help="override the 2 s shutdown damping")
    parser.add_argument("--watchdog-damp-s", type=float, default=d.watchdog_damp_s,
                        help="override the target age (s) after which the arm goes to damping (slow policies)")
    parser.add_argument("--rt-priority", type=int, default=d.rt_priority,
                        help="SCHED_FIFO priority of the control and CAN receive threads; 0 = normal scheduling")
    parser.add_argument("--policy-threads", type=int, default=d.policy_threads,
                        help="torch threads of a trained policy's inference; the rest of the cores serve the "
                             "control loop and the bus")
    parser.add_argument("-v", "--verbose", action="store_true")
    return parser


def parse_args(argv: list[str] | None) -> tuple[RunConfig, bool]:
    parser = build_parser()
    ns = parser.parse_args(argv)
    watchdog_damp_s = ns.watchdog_damp_s if ns.watchdog_damp_s is not None else ArmConfig.watchdog_damp_s
    if 1.0 / ns.hz >= watchdog_damp_s:
        parser.error(
            f"argument --hz: a period of {1.0 / ns.hz:g} s is not below the target watchdog's {watchdog_damp_s:g} s "
            "(the arm would damp between two targets); raise --hz or --watchdog-damp-s"
        )
    if ns.episodes < 1:
        raise ConfigError(f"--episodes must be >= 1, got {ns.episodes}")
    if ns.policy_threads < 1:
        parser.error(f"argument --policy-threads: expected >= 1, got {ns.policy_threads}")
    rt_priority = ns.rt_priority or None
    check_priority(rt_priority, "--rt-priority (0 = normal scheduling)")
    cfg = RunConfig(
        can=ns.can, interface=ns.interface, bitrate=ns.bitrate, policy=ns.policy, trajectory=ns.trajectory,
        camera=ns.camera, task=ns.task, randomized=ns.randomized, seed=ns.seed, hz=ns.hz,
        max_seconds=ns.max_seconds, dry_run=ns.dry_run, home=ns.home, obs_type=ns.obs_type,
        cameras=tuple(c for c in ns.cameras.split(",") if c), image_size=ns.image_size,
        shutdown_damping_s=ns.shutdown_damping_s, watchdog_damp_s=ns.watchdog_damp_s, episodes=ns.episodes,
        results_json=ns.results_json, rt_priority=rt_priority, policy_threads=ns.policy_threads,
    )
    return cfg, ns.verbose


def arm_config_for(run: RunConfig, channel: str) -> ArmConfig:
    """Driver configuration of a run (only what the command line changes)."""
    return arm_config_for_bus(run.can, channel, run.interface, run.bitrate, run.hz, run.rt_priority,
                              dry_run=run.dry_run, shutdown_damping_s=run.shutdown_damping_s,
                              watchdog_damp_s=run.watchdog_damp_s)


def dry_run(arm: ArxR5, seconds: float, out=None) -> EpisodeSummary:
    """Print the measured state at 2 Hz without sending torque (to ``out``, default stdout)."""
    out = sys.stdout if out is None else out
    end_s = time.monotonic() + seconds
    while time.monotonic() < end_s and arm.stop_requested is None:
        s = arm.state()
        joints = " ".join(f"{n}={q:+.3f}" for n, q in zip(JOINT_NAMES, s.q_rad))
        errors = ",".join(sorted({c.name for c in s.motor_errors.values()}))
        print(f"{joints} gripper={s.gripper_width_m:.4f}m motors={errors}", file=out, flush=True)
        time.sleep(max(0.0, min(0.5, end_s - time.monotonic())))
    return EpisodeSummary(mode="dry-run", bus=arm.bus.stats(), stopped_by=arm.stop_requested)


def run_episode(
    run: RunConfig, arm: ArxR5, source: ActionSource, obs_source: ArmObservationSource, sim: Any | None
) -> EpisodeSummary:
    """Stream the policy's actions at ``run.hz`` until the source ends, success, time-out or a stop."""
    obs_config = ObsConfig(run.obs_type, run.cameras, run.image_size, run.image_size)
    period_s = 1.0 / run.hz
    source.reset()
    steps, reason = 0, "max-seconds"
    t0 = time.monotonic()
    end_s = t0 + run.max_seconds
    next_s = t0
    while time.monotonic() < end_s:
        if arm.fault is not None or arm.stop_requested is not None:
            fault = arm.fault
            reason = f"safety stop: {fault.message if fault is not None else arm.stop_requested}"
            break
        obs = format_observation(obs_source, obs_config)
        if run.task is not None:
            obs["task"] = INSTRUCTIONS[run.task]
        try:
            action = np.asarray(source.select_action(obs), dtype=float).reshape(-1)
        except EndOfTrajectory:
            reason = "trajectory complete"
            break
        if action.shape != (7,):
            raise SourceError(f"policy action must have shape (7,), got {action.shape}")
        try:
            arm.set_target(action[:6], float(action[6]))
        except SafetyViolation as exc:  # a fault latched after the check above
            reason = f"safety stop: {arm.fault.message if arm.fault is not None else exc}"
            break
        steps += 1
        metrics = sim.task_metrics() if sim is not None else None
        if metrics is not None and metrics.is_success:
            reason = "task success"
            break
        next_s += period_s
        time.sleep(max(0.0, min(next_s, end_s) - time.monotonic()))  # never sleep past --max-seconds
    metrics = sim.task_metrics() if sim is not None else None
    return EpisodeSummary(
        mode="policy", steps=steps, seconds=round(time.monotonic() - t0, 2), end=reason,
        success=None if metrics is None else metrics.is_success,
        progress=None if metrics is None else metrics.progress,
    )


def dummy_observation(run: RunConfig) -> dict[str, Any]:
    """An observation of the run's type, with zero images and the home pose: for the policy's warm-up."""
    def zeros(space: spaces.Space) -> Any:
        if isinstance(space, spaces.Dict):
            return {key: zeros(sub) for key, sub in space.spaces.items()}
        return np.clip(np.zeros(space.shape), space.low, space.high).astype(space.dtype)

    obs = zeros(observation_space(ObsConfig(run.obs_type, run.cameras, run.image_size, run.image_size)))
    obs["agent_pos"] = np.append(HOME_QPOS_RAD, 0.5 * GRIPPER_STROKE_M).astype(np.float32)
    for params in obs.get("camera", {}).values():  # a pinhole down the base z axis: zeros give no camera rays
        size = float(run.image_size)
        params["intrinsics"] = np.array([[size, 0, size / 2], [0, size, size / 2], [0, 0, 1]], dtype=np.float32)
        params["extrinsics"] = np.eye(4, dtype=np.float32)
    if run.task is not None:
        obs["task"] = INSTRUCTIONS[run.task]
    return obs


def warm_up(source: ActionSource, run: RunConfig) -> float:
    """One full inference on a dummy observation before any motor is enabled (tracing, caches).

    Returns:
        Wall time of that call (s).
    """
    obs = dummy_observation(run)
    source.reset()
    t0 = time.monotonic()
    source.select_action(obs)
    seconds = time.monotonic() - t0
    source.reset()
    LOG.info("policy warm-up: %.2f s (before the motors are enabled)", seconds)
    return seconds


def check_start_pose(arm: ArxR5, home_first: bool) -> None:
    """Policies start from home: move there slowly, or refuse when far from it."""
    if home_first:
        arm.move_to(HOME_QPOS_RAD, speed_rad_s=HOME_SPEED_RAD_S, timeout_s=30.0)
        return
    distance = float(np.max(np.abs(arm.state().q_rad - HOME_QPOS_RAD)))
    if distance > MAX_START_DISTANCE_FROM_HOME_RAD:
        raise SafetyViolation(
            f"arm is {distance:.2f} rad from the home pose the policy starts from; pass --home to move there slowly"
        )


def prepare_source(run: RunConfig) -> ActionSource | None:
    """The run's action source (None for --dry-run / --home alone); checked before any hardware."""
    wants_policy = run.policy is not None or run.trajectory is not None
    if not (wants_policy or run.home or run.dry_run):
        raise SourceError(
            "nothing to do: give --policy RUN_DIR|scripted:NAME, --trajectory FILE.npy, --home or --dry-run"
        )
    if run.episodes > 1 and (run.can != "sim" or not wants_policy):
        raise ConfigError("--episodes > 1 needs --can sim and a policy (each episode is a fresh virtual scene)")
    if not wants_policy or run.dry_run:
        return None
    return load_source(run.policy, run.trajectory, run.hz, run.policy_threads)


def execute(run: RunConfig, source: ActionSource | None, out=None) -> EpisodeSummary:
    """Set everything up (`robot_loop.session.open_session`), run, and tear down in the safe order."""
    pixels = source is not None and "pixels" in run.obs_type
    spec = SessionSpec(can=run.can, camera=run.camera, needs_camera=pixels, task=run.task, randomized=run.randomized,
                       seed=run.seed, warm_cameras=run.cameras if pixels else (), image_size=run.image_size)
    with open_session(spec, lambda channel: arm_config_for(run, channel)) as session:
        return _drive_started(run, session.arm.config, session.arm, source, session.sim, session.camera, out)


def _drive_started(
    run: RunConfig, config: ArmConfig, arm: ArxR5, source: ActionSource | None, sim: Any, camera: Any, out
) -> EpisodeSummary:
    if run.dry_run:
        return dry_run(arm, run.max_seconds, out)
    check_start_pose(arm, run.home)
    if source is None:
        return EpisodeSummary(mode="home", q_rad=np.round(arm.state().q_rad, 3).tolist())
    result = run_episode(run, arm, source, ArmObservationSource(arm, sim, camera), sim)
    stats = arm.loop_stats()
    periods = stats.periods_s if stats.periods_s.size else np.array([np.nan])
    result.update(
        loop_hz=round(1.0 / float(periods.mean()), 1),
        loop_p99_period_error_ms=round(float(np.percentile(np.abs(periods - config.period_s), 99)) * 1e3, 3),
        loop_cycles=stats.cycles,
        missed_feedback_cycles=stats.missed_feedback_cycles,
        fault=None if arm.fault is None else f"{arm.fault.rule.value}: {arm.fault.message}",
        final_mode=arm.mode.value,
        stopped_by=arm.stop_requested,
    )
    return result


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code (0 done, 2 error, 3 safety stop)."""

    def body() -> int:
        run, verbose = parse_args(argv)
        configure_logging(verbose)
        results = run_episodes(run)
        stopped = any(str(r.get("end", "")).startswith("safety stop") or r.get("fault") for r in results)
        return EXIT_SAFETY_STOP if stopped else EXIT_OK

    return run_command("run_arm", body, scene_context="simulated scene: ")


def with_policy_obs_type(run: RunConfig, source: ActionSource | None) -> RunConfig:
    """`run` observing the camera pose too when its policy reads it (a localiser in the camera or image frame)
    and ``--obs-type`` was left at its default; on hardware that needs a calibrated camera."""
    if getattr(source, "reads_camera_pose", False) and run.obs_type == RunConfig.obs_type:
        LOG.info("the policy reads the camera pose: observation type %s", CAMERA_POSE_OBS_TYPE)
        return replace(run, obs_type=CAMERA_POSE_OBS_TYPE)
    return run


def run_episodes(run: RunConfig) -> list[EpisodeSummary]:
    """Run ``run.episodes`` episodes (seeds seed, seed+1, ...) and print each summary."""
    source = prepare_source(run)
    run = with_policy_obs_type(run, source)
    warmup_s = None if source is None else round(warm_up(source, run), 3)
    if warmup_s is not None:
        print(f"policy_warmup_s: {warmup_s}")
    results = []
    for i in range(run.episodes):
        result = execute(replace(run, seed=run.seed + i), source)
        results.append(result)
        if run.episodes > 1:
            print(f"episode: {i} seed {run.seed + i}")
        for key, value in result.items():
            print(f"{key}: {value}")
        if run.results_json is not None:  # after every episode, so a crash loses at most the running one
            write_results_json(run, results, warmup_s)
        if result.get("stopped_by"):  # Ctrl-C / SIGTERM ends the run, not only the episode: no re-enable
            print(f"run stopped ({result['stopped_by']}) after {i + 1} of {run.episodes} episodes")
            break
    successes = _successes(results)
    if run.episodes > 1:
        if _has_task_metric(results):
            print(f"success_rate: {successes / len(results):.3f} ({successes}/{len(results)})")
        else:
            print("success_rate: None (no task metric: run with --task under --can sim)")
    return results


def _successes(results: list[EpisodeSummary]) -> int:
    return sum(bool(r.get("success")) for r in results)


def _has_task_metric(results: list[EpisodeSummary]) -> bool:
    return any(r.get("success") is not None for r in results)


def write_results_json(
    run: RunConfig, results: list[EpisodeSummary], warmup_s: float | None = None
) -> None:
    """Episode summaries and success rate (percent, like meco_policy.evaluate), written atomically.

    Fields that do not apply to the run are null: ``success_rate`` when no episode has a task metric
    (no ``--task``, or hardware), ``policy_warmup_s`` without a policy. ``episodes_requested`` above the
    number of ``episodes`` marks a run still going, stopped, or cut off.
    """
    doc = {
        "path": "can_sim" if run.can == "sim" else f"can:{run.can}", "policy": run.policy, "task": run.task,
        "randomized": run.randomized, "seed": run.seed, "hz": run.hz, "max_seconds": run.max_seconds,
        "episodes_requested": run.episodes,
        "success_rate": 100.0 * _successes(results) / len(results) if _has_task_metric(results) else None,
        "policy_warmup_s": warmup_s, "episodes": [dict(r) for r in results],
    }
    path = run.results_json
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2, default=str) + "\n")
    os.replace(tmp, path)


if __name__ == "__main__":
    sys.exit(main())
