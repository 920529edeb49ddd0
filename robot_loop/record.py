"""Record demonstrations by hand on the arm (kinesthetic teaching): ``python -m drivers.record`` (the command name).

    python -m drivers.record --can can0 --camera 0 --task stack --out data/real-stack
    python -m drivers.record --can sim --task stack --out data/sim-stack --keys 0.2:r,6:s,6.3:q

Start-up is run_arm's (`robot_loop.session.open_session`); then the driver enters gravity
compensation (`ArxR5.enter_gravity_compensation`): kp 0, a small kd, the gravity feed-forward,
a spring back past each soft limit, every safety rule still on. A person moves the arm; the
recorder samples the camera and the joints at ``--hz`` into `meco_envs.dataset.EpisodeBuffer`.

Keys (single characters on a terminal; one or more per line when stdin is not a terminal):

    r  start an episode          e  stop it (kept until s or d)
    s  save (stops it first)     d  discard (stops it first)
    g  toggle the gripper (open <-> closed)
    q  quit (an unsaved episode is discarded)      h  this help

The gripper is driven by the ``g`` key: it starts open and toggles between fully open
(``GRIPPER_STROKE_M``) and closed (0 m; the driver caps the squeeze at half the motor's torque).
The recorded action's width is that command, as the scripted expert's actions are.
``action[t]`` = joints of step t+1 + the gripper command of step t; the last sample has no next
state and is dropped. Each saved episode is written atomically; a crash loses at most the
episode being recorded. Under ``--can sim`` an emulated hand (`drivers.sim_hand.ScriptedHand`)
pulls link6 along a scripted path, so the whole chain runs without a person.
"""

from __future__ import annotations

import argparse
import enum
import json
import logging
import select
import sys
import termios
import threading
import time
import tty
from dataclasses import dataclass, replace
from pathlib import Path
from queue import Empty, SimpleQueue
from typing import Any, Mapping, NamedTuple, Protocol, Sequence, TextIO

import numpy as np

from drivers.arm import ArxR5, GravityModel
from drivers.config import REALTIME_PRIORITY
from drivers.errors import ConfigError, RecordError
from drivers.realtime import check_priority
from drivers.sim_hand import HAND_BODY, ScriptedHand
from meco_envs.collect import remove_part_files
from meco_envs.dataset import EpisodeBuffer, episode_filename, episode_info, list_episodes, write_bytes_atomic
from meco_envs.observations import ObsConfig, format_observation
from meco_envs.tasks import INSTRUCTIONS
from robot_loop.cli import EXIT_OK, EXIT_SAFETY_STOP, HZ_RANGE, OneLineErrorParser, bounded_float
from robot_loop.cli import configure_logging, run_command
from robot_loop.run_arm import ArmObservationSource
from robot_loop.session import SessionSpec, arm_config_for_bus, open_session
from robots.arx_r5 import GRIPPER_STROKE_M

LOG = logging.getLogger(__name__)

SIM_HAND_PATH_M = np.array([[0.0, 0.0, 0.0], [0.08, 0.0, 0.0], [0.08, 0.08, 0.0], [0.08, 0.08, 0.05],
                            [0.04, 0.0, 0.05]])
"""The emulated hand's default path under ``--can sim``: offsets (m, world) from link6's centre of mass at
the start of gravity compensation. It stays clear of the joint limits from home (>= 0.29 rad measured)."""


# -- keys ----------------------------------------------------------------------------
class Action(enum.Enum):
    """What a key asks the recorder to do."""

    START = "start"
    STOP = "stop"
    SAVE = "save"
    DISCARD = "discard"
    GRIPPER = "gripper"
    QUIT = "quit"
    HELP = "help"


KEYS: Mapping[str, Action] = {"r": Action.START, "e": Action.STOP, "s": Action.SAVE, "d": Action.DISCARD,
                              "g": Action.GRIPPER, "q": Action.QUIT, "h": Action.HELP}
HELP = "keys: r start, e stop, s save, d discard, g gripper open/close, q quit, h help"


class KeyResult(NamedTuple):
    """The outcome of one key: an action to carry out (or None) and a line for the operator."""

    action: Action | None
    message: str


