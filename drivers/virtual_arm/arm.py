"""`VirtualArm`: the emulated arm's life cycle, its motor/physics thread, and its state for tests.

This file joins the parts and runs them: it builds the scene (`meco_envs.arm_scene.ArmScene`, the
virtual arm's one interface to the env), the physics (`drivers.virtual_arm.physics`), the motors'
protocol (`drivers.virtual_arm.motors`) and the cameras (`drivers.virtual_arm.camera`), owns the bus
and the lock, and runs one thread that answers frames until each physics step is due, then steps.
Fault injection is mixed in from `drivers.virtual_arm.faults`.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Iterable

import can
import mujoco
import numpy as np

from drivers.damiao import MitCommand, MotorError
from drivers.errors import ConfigError, NotConnected
from drivers.motors import ranges_for_motors
from drivers.realtime import promote_current_thread
from drivers.virtual_arm.camera import VirtualCamera
from drivers.virtual_arm.config import VirtualArmConfig, VirtualArmStats
from drivers.virtual_arm.faults import FaultInjection
from drivers.virtual_arm.motors import MotorProtocol
from drivers.virtual_arm.physics import ArmPhysics, ExternalWrench
from meco_envs.arm_scene import ArmScene

LOG = logging.getLogger(__name__)

_MAX_CATCH_UP_STEPS = 250
"""Physics steps run back to back to catch up with wall-clock time after a stall (0.5 s at 2 ms)."""
_MAX_DRAIN_S = 0.005
"""Longest a due physics step waits while queued frames are still being answered (s)."""


class VirtualArm(FaultInjection):
    """The emulated arm; run it in a background thread with ``with VirtualArm(cfg) as sim:``.

    Args:
        config: Settings (bus channel, scene, timeouts, start pose).
    """

    def __init__(self, config: VirtualArmConfig | None = None) -> None:
        self.config = cfg = config or VirtualArmConfig()
        self._scene = ArmScene(cfg.task, cfg.randomized, cfg.seed)
        ranges = ranges_for_motors(cfg.motor_models, cfg.model_ranges, cfg.range_overrides_by_id)
        self._physics = ArmPhysics(self._scene.model, cfg, ranges)
        self.model, self.data = self._physics.model, self._physics.data
        self._metrics_every_steps = max(1, round(ArmScene.METRICS_PERIOD_S / self.model.opt.timestep))
        self._lock = threading.RLock()
        self._camera = VirtualCamera(self._scene, self._physics, self._lock)
        self._rng = np.random.default_rng(cfg.seed)
        self._protocol = MotorProtocol(ranges, cfg, self._physics, self._rng, self._send)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._bus: can.BusABC | None = None
        self._counts = dict(frames_tx=0, steps=0, skips=0)
        self._physics.reset(cfg.initial_qpos_rad, cfg.initial_gripper_width_m,
                            lambda data: self._scene.place_cubes(data, self._rng))

    # -- life cycle ------------------------------------------------------------------
    def start(self) -> None:
        """Join the bus and start the motor/physics thread.

        Raises:
            NotConnected: python-can cannot open the interface.
        """
        if self._thread is not None:
            return
        try:
            self._bus = can.Bus(interface=self.config.interface, channel=self.config.channel)
        except (can.CanError, OSError, ValueError) as exc:
            raise NotConnected(f"virtual arm cannot join {self.config.interface}:{self.config.channel}: {exc}") from exc
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="virtual-arm", daemon=True)
        self._thread.start()

    @property
    def motor_thread(self) -> threading.Thread | None:
        """The motor/physics thread while it runs (for its scheduling policy)."""
        return self._thread

    def stop(self) -> None:
        """Stop the thread, answer the frames already queued (a driver's last disable), leave the bus (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._bus is not None:
            self._drain()
            self._bus.shutdown()
            self._bus = None
        self._camera.close()

    def __enter__(self) -> VirtualArm:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    # -- main loop -------------------------------------------------------------------
    def _run(self) -> None:
        promote_current_thread(self.config.realtime_priority, "virtual arm")
        dt = self.model.opt.timestep
        t0 = time.monotonic()
        steps_done = 0
        while not self._stop.is_set():
            due_s = t0 + (steps_done + 1) * dt
            self._serve_until(due_s)
            behind = int((time.monotonic() - t0) / dt) - steps_done
            if behind > _MAX_CATCH_UP_STEPS:
                # Hopelessly behind (process stalled for > 0.5 s): skip ahead instead of a long burst.
                with self._lock:
                    self._counts["skips"] += behind - 1
                steps_done += behind - 1
            with self._lock:
                self._physics_step()
            steps_done += 1

    def _serve_until(self, due_s: float) -> None:
        """Answer frames and release delayed replies until ``due_s`` (monotonic)."""
        bus = self._bus
        while bus is not None and not self._stop.is_set():
            now_s = time.monotonic()
            with self._lock:
                self._protocol.release_pending(now_s)
            wake_s = min([due_s] + [p[0] for p in self._protocol.pending])
            timeout_s = max(wake_s - now_s, 0.0)
            try:
                # After the step is due, still drain what already arrived (timeout 0) so a pause of
                # this thread does not make the motors time out on commands that are sitting queued.
                message = bus.recv(timeout=timeout_s)
            except can.CanError as exc:
                LOG.error("virtual arm lost its bus: %s", exc)
                self._stop.set()
                return
            if message is None:
                if time.monotonic() >= due_s:
                    return
                continue
            with self._lock:
                self._protocol.handle(message, time.monotonic())
            if time.monotonic() >= due_s + _MAX_DRAIN_S:
                return

    def _drain(self) -> None:
        """Handle every frame still queued on the bus, without stepping the physics."""
        while True:
            try:
                message = self._bus.recv(timeout=0.0)
            except can.CanError:
                return
            if message is None:
                return
            with self._lock:
                self._protocol.handle(message, time.monotonic())

    def _physics_step(self) -> None:
        self._protocol.expire(time.monotonic())
        self._physics.step(self._protocol.motors.values())
        self._counts["steps"] += 1
        if self._counts["steps"] % self._metrics_every_steps == 0:
            self._scene.update_metrics(self.data)

    def _send(self, arbitration_id: int, data: bytes, is_error_frame: bool = False) -> None:
        bus = self._bus
        if bus is None:
            return
        message = can.Message(
            arbitration_id=arbitration_id, data=data, is_extended_id=False, is_error_frame=is_error_frame
        )
        try:
            bus.send(message)
        except can.CanError as exc:
            LOG.warning("virtual arm could not send a frame: %s", exc)
            return
        self._counts["frames_tx"] += 1

    # -- state access ----------------------------------------------------------------
    def joint_positions(self) -> np.ndarray:
        """True joint positions (6,) rad from the physics."""
        with self._lock:
            return self._physics.joint_positions()

    def gripper_width(self) -> float:
        """True gripper opening (m) from the physics."""
        with self._lock:
            return self._physics.gripper_width()

    def motor_errors(self) -> dict[int, MotorError]:
        """Error code each emulated motor reports."""
        with self._lock:
            return {m: motor.error for m, motor in self._protocol.motors.items()}

    def motor_enabled(self) -> dict[int, bool]:
        """Whether each emulated motor is enabled."""
        with self._lock:
            return {m: motor.enabled for m, motor in self._protocol.motors.items()}

    def last_commands(self) -> dict[int, MitCommand]:
        """Latest MIT command each motor accepted."""
        with self._lock:
            return {m: motor.command for m, motor in self._protocol.motors.items()}

    def command_history(self, motor_id: int) -> list[tuple[float, MitCommand]]:
        """Last accepted MIT commands of a motor with their monotonic arrival times (oldest first)."""
        with self._lock:
            return self._protocol.select([motor_id])[0].history.items()

    def stats(self) -> VirtualArmStats:
        """Counters since construction."""
        with self._lock:
            c, p = self._counts, self._protocol.counts
            return VirtualArmStats(
                p["frames_rx"], c["frames_tx"], p["mit"], p["undecodable"], c["steps"], c["skips"], p["timeouts"]
            )

    def task_metrics(self):
        """`meco_envs.tasks.TaskMetrics` of the task scene so far (None for the bare arm)."""
        with self._lock:
            return self._scene.metrics()

    def environment_state(self) -> np.ndarray:
        """Privileged cube state float32 (24,) as the env reports it (task scenes only)."""
        if self.config.task is None:
            raise ConfigError("environment_state needs a task scene (VirtualArmConfig.task)")
        with self._lock:
            return self._scene.environment_state(self.data)

    def set_joint_positions(self, q_rad: Iterable[float], gripper_width_m: float | None = None) -> None:
        """Teleport the arm (tests), zeroing its velocity."""
        with self._lock:
            self._physics.set_joint_positions(np.asarray(list(q_rad), dtype=float), gripper_width_m)

    def set_external_force(self, body: str, wrench_fn: ExternalWrench | None) -> None:
        """Apply ``wrench_fn``'s wrench to ``body`` before every physics step (``xfrc_applied``); None removes it.

        Raises:
            ConfigError: The model has no body named ``body``.
        """
        body_id = self._physics.require(mujoco.mjtObj.mjOBJ_BODY, body)
        with self._lock:
            self._physics.set_external_force(body_id, wrench_fn)

    def body_com_position(self, body: str) -> np.ndarray:
        """Centre of mass (3,) m of ``body`` in the world frame, from the physics."""
        body_id = self._physics.require(mujoco.mjtObj.mjOBJ_BODY, body)
        with self._lock:
            return self.data.xipos[body_id].copy()

    def external_wrench(self, body: str) -> np.ndarray:
        """The wrench (6,) currently applied to ``body`` (force N, torque N m, world frame)."""
        body_id = self._physics.require(mujoco.mjtObj.mjOBJ_BODY, body)
        with self._lock:
            return self.data.xfrc_applied[body_id].copy()

    # -- cameras ---------------------------------------------------------------------
    def camera_names(self) -> list[str]:
        """Cameras of the scene."""
        return self._camera.names()

    def render(self, camera: str, height: int, width: int) -> np.ndarray:
        """RGB image uint8 (H, W, 3) from a scene camera (call from one thread only)."""
        return self._camera.render(camera, height, width)

    def render_depth(self, camera: str, height: int, width: int) -> np.ndarray:
        """Depth float32 (H, W) in metres from a scene camera."""
        return self._camera.render_depth(camera, height, width)

    def camera_params(self, camera: str, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
        """Intrinsics (3, 3) and camera-to-world extrinsics (4, 4), OpenCV axes."""
        return self._camera.camera_params(camera, height, width)


__all__ = ["VirtualArm"]
