"""Bring-up shared by `robot_loop.run_arm` and `robot_loop.record`: bus or virtual arm, camera, started driver.

`open_session` does, in this order: build the virtual arm (``can == "sim"``) on a fresh virtual
channel, open the OpenCV camera, build the driver, render each simulated camera once (the first
render creates the GL context), start the virtual motors, then start the driver under
`drivers.safety.SignalStop`. On the way out it closes the driver (damping, then disable), the
camera and the virtual arm, and logs whether a virtual motor was still enabled.
"""

from __future__ import annotations

import logging
import os
import uuid
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import Any, Callable, Iterator, NamedTuple

import numpy as np

from drivers import virtual_arm
from drivers.arm import ArxR5, GravityModel
from drivers.config import ArmConfig, BusConfig
from drivers.errors import SourceError
from drivers.safety import SignalStop

LOG = logging.getLogger(__name__)

# Read by OpenCV when it is first imported (in OpenCvCamera): one clear error line instead of V4L2 warnings.
os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")

SIM_MOTOR_TIMEOUT_S = 1.0
SIM_FEEDBACK_TIMEOUT_S = 0.25
"""Under ``--can sim`` the motors are threads of this process: when the shared CPU starves them, their
replies stop for everyone at once. Hardware keeps the driver's 50 ms default."""


class OpenCvCamera:
    """An OpenCV capture device delivering RGB frames.

    Args:
        index: Camera index (``/dev/videoN``).
    """

    def __init__(self, index: int) -> None:
        import cv2

        self._cv2 = cv2
        self._capture = cv2.VideoCapture(index)
        if not self._capture.isOpened():
            self._capture.release()
            raise SourceError(f"cannot open camera {index} (no /dev/video{index} or it is busy)")
        self.index = index

    def read(self, height: int, width: int) -> np.ndarray:
        """One RGB frame uint8 (H, W, 3).

        Raises:
            SourceError: The camera delivered no frame.
        """
        ok, frame_bgr = self._capture.read()
        if not ok or frame_bgr is None:
            raise SourceError(f"camera {self.index} delivered no frame")
        frame = self._cv2.cvtColor(frame_bgr, self._cv2.COLOR_BGR2RGB)
        return self._cv2.resize(frame, (width, height), interpolation=self._cv2.INTER_AREA)

    def close(self) -> None:
        self._capture.release()


def arm_config_for_bus(
    can: str,
    channel: str,
    interface: str,
    bitrate: int,
    hz: float,
    rt_priority: int | None,
    dry_run: bool = False,
    shutdown_damping_s: float | None = None,
    watchdog_damp_s: float | None = None,
) -> ArmConfig:
    """Driver configuration of a command line (only what it changes; ``can == "sim"`` relaxes two timeouts)."""
    bus = BusConfig(interface="virtual" if can == "sim" else interface, channel=channel, bitrate=bitrate,
                    receive_priority=rt_priority)
    cfg = ArmConfig(bus=bus, send_torque=not dry_run, first_segment_s=1.0 / hz, control_priority=rt_priority)
    if can == "sim":
        cfg = replace(cfg, feedback_timeout_s=SIM_FEEDBACK_TIMEOUT_S, motor_comm_timeout_s=SIM_MOTOR_TIMEOUT_S)
    if shutdown_damping_s is not None:
        cfg = replace(cfg, shutdown_damping_s=shutdown_damping_s)
    if watchdog_damp_s is not None:
        cfg = replace(cfg, watchdog_damp_s=watchdog_damp_s)
    return cfg


@dataclass(frozen=True)
class SessionSpec:
    """What to bring up.

    Attributes:
        can: CAN channel, or "sim" for the virtual arm.
        camera: OpenCV camera index, or None (0 on hardware; the simulator renders under sim).
        needs_camera: Whether images are needed at all.
        task: Task scene of the virtual arm ("stack", "sort"), or None for the bare arm.
        randomized: Randomized task scene (sim).
        seed: Cube start poses / randomization (sim).
        warm_cameras: Simulated cameras rendered once before the driver starts.
        image_size: Side of that warm-up render (px).
    """

    can: str
    camera: int | None
    needs_camera: bool
    task: str | None = None
    randomized: bool = False
    seed: int = 0
    warm_cameras: tuple[str, ...] = ()
    image_size: int = 96


class Session(NamedTuple):
    """A started arm, with its virtual arm (sim) and camera when there are any."""

    arm: ArxR5
    sim: Any | None
    camera: OpenCvCamera | None


@contextmanager
def open_session(
    spec: SessionSpec, make_config: Callable[[str], ArmConfig], gravity_model: GravityModel | None = None
) -> Iterator[Session]:
    """Bring the arm up and yield it started; tear everything down in the safe order.

    SIGINT / SIGTERM are caught from before the first enable until after the final disable: during
    start-up they abort it (damped, then disabled), while running they latch damping, and during the
    shutdown damping they are ignored, so a second Ctrl-C cannot cut the shutdown short.

    Args:
        spec: What to bring up.
        make_config: Channel -> driver configuration (the channel is a fresh virtual one under sim).
        gravity_model: Optional gravity model for the driver (tests reuse one).
    """
    sim = camera = None
    channel = spec.can
    try:
        if spec.can == "sim":
            channel = f"sim-{uuid.uuid4().hex[:8]}"
            # The virtual motors share this process (and its CPU) with the driver, the renderer and the
            # policy; a generous motor timeout keeps a descheduled process from looking like a dead bus.
            # They keep normal priority, unlike the driver's threads. Under SCHED_FIFO, two runs side by
            # side each tripped the 1 s target watchdog in their 8th episode: the policy's thread sent
            # nothing for 1 s, most likely starved by the physics thread catching up after falling behind.
            sim = virtual_arm.VirtualArm(virtual_arm.VirtualArmConfig(
                channel=channel, task=spec.task, randomized=spec.randomized, seed=spec.seed,
                comm_timeout_s=SIM_MOTOR_TIMEOUT_S))
        if spec.needs_camera and (spec.camera is not None or sim is None):
            camera = OpenCvCamera(0 if spec.camera is None else spec.camera)
        arm = ArxR5(make_config(channel), gravity_model=gravity_model)
        if sim is not None:
            for name in spec.warm_cameras:  # the first render creates the GL context: not inside a control period
                sim.render(name, spec.image_size, spec.image_size)
            # Started only now: the unpowered virtual arm slumps under gravity (as a real one would), and a
            # start caught mid-fall can trip the ramp's 0.2 rad guard; loading the gravity model takes a while.
            sim.start()
        with SignalStop(lambda name: arm.request_stop(f"{name} received")):
            try:
                arm.start()
                yield Session(arm, sim, camera)
            finally:
                arm.close()
    finally:
        if camera is not None:
            camera.close()
        if sim is not None:
            sim.stop()
            enabled = sorted(m for m, on in sim.motor_enabled().items() if on)
            if enabled:
                LOG.error("virtual motors still enabled at exit: %s", enabled)
            else:
                LOG.info("virtual motors at exit: all disabled")


__all__ = ["OpenCvCamera", "SIM_FEEDBACK_TIMEOUT_S", "SIM_MOTOR_TIMEOUT_S", "Session", "SessionSpec",
           "arm_config_for_bus", "open_session"]
