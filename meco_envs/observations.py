"""Observation types: one table maps each key to its space and its formatter.

=========================  ==================================================
obs_type                   keys
=========================  ==================================================
``pixels_agent_pos``       ``pixels``, ``agent_pos`` (default)
``pixels_agent_pos_state`` ``pixels``, ``agent_pos``, ``environment_state``
``pixels_camera_agent_pos`` ``pixels``, ``camera``, ``agent_pos``
``pixels_depth_agent_pos`` ``pixels``, ``depth``, ``camera``, ``agent_pos``
``all``                    ``pixels``, ``depth``, ``camera``, ``agent_pos``, ``environment_state``
``state``                  ``agent_pos``, ``environment_state`` (no rendering)
=========================  ==================================================

* ``pixels``: {cam: uint8 (H, W, 3)}.
* ``depth``: {cam: float32 (H, W)}, metres along the optical axis.
* ``camera``: {cam: {"intrinsics": float32 (3, 3), "extrinsics": float32 (4, 4)}},
  extrinsics camera-to-world, OpenCV axes.
* ``agent_pos``: float32 (7,), six joint positions (rad) + gripper width (m).
* ``environment_state``: float32 (24,), privileged (simulator only): for cube 0, 1, 2
  in turn x, y, z (m, world = arm base frame), qw, qx, qy, qz, edge length (m);
  LeRobot's ``observation.environment_state``. See `ENV_STATE_LAYOUT`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Protocol

import numpy as np
from gymnasium import spaces

from meco_envs.errors import MecoEnvError
from robots.arx_r5 import GRIPPER_STROKE_M, JOINT_LOWER_RAD, JOINT_UPPER_RAD

OBS_TYPES: dict[str, tuple[str, ...]] = {
    "pixels_agent_pos": ("pixels", "agent_pos"),
    "pixels_agent_pos_state": ("pixels", "agent_pos", "environment_state"),
    "pixels_camera_agent_pos": ("pixels", "camera", "agent_pos"),
    "pixels_depth_agent_pos": ("pixels", "depth", "camera", "agent_pos"),
    "all": ("pixels", "depth", "camera", "agent_pos", "environment_state"),
    "state": ("agent_pos", "environment_state"),
}
ENV_STATE_LAYOUT = ("x", "y", "z", "qw", "qx", "qy", "qz", "size")
"""Per-cube fields of ``environment_state`` (cube 0, 1, 2 in turn; ``size`` = edge length, m)."""
ENV_STATE_DIM = 3 * len(ENV_STATE_LAYOUT)
MAX_DEPTH_M = 100.0
"""Upper bound of the depth space (m); the far clip plane lies well inside it."""


@dataclass(frozen=True)
class ObsConfig:
    """What the env observes.

    Attributes:
        obs_type: A key of `OBS_TYPES`.
        cameras: Camera names for the image keys.
        height: Image height (px).
        width: Image width (px).
    """

    obs_type: str
    cameras: tuple[str, ...]
    height: int
    width: int

    def __post_init__(self) -> None:
        if self.obs_type not in OBS_TYPES:
            raise MecoEnvError(f"obs_type must be one of {tuple(OBS_TYPES)}, got {self.obs_type!r}")
        if self.height < 8 or self.width < 8:
            raise MecoEnvError(f"image size must be >= 8 px, got {self.height}x{self.width}")
        if "pixels" in OBS_TYPES[self.obs_type] and not self.cameras:
            raise MecoEnvError(f"obs_type {self.obs_type!r} needs at least one camera")

    @property
    def keys(self) -> tuple[str, ...]:
        """Observation keys of this configuration."""
        return OBS_TYPES[self.obs_type]


class ObsSource(Protocol):
    """What formatters read from (the env)."""

    def render_camera(self, name: str, height: int | None = None, width: int | None = None) -> np.ndarray: ...
    def render_depth(self, name: str, height: int | None = None, width: int | None = None) -> np.ndarray: ...
    def camera_params(self, name: str, height: int | None = None, width: int | None = None) -> tuple[np.ndarray, np.ndarray]: ...
    def agent_pos(self) -> np.ndarray: ...
    def environment_state(self) -> np.ndarray: ...


def agent_pos_space() -> spaces.Box:
    """Box of the six joint limits (rad) and the gripper stroke (m)."""
    low = np.append(JOINT_LOWER_RAD, 0.0).astype(np.float32)
    high = np.append(JOINT_UPPER_RAD, GRIPPER_STROKE_M).astype(np.float32)
    # The measured state may overshoot limits slightly under contact forces.
    margin = np.float32(0.05)
    return spaces.Box(low - margin, high + margin, dtype=np.float32)


def _pixels_space(cfg: ObsConfig) -> spaces.Dict:
    return spaces.Dict({c: spaces.Box(0, 255, (cfg.height, cfg.width, 3), np.uint8) for c in cfg.cameras})


def _depth_space(cfg: ObsConfig) -> spaces.Dict:
    return spaces.Dict(
        {c: spaces.Box(0.0, MAX_DEPTH_M, (cfg.height, cfg.width), np.float32) for c in cfg.cameras}
    )


MAX_INTRINSIC_PX = 1e5
"""Bound of the intrinsics entries (px): focal lengths of very narrow cameras stay below it."""
MAX_SCENE_EXTENT_M = 10.0
"""Bound (m) of camera and cube positions; the table plane keeps cubes from falling away."""


def _camera_space(cfg: ObsConfig) -> spaces.Dict:
    one = spaces.Dict({
        "intrinsics": spaces.Box(0.0, MAX_INTRINSIC_PX, (3, 3), np.float32),
        "extrinsics": spaces.Box(-MAX_SCENE_EXTENT_M, MAX_SCENE_EXTENT_M, (4, 4), np.float32),
    })
    return spaces.Dict({c: one for c in cfg.cameras})


def _env_state_space(cfg: ObsConfig) -> spaces.Box:
    per_cube_high = np.array([MAX_SCENE_EXTENT_M] * 3 + [1.0] * 4 + [1.0], dtype=np.float32)
    high = np.tile(per_cube_high, 3)
    return spaces.Box(-high, high, dtype=np.float32)


def _fmt_pixels(src: ObsSource, cfg: ObsConfig) -> dict[str, np.ndarray]:
    return {c: src.render_camera(c, cfg.height, cfg.width) for c in cfg.cameras}


def _fmt_depth(src: ObsSource, cfg: ObsConfig) -> dict[str, np.ndarray]:
    return {c: src.render_depth(c, cfg.height, cfg.width) for c in cfg.cameras}


def _fmt_camera(src: ObsSource, cfg: ObsConfig) -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for c in cfg.cameras:
        k, pose = src.camera_params(c, cfg.height, cfg.width)
        out[c] = {"intrinsics": k.astype(np.float32), "extrinsics": pose.astype(np.float32)}
    return out


OBS_KEYS: dict[str, tuple[Callable[[ObsConfig], spaces.Space], Callable[[ObsSource, ObsConfig], Any]]] = {
    "pixels": (_pixels_space, _fmt_pixels),
    "depth": (_depth_space, _fmt_depth),
    "camera": (_camera_space, _fmt_camera),
    "agent_pos": (lambda cfg: agent_pos_space(), lambda src, cfg: src.agent_pos()),
    "environment_state": (_env_state_space, lambda src, cfg: src.environment_state()),
}


def observation_space(cfg: ObsConfig) -> spaces.Dict:
    """The Dict space of configuration `cfg`."""
    return spaces.Dict({key: OBS_KEYS[key][0](cfg) for key in cfg.keys})


def format_observation(src: ObsSource, cfg: ObsConfig) -> dict[str, Any]:
    """Build the observation dict of configuration `cfg` from `src`."""
    return {key: OBS_KEYS[key][1](src, cfg) for key in cfg.keys}