class EpisodeControl:
    """The key state machine: idle -> (r) recording -> (e) stopped -> (s) saved / (d) discarded -> idle."""

    def __init__(self) -> None:
        self.recording = False
        self.pending = False
        """An episode is held (recording or stopped) and not yet saved or discarded."""

    def press(self, key: str) -> KeyResult:
        """Apply one key; unknown keys and keys that do not apply now give a message and no action."""
        action = KEYS.get(key.lower())
        if action is None:
            return KeyResult(None, f"unknown key {key!r}; {HELP}")
        if action is Action.START:
            if self.pending:
                return KeyResult(None, "an episode is held: save it (s) or discard it (d) first")
            self.recording = self.pending = True
            return KeyResult(action, "recording")
        if action is Action.STOP:
            if not self.recording:
                return KeyResult(None, "not recording")
            self.recording = False
            return KeyResult(action, "stopped: save (s) or discard (d)")
        if action in (Action.SAVE, Action.DISCARD):
            if not self.pending:
                return KeyResult(None, f"nothing to {action.value}")
            self.recording = self.pending = False
            return KeyResult(action, action.value)
        if action is Action.QUIT:
            dropped = " (the unsaved episode is discarded)" if self.pending else ""
            self.recording = self.pending = False
            return KeyResult(action, f"quit{dropped}")
        return KeyResult(action, HELP if action is Action.HELP else "gripper toggled")


class KeySource(Protocol):
    """Where keys come from."""

    def poll(self, now_s: float) -> str: ...
    def close(self) -> None: ...


class ScriptedKeys:
    """Keys at given times (s after the recorder is ready): a non-interactive session.

    Args:
        events: (time s, key) pairs.
    """

    def __init__(self, events: Sequence[tuple[float, str]]) -> None:
        self._events = sorted(events)
        self._t0_s: float | None = None

    def poll(self, now_s: float) -> str:
        if self._t0_s is None:
            self._t0_s = now_s
        due = [k for t, k in self._events if t <= now_s - self._t0_s]
        self._events = self._events[len(due):]
        return "".join(due)

    def close(self) -> None:
        pass


def parse_keys(text: str) -> list[tuple[float, str]]:
    """``"0.5:r,6:s,6.5:q"`` -> [(0.5, "r"), (6.0, "s"), (6.5, "q")].

    Raises:
        ConfigError: An entry is not ``seconds:key`` with seconds >= 0 and a known single-character key.
    """
    events = []
    for entry in filter(None, (e.strip() for e in text.split(","))):
        seconds, _, key = entry.partition(":")
        try:
            t = float(seconds)
        except ValueError:
            t = -1.0
        if not (t >= 0 and len(key) == 1 and key.lower() in KEYS):
            raise ConfigError(f"--keys entry {entry!r} must be SECONDS:KEY with SECONDS >= 0 and KEY one of "
                              f"{''.join(KEYS)}, e.g. 0.5:r,6:s,6.5:q")
        events.append((t, key))
    return events


class TerminalKeys:
    """Keys from stdin: single characters without Enter on a terminal (cbreak), else lines.

    Ctrl-C still raises SIGINT in cbreak mode. The terminal's settings are restored by `close`.

    Args:
        stream: The input (default ``sys.stdin``).
    """

    def __init__(self, stream: TextIO | None = None) -> None:
        self._stream = sys.stdin if stream is None else stream
        self._saved = None
        self._lines: SimpleQueue[str] | None = None
        if self._stream.isatty():
            self._saved = termios.tcgetattr(self._stream.fileno())
            tty.setcbreak(self._stream.fileno())
        else:
            self._lines = SimpleQueue()
            threading.Thread(target=self._read_lines, name="record-keys", daemon=True).start()

    def _read_lines(self) -> None:
        for line in self._stream:
            self._lines.put(line)
        LOG.info("stdin closed: no more keys (quit with a signal)")

    def poll(self, now_s: float) -> str:
        if self._lines is not None:
            keys = []
            while True:
                try:
                    keys.append("".join(self._lines.get_nowait().split()))
                except Empty:
                    return "".join(keys)
        keys = ""
        while select.select([self._stream], [], [], 0.0)[0]:
            char = self._stream.read(1)
            if not char:
                break
            keys += char
        return keys.strip()

    def close(self) -> None:
        if self._saved is not None:
            termios.tcsetattr(self._stream.fileno(), termios.TCSADRAIN, self._saved)
            self._saved = None


