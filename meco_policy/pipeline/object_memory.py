"""Object permanence for the localiser's cube estimates at deployment.

The localiser reads each frame on its own. A cube that is not in the gripper does not move, so each frame is
another measurement of the same pose: the memory gives the running mean of the estimates since the cube last
moved (more than `JUMP_M` from its mean). A cube near the tcp is passed through without touching its mean.

Optionally (`follow_grasp`) a grasped cube follows the tcp: in 30 stacking demonstrations a carried cube stays
within 0.8 mm of one point of the tcp frame, and the localiser reads carried cubes worst (8.7 mm mean against
2.8 mm on the table, `benchmarks/localiser_errors.py`). A grasp is the fingers stopped short of the width the
policy last commanded (`BLOCKED_M`: a cube is between them); when one starts with a cube's mean within
`GRASP_RADIUS_M` of the tcp, that mean is fixed in the tcp frame until they are let go. It cuts the carried
cube's error to 2.7 mm. In closed loop it cost 6 SR points over 100 seeds on the clean stack while the tcp's
heading was read from its approach axis (which points down and has none); read from the finger axis, it gives the
memory alone's SR on the randomized stack (README). Off by default.

`anchor_grasp` follows the grasp with the joints alone. It puts the grasped cube on the tcp's approach axis,
where the demonstrations hold it (within 0.4 mm: the fingers centre it along their closing axis and the grasp
aims at its centre), and keeps only the reading's depth along that axis, so the image's lateral error is not
frozen into the carried pose. A policy's grasp can sit off that axis along the fingers' width by its own aiming
error, which this does not see. A cube let go stays where the tcp
left it (its support's reading no longer matters) until it is grasped again or `LOST_FRAMES` readings in a row
put it more than `LOST_M` away: it fell.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from meco_policy.errors import ShapeError
from meco_policy.model.state_targets import CUBE_FEATURE_DIM, FEATURES_PER_CUBE, WORKSPACE_CENTER_M, WORKSPACE_SCALE_M

HELD_RADIUS_M = 0.03
"""A cube whose estimated centre is this close to the tcp may be about to be grasped: never averaged."""
GRASP_RADIUS_M = 0.02
"""The gripper closing with a cube's centre this close to the tcp grasps it (the demonstrations hold cubes about
10 mm from the tcp; neighbouring cubes stand at least 25 mm away)."""
JUMP_M = 0.008
"""An estimate this far from the cube's running mean means the cube moved: the mean restarts."""
LOST_M = 0.03
"""A released cube read this far from where the tcp left it (a cube on a cube is read 15 mm off on average on the
randomized stack; one that fell off lies 40 mm lower) ..."""
LOST_FRAMES = 3
"""... this many frames in a row has fallen: the running mean restarts from the reading."""
GRIPPING_WIDTH_M = (0.01, 0.07)
"""Gripper widths (m) at which it holds a cube: closed on 28-50 mm cubes, neither open (0.079) nor empty."""
BLOCKED_M = 0.005
"""Given the commanded gripper width, the fingers hold something while they are commanded this much narrower than
they are (a cube stops them; an empty or half-open gripper reaches its command) ..."""
SETTLED_M = 0.001
"""... and a grasp starts once they have also stopped: the width moved less than this since the last frame."""

_SCALE, _CENTER = np.asarray(WORKSPACE_SCALE_M), np.asarray(WORKSPACE_CENTER_M)


def _heading(pose: np.ndarray) -> float:
    """Rotation of a (4, 4) tcp pose about the base z axis (rad), read from its finger axis (y): the x axis is the
    approach axis, which points straight down in a top-down grasp and has no heading."""
    return float(np.arctan2(pose[1, 1], pose[0, 1]))


def _turn_yaw(feature: np.ndarray, angle: float) -> np.ndarray:
    """A copy of one cube's (5,) features with its heading turned by `angle` (the features hold 4 yaw)."""
    out = feature.copy()
    s, c, t = feature[3], feature[4], 4.0 * angle
    out[3], out[4] = s * np.cos(t) + c * np.sin(t), c * np.cos(t) - s * np.sin(t)
    return out


