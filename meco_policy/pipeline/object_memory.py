"""Object permanence for the localiser's cube estimates at deployment.

The localiser reads each frame on its own. A cube that is not in the gripper does not move, so each frame is
another measurement of the same pose: the memory gives the running mean of the estimates since the cube last
moved (more than `JUMP_M` from its mean). A cube near the tcp is passed through without touching its mean.

Optionally (`follow_grasp`) a grasped cube follows the tcp: in 30 stacking demonstrations a carried cube stays
within 0.8 mm of one point of the tcp frame, and the localiser reads carried cubes worst (8.7 mm mean against
2.8 mm on the table, `benchmarks/localiser_errors.py`). When the gripper closes with a cube's mean within
`GRASP_RADIUS_M` of the tcp, that mean is fixed in the tcp frame until the gripper opens. It cuts the carried
cube's error to 2.7 mm but cost 6 SR points in closed loop over 100 seeds (README), so it is off by default.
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
GRIPPING_WIDTH_M = (0.01, 0.07)
"""Gripper widths (m) at which it holds a cube: closed on 28-50 mm cubes, neither open (0.079) nor empty."""

_SCALE, _CENTER = np.asarray(WORKSPACE_SCALE_M), np.asarray(WORKSPACE_CENTER_M)


def _heading(pose: np.ndarray) -> float:
    """Rotation of a (4, 4) pose about the base z axis (rad)."""
    return float(np.arctan2(pose[1, 0], pose[0, 0]))


def _turn_yaw(feature: np.ndarray, angle: float) -> np.ndarray:
    """A copy of one cube's (5,) features with its heading turned by `angle` (the features hold 4 yaw)."""
    out = feature.copy()
    s, c, t = feature[3], feature[4], 4.0 * angle
    out[3], out[4] = s * np.cos(t) + c * np.sin(t), c * np.cos(t) - s * np.sin(t)
    return out


class CubeMemory:
    """Per batch element and cube: a running mean while it rests (and, with `follow_grasp`, a fixed point of the
    tcp frame while it is grasped). `reset` at each episode.

    Args:
        tcp_pose: (7,) agent_pos (six joints, gripper width) -> (4, 4) tcp pose in the base frame.
        follow_grasp: fix a grasped cube in the tcp frame; False (default) passes its readings through.
    """

    def __init__(self, tcp_pose: Callable[[np.ndarray], np.ndarray], follow_grasp: bool = False) -> None:
        self.tcp_pose = tcp_pose
        self.follow_grasp = follow_grasp
        self.reset()

    def reset(self) -> None:
        """Forget every cube (a new episode or a new batch of envs)."""
        self._mean: np.ndarray | None = None  # (B, 3, 5) features
        self._count = self._grasp = None  # (B, 3) frames averaged; (B, 3) grasped or not
        self._offset = self._grasp_heading = None  # (B, 3, 3) position in the tcp frame; (B, 3) tcp heading then

    def __call__(self, features: torch.Tensor, agent_pos: np.ndarray) -> torch.Tensor:
        """(B, 15) localiser features of this frame and (B, 7) agent_pos -> (B, 15) remembered features."""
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
            return features
        out = cubes.copy()
        for b in range(len(f)):
            pose = np.asarray(self.tcp_pose(agent_pos[b]), dtype=np.float64)
            gripping = self.follow_grasp and GRIPPING_WIDTH_M[0] < agent_pos[b, 6] < GRIPPING_WIDTH_M[1]
            out[b] = self._step(b, cubes[b], pose, gripping)
        return torch.from_numpy(out.reshape(len(f), -1)).to(features.dtype)

    def _step(self, b: int, cubes: np.ndarray, pose: np.ndarray, gripping: bool) -> np.ndarray:
        """(3, 5) features of batch element `b` this frame -> (3, 5) remembered ones."""
        tcp, rot = pose[:3, 3], pose[:3, :3]
        pos = cubes[:, :3] * _SCALE + _CENTER
        mean_pos = self._mean[b, :, :3] * _SCALE + _CENTER
        out = cubes.copy()
        if not gripping:
            released = self._grasp[b]
            self._mean[b, released], self._count[b, released] = cubes[released], 1.0
            self._grasp[b] = False
        elif not self._grasp[b].any():
            dist = np.linalg.norm(mean_pos - tcp, axis=-1)
            nearest = int(np.argmin(dist))
            if dist[nearest] < GRASP_RADIUS_M:
                self._grasp[b, nearest] = True
                self._offset[b, nearest] = rot.T @ (mean_pos[nearest] - tcp)
                self._grasp_heading[b, nearest] = _heading(pose)
        for i in range(3):
            if self._grasp[b, i]:
                carried = self._mean[b, i].copy()
                carried[:3] = (rot @ self._offset[b, i] + tcp - _CENTER) / _SCALE
                out[i] = _turn_yaw(carried, _heading(pose) - self._grasp_heading[b, i])
            elif np.linalg.norm(pos[i] - tcp) < HELD_RADIUS_M:
                continue  # approached, not grasped: this frame as read, the mean kept
            elif np.linalg.norm(pos[i] - mean_pos[i]) > JUMP_M:
                self._mean[b, i], self._count[b, i] = cubes[i], 1.0
            else:
                self._count[b, i] += 1.0
                self._mean[b, i] += (cubes[i] - self._mean[b, i]) / self._count[b, i]
                out[i] = self._mean[b, i]
        return out