# -- episodes ------------------------------------------------------------------------
class Sample(NamedTuple):
    """One recorded step: the observation dict and the gripper width commanded with it (m)."""

    obs: dict[str, Any]
    gripper_command_m: float


def build_episode(samples: Sequence[Sample], cameras: Sequence[str]):
    """The `EpisodeBuffer` of a recording: ``action[t]`` = joints of ``t + 1`` + gripper command of ``t``.

    The last sample has no next state and is dropped. ``progress`` / ``is_success`` are 0 / False,
    and 1 / True on the last step: the operator saved it, so it counts as a success.

    Raises:
        RecordError: Fewer than 2 samples.
    """
    if len(samples) < 2:
        raise RecordError(f"an episode needs at least 2 samples (one step and its next state), got {len(samples)}")
    buffer = EpisodeBuffer(cameras=tuple(cameras), with_depth=False)
    last = len(samples) - 2
    for t in range(len(samples) - 1):
        action = np.append(np.asarray(samples[t + 1].obs["agent_pos"][:6], dtype=np.float32),
                           np.float32(samples[t].gripper_command_m))
        done = t == last
        buffer.add(samples[t].obs, action, {"progress": float(done), "is_success": done, "corrections": 0})
    return buffer


def env_id_of(can: str, task: str, randomized: bool) -> str:
    """``env_id`` attribute: the sim scene's Gym id under ``--can sim``, "real" on hardware."""
    if can != "sim":
        return "real"
    base = {"stack": "MecoStackCubes", "sort": "MecoSortCubes"}[task]
    return f"{base}{'Randomized' if randomized else ''}-v0"


class EpisodeWriter:
    """Numbers and writes the episodes of one dataset folder (appends after the episodes it holds).

    Args:
        out: Dataset folder (created if missing).
        attrs: Attributes every episode shares (task instruction, env_id, seed, success, control_hz).

    Raises:
        RecordError: ``out`` is not a folder, or holds episodes of another task.
    """

    def __init__(self, out: Path, attrs: Mapping[str, Any]) -> None:
        if out.exists() and not out.is_dir():
            raise RecordError(f"--out {out} exists and is not a folder")
        out.mkdir(parents=True, exist_ok=True)
        remove_part_files(out)  # a crash mid-write leaves only a hidden .part file; never a half episode
        existing = list_episodes(out)
        if existing:
            task = str(episode_info(existing[-1]).attrs.get("task"))
            if task != attrs["task"]:
                raise RecordError(f"--out {out} holds episodes of task {task!r}, this session records "
                                  f"{attrs['task']!r}; pick another --out")
        self.out, self.attrs = out, dict(attrs)
        self.next_index = 1 + max((int(p.name[8:14]) for p in existing), default=-1)
        self.saved: list[Path] = []

    def save(self, samples: Sequence[Sample], cameras: Sequence[str]) -> Path:
        """Write one episode atomically as ``episode_<next index>.h5`` and update ``summary.json``."""
        buffer = build_episode(samples, cameras)
        path = buffer.write(self.out / episode_filename(self.next_index),
                            {**self.attrs, "episode_index": self.next_index})
        self.next_index += 1
        self.saved.append(path)
        summary = {"source": "drivers.record", "env_id": self.attrs["env_id"], "task": self.attrs["task"],
                   "episodes": len(list_episodes(self.out)), "control_hz": self.attrs["control_hz"]}
        write_bytes_atomic(json.dumps(summary, indent=2).encode(), self.out / "summary.json")
        return path


# -- the session ---------------------------------------------------------------------
@dataclass(frozen=True)
class RecordConfig:
    """Parsed command line (defaults live in `build_parser`)."""

    can: str
    interface: str
    bitrate: int
    camera: int | None
    task: str
    out: Path
    hz: float
    cameras: tuple[str, ...]
    image_size: int
    keys: tuple[tuple[float, str], ...] | None
    randomized: bool
    seed: int
    sim_hand: bool
    shutdown_damping_s: float | None
    rt_priority: int | None = REALTIME_PRIORITY