class CubeMemory:
    """Per batch element and cube: a running mean while it rests (and, with `follow_grasp` or `anchor_grasp`, a
    fixed point of the tcp frame while it is grasped). `reset` at each episode.

    Args:
        tcp_pose: (7,) agent_pos (six joints, gripper width) -> (4, 4) tcp pose in the base frame.
        follow_grasp: fix a grasped cube in the tcp frame where it was read at the grasp; False (default)
            passes its readings through.
        anchor_grasp: fix a grasped cube on the tcp's approach axis, and keep a released one where the tcp
            left it (module docstring). Implies following the grasp.
    """

    def __init__(self, tcp_pose: Callable[[np.ndarray], np.ndarray], follow_grasp: bool = False,
                 anchor_grasp: bool = False) -> None:
        self.tcp_pose = tcp_pose
        self.follow_grasp = follow_grasp or anchor_grasp
        self.anchor_grasp = anchor_grasp
        self.reset()

    def reset(self) -> None:
        """Forget every cube (a new episode or a new batch of envs)."""
        self._mean: np.ndarray | None = None  # (B, 3, 5) features
        self._count = self._grasp = None  # (B, 3) frames averaged; (B, 3) grasped or not
        self._offset = self._grasp_heading = None  # (B, 3, 3) position in the tcp frame; (B, 3) tcp heading then
        self._anchored = self._misses = None  # (B, 3) left by the tcp and not yet lost; (B, 3) far readings in a row
        self._last_carried: np.ndarray | None = None  # (B, 3, 5) each cube's features when last grasped
        self._width: np.ndarray | None = None  # (B,) last frame's gripper width

    def __call__(self, features: torch.Tensor, agent_pos: np.ndarray,
                 commanded_width: np.ndarray | None = None) -> torch.Tensor:
        """(B, 15) localiser features of this frame, (B, 7) agent_pos and the (B,) gripper width last commanded
        (None: unknown) -> (B, 15) remembered features.

        With the command, a grasp is the fingers stopped short of it (`BLOCKED_M`); without it, a width in
        `GRIPPING_WIDTH_M`, which also takes a half-open gripper, or a small cube's open one, for a grasp."""
        f = features.detach().cpu().numpy().astype(np.float64)
        agent_pos = np.asarray(agent_pos, dtype=np.float64)
        if f.ndim != 2 or f.shape[1] != CUBE_FEATURE_DIM or agent_pos.shape != (len(f), 7):
            raise ShapeError(f"cube memory: expected (B, {CUBE_FEATURE_DIM}) features and (B, 7) agent_pos, "
                             f"got {tuple(f.shape)} and {agent_pos.shape}")
        cubes = f.reshape(len(f), 3, FEATURES_PER_CUBE)
        if self._mean is None or self._mean.shape[0] != len(f):
            self._mean, self._count = cubes.copy(), np.ones((len(f), 3))
            self._grasp = np.zeros((len(f), 3), dtype=bool)
            self._offset, self._grasp_heading = np.zeros((len(f), 3, 3)), np.zeros((len(f), 3))
            self._anchored, self._misses = np.zeros((len(f), 3), dtype=bool), np.zeros((len(f), 3))
            self._last_carried = cubes.copy()
            self._width = agent_pos[:, 6].copy()
            return features
        if commanded_width is not None:
            commanded_width = np.asarray(commanded_width, dtype=np.float64).reshape(-1)
            if commanded_width.shape != (len(f),):
                raise ShapeError(f"cube memory: expected ({len(f)},) commanded widths, got {commanded_width.shape}")
        out = cubes.copy()
        for b in range(len(f)):
            pose = np.asarray(self.tcp_pose(agent_pos[b]), dtype=np.float64)
            command = None if commanded_width is None else float(commanded_width[b])
            out[b] = self._step(b, cubes[b], pose, self._gripping(b, float(agent_pos[b, 6]), command))
        return torch.from_numpy(out.reshape(len(f), -1)).to(features.dtype)

    def _gripping(self, b: int, width: float, command: float | None) -> bool:
        """Whether the fingers of batch element `b` hold something at `width` this frame, commanded to `command`."""
        settled = abs(width - self._width[b]) < SETTLED_M
        self._width[b] = width
        if not self.follow_grasp:
            return False
        if command is None:
            return GRIPPING_WIDTH_M[0] < width < GRIPPING_WIDTH_M[1]
        return width - command > BLOCKED_M and (settled or bool(self._grasp[b].any()))

    def _step(self, b: int, cubes: np.ndarray, pose: np.ndarray, gripping: bool) -> np.ndarray:
        """(3, 5) features of batch element `b` this frame -> (3, 5) remembered ones."""
        tcp, rot = pose[:3, 3], pose[:3, :3]
        pos = cubes[:, :3] * _SCALE + _CENTER
        mean_pos = self._mean[b, :, :3] * _SCALE + _CENTER
        out = cubes.copy()
        if not gripping:
            released = self._grasp[b]
            if self.anchor_grasp:
                self._mean[b, released] = self._last_carried[b, released]  # where the closed gripper last held it
                self._anchored[b, released], self._misses[b, released] = True, 0.0
            else:
                self._mean[b, released], self._count[b, released] = cubes[released], 1.0
            self._grasp[b] = False
        elif not self._grasp[b].any():
            nearest, offset = self._grasped(mean_pos, tcp, rot)
            if nearest is not None:
                self._grasp[b, nearest], self._anchored[b, nearest] = True, False
                self._offset[b, nearest] = offset
                self._grasp_heading[b, nearest] = _heading(pose)
        for i in range(3):
            if self._grasp[b, i]:
                out[i] = self._last_carried[b, i] = self._carried(b, i, pose)
            elif self._anchored[b, i]:
                far = np.linalg.norm(pos[i] - mean_pos[i]) > LOST_M
                self._misses[b, i] = self._misses[b, i] + 1.0 if far else 0.0
                if self._misses[b, i] >= LOST_FRAMES:
                    self._anchored[b, i] = False
                    self._mean[b, i], self._count[b, i] = cubes[i], 1.0
                else:
                    out[i] = self._mean[b, i]
            elif np.linalg.norm(pos[i] - tcp) < HELD_RADIUS_M:
                continue  # approached, not grasped: this frame as read, the mean kept
            elif np.linalg.norm(pos[i] - mean_pos[i]) > JUMP_M:
                self._mean[b, i], self._count[b, i] = cubes[i], 1.0
            else:
                self._count[b, i] += 1.0
                self._mean[b, i] += (cubes[i] - self._mean[b, i]) / self._count[b, i]
                out[i] = self._mean[b, i]
        return out

    def _carried(self, b: int, i: int, pose: np.ndarray) -> np.ndarray:
        """(5,) features of grasped cube `i` of batch element `b` when the tcp is at `pose`."""
        carried = self._mean[b, i].copy()
        carried[:3] = (pose[:3, :3] @ self._offset[b, i] + pose[:3, 3] - _CENTER) / _SCALE
        return _turn_yaw(carried, _heading(pose) - self._grasp_heading[b, i])

    def _grasped(self, mean_pos: np.ndarray, tcp: np.ndarray, rot: np.ndarray
                 ) -> tuple[int, np.ndarray] | tuple[None, None]:
        """The cube the closing gripper takes and its position in the tcp frame, or (None, None)."""
        offsets = (mean_pos - tcp) @ rot  # rows: rot.T @ (p - tcp)
        if self.anchor_grasp:
            lateral = np.linalg.norm(offsets[:, 1:], axis=-1)  # the tcp's x axis is the approach axis
            nearest = int(np.argmin(lateral))
            if lateral[nearest] < GRASP_RADIUS_M and abs(offsets[nearest, 0]) < 2 * GRASP_RADIUS_M:
                return nearest, np.array([offsets[nearest, 0], 0.0, 0.0])
            return None, None
        dist = np.linalg.norm(offsets, axis=-1)
        nearest = int(np.argmin(dist))
        return (nearest, offsets[nearest]) if dist[nearest] < GRASP_RADIUS_M else (None, None)