class RecordResult(NamedTuple):
    """What a session did."""

    saved: list[Path]
    end: str
    """"quit", or "safety stop: <reason>"."""
    hand: ScriptedHand | None
    """The emulated hand under ``--can sim`` (its waypoints, how far along it went), else None."""


def run_recording(
    cfg: RecordConfig, gravity_model: GravityModel | None = None, arm_overrides: Mapping[str, Any] | None = None,
    out: TextIO | None = None,
) -> RecordResult:
    """Bring the arm up, enter gravity compensation, record until quit or a safety stop, shut down.

    Args:
        cfg: The session.
        gravity_model: Optional gravity model for the driver (tests reuse one).
        arm_overrides: `ArmConfig` fields replacing the command line's (tests: timeouts on a loaded machine).
        out: Where operator messages go (default stdout).
    """
    out = sys.stdout if out is None else out
    attrs = {"task": INSTRUCTIONS[cfg.task], "env_id": env_id_of(cfg.can, cfg.task, cfg.randomized), "seed": -1,
             "success": True, "control_hz": cfg.hz, "noise": 0.0}
    writer = EpisodeWriter(cfg.out, attrs)

    def make_config(channel: str):
        config = arm_config_for_bus(cfg.can, channel, cfg.interface, cfg.bitrate, cfg.hz, cfg.rt_priority,
                                    shutdown_damping_s=cfg.shutdown_damping_s)
        return replace(config, **(arm_overrides or {}))

    spec = SessionSpec(can=cfg.can, camera=cfg.camera, needs_camera=True, task=cfg.task, randomized=cfg.randomized,
                       seed=cfg.seed, warm_cameras=cfg.cameras, image_size=cfg.image_size)
    keys: KeySource = ScriptedKeys(cfg.keys) if cfg.keys is not None else TerminalKeys()
    try:
        with open_session(spec, make_config, gravity_model) as session:
            session.arm.enter_gravity_compensation()
            hand = _attach_hand(session.sim) if session.sim is not None and cfg.sim_hand else None
            print(f"gravity compensation on; {HELP}", file=out, flush=True)
            end = _record_loop(cfg, session.arm, ArmObservationSource(session.arm, session.sim, session.camera),
                               keys, writer, out)
    finally:
        keys.close()
    return RecordResult(writer.saved, end, hand)


def _attach_hand(sim: Any) -> ScriptedHand:
    """Attach the emulated hand to link6, along `SIM_HAND_PATH_M` from where link6 is."""
    hand = ScriptedHand(sim.body_com_position(HAND_BODY) + SIM_HAND_PATH_M)
    sim.set_external_force(HAND_BODY, hand)
    return hand


def _record_loop(cfg: RecordConfig, arm: ArxR5, obs_source: ArmObservationSource, keys: KeySource,
                 writer: EpisodeWriter, out: TextIO) -> str:
    """Sample at ``cfg.hz``, apply keys, save or discard episodes; returns how the session ended."""
    obs_config = ObsConfig("pixels_agent_pos", cfg.cameras, cfg.image_size, cfg.image_size)
    control, samples = EpisodeControl(), []
    gripper_m = GRIPPER_STROKE_M
    arm.set_gripper_target(gripper_m)
    period_s = 1.0 / cfg.hz
    next_s = time.monotonic()
    while True:
        if arm.fault is not None or arm.stop_requested is not None:
            reason = arm.fault.message if arm.fault is not None else arm.stop_requested
            if samples:
                print(f"discarded: the episode in progress ({len(samples)} samples)", file=out, flush=True)
            return f"safety stop: {reason}"
        for key in keys.poll(time.monotonic()):
            result = control.press(key)
            print(result.message, file=out, flush=True)
            if result.action is Action.GRIPPER:
                gripper_m = 0.0 if gripper_m > 0.5 * GRIPPER_STROKE_M else GRIPPER_STROKE_M
                arm.set_gripper_target(gripper_m)
            elif result.action is Action.SAVE:
                _save(writer, samples, cfg.cameras, out)
                samples = []
            elif result.action in (Action.DISCARD, Action.QUIT):
                samples = []
            if result.action is Action.QUIT:
                return "quit"
        if control.recording:
            samples.append(Sample(format_observation(obs_source, obs_config), gripper_m))
        next_s += period_s
        time.sleep(max(0.0, next_s - time.monotonic()))


def _save(writer: EpisodeWriter, samples: list[Sample], cameras: Sequence[str], out: TextIO) -> None:
    try:
        path = writer.save(samples, cameras)
    except (RecordError, OSError) as exc:  # the session goes on; episodes saved before are intact
        print(f"not saved: {exc}", file=out, flush=True)
        return
    print(f"saved: {path} ({len(samples) - 1} steps)", file=out, flush=True)


# -- command line --------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = OneLineErrorParser(prog="python -m drivers.record", description=__doc__.split("\n\n")[0])
    parser.add_argument("--can", default="can0", help="CAN channel (e.g. can0), or 'sim' for the virtual arm")
    parser.add_argument("--interface", default="socketcan", help="python-can interface for a real bus")
    parser.add_argument("--bitrate", type=int, default=1_000_000)
    parser.add_argument("--camera", type=int, default=None, help="OpenCV camera index (default 0; sim renders)")
    parser.add_argument("--task", choices=("stack", "sort"), required=True, help="the instruction recorded")
    parser.add_argument("--out", type=Path, required=True, help="dataset folder (episodes are appended)")
    parser.add_argument("--hz", default=10.0, help="recording rate (Hz); the policy and the envs run at 10 Hz",
                        type=bounded_float(*HZ_RANGE, "the recording rate is the policy rate"))
    parser.add_argument("--cameras", default="front", help="camera names stored (hardware: exactly one)")
    parser.add_argument("--image-size", type=int, default=96)
    parser.add_argument("--keys", default=None,
                        help="scripted keys SECONDS:KEY,... instead of stdin (e.g. 0.5:r,6:s,6.5:q)")
    parser.add_argument("--randomized", action="store_true", help="sim: randomized task scene")
    parser.add_argument("--seed", type=int, default=0, help="sim: cube start poses")
    parser.add_argument("--no-sim-hand", action="store_true", help="sim: no emulated hand pulling link6")
    parser.add_argument("--shutdown-damping-s", type=float, default=None, help="override the 2 s shutdown damping")
    parser.add_argument("--rt-priority", type=int, default=REALTIME_PRIORITY,
                        help="SCHED_FIFO priority of the control and CAN receive threads; 0 = normal scheduling")
    parser.add_argument("-v", "--verbose", action="store_true")
    return parser


def parse_args(argv: Sequence[str] | None) -> tuple[RecordConfig, bool]:
    """Parse and check the command line (raises ConfigError for values argparse cannot check)."""
    ns = build_parser().parse_args(argv)
    cameras = tuple(c for c in ns.cameras.split(",") if c)
    if ns.can != "sim" and len(cameras) != 1:
        raise ConfigError(f"--cameras: an OpenCV camera gives one image, name exactly one camera, got {cameras}")
    if ns.image_size < 8:
        raise ConfigError(f"--image-size must be >= 8 px, got {ns.image_size}")
    rt_priority = ns.rt_priority or None
    check_priority(rt_priority, "--rt-priority (0 = normal scheduling)")
    cfg = RecordConfig(
        can=ns.can, interface=ns.interface, bitrate=ns.bitrate, camera=ns.camera, task=ns.task, out=ns.out,
        hz=ns.hz, cameras=cameras, image_size=ns.image_size,
        keys=None if ns.keys is None else tuple(parse_keys(ns.keys)), randomized=ns.randomized, seed=ns.seed,
        sim_hand=not ns.no_sim_hand, shutdown_damping_s=ns.shutdown_damping_s, rt_priority=rt_priority,
    )
    return cfg, ns.verbose


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code (0 quit, 2 error, 3 safety stop)."""

    def body() -> int:
        cfg, verbose = parse_args(argv)
        configure_logging(verbose)
        result = run_recording(cfg)
        print(f"episodes_saved: {len(result.saved)}")
        print(f"end: {result.end}")
        return EXIT_SAFETY_STOP if result.end.startswith("safety stop") else EXIT_OK

    return run_command("record", body)


if __name__ == "__main__":
    sys.exit(main())
