"""Object permanence for the localiser's cube estimates at deployment.

A cube that is not in the gripper does not move, so each of its frames is another measurement of the same pose:
the memory returns the running mean of the localiser's estimates since the cube last moved. It averages out
the localiser's frame-to-frame noise and dilutes the frames in which the gripper hides the cube (the target
cube while a carried cube is aligned and lowered over it). A cube near the tcp, or one whose new estimate jumps
more than `jump_m` from its mean (picked up, pushed, dropped), restarts its mean from the current frame, so a
moving cube is passed through unchanged.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from meco_policy.errors import ShapeError
from meco_policy.model.state_targets import CUBE_FEATURE_DIM, FEATURES_PER_CUBE, WORKSPACE_CENTER_M, WORKSPACE_SCALE_M

HELD_RADIUS_M = 0.03
"""A cube whose estimated centre is this close to the tcp may be in the gripper: never averaged."""
JUMP_M = 0.008
"""An estimate this far from the cube's running mean means the cube moved: the mean restarts."""


def _positions_m(features: np.ndarray) -> np.ndarray:
    """(B, 15) cube features -> (B, 3, 3) cube positions (m)."""
    f = features.reshape(len(features), 3, FEATURES_PER_CUBE)[..., :3]
    return f * np.asarray(WORKSPACE_SCALE_M) + np.asarray(WORKSPACE_CENTER_M)


class CubeMemory:
    """Running mean of each resting cube's localiser features, per batch element; `reset` at each episode.

    Args:
        tcp_position: (7,) agent_pos (six joints, gripper width) -> (3,) tcp position (m) in the base frame.
        held_radius_m: see `HELD_RADIUS_M`.
        jump_m: see `JUMP_M`.
    """

    def __init__(self, tcp_position: Callable[[np.ndarray], np.ndarray], held_radius_m: float = HELD_RADIUS_M,
                 jump_m: float = JUMP_M) -> None:
        self.tcp_position = tcp_position
        self.held_radius_m, self.jump_m = held_radius_m, jump_m
        self._mean: np.ndarray | None = None  # (B, 3, 5) features
        self._count: np.ndarray | None = None  # (B, 3) frames averaged

    def reset(self) -> None:
        """Forget every cube (a new episode or a new batch of envs)."""
        self._mean = self._count = None

    def __call__(self, features: torch.Tensor, agent_pos: np.ndarray) -> torch.Tensor:
        """(B, 15) localiser features of this frame and (B, 7) agent_pos -> (B, 15) remembered features."""
        f = features.detach().cpu().numpy().astype(np.float64)
        if f.ndim != 2 or f.shape[1] != CUBE_FEATURE_DIM or np.shape(agent_pos) != (len(f), 7):
            raise ShapeError(f"cube memory: expected (B, {CUBE_FEATURE_DIM}) features and (B, 7) agent_pos, "
                             f"got {tuple(f.shape)} and {np.shape(agent_pos)}")
        cubes = f.reshape(len(f), 3, FEATURES_PER_CUBE)
        if self._mean is None or self._mean.shape[0] != len(f):
            self._mean, self._count = cubes.copy(), np.ones(cubes.shape[:2])
            return features
        tcp = np.stack([self.tcp_position(q) for q in np.asarray(agent_pos, dtype=np.float64)])  # (B, 3)
        pos, mean_pos = _positions_m(f), _positions_m(self._mean.reshape(len(f), -1))
        near_tcp = np.linalg.norm(pos - tcp[:, None], axis=-1) < self.held_radius_m
        moved = np.linalg.norm(pos - mean_pos, axis=-1) > self.jump_m
        restart = near_tcp | moved
        self._count = np.where(restart, 1.0, self._count + 1.0)
        self._mean = np.where(restart[..., None], cubes,
                              self._mean + (cubes - self._mean) / self._count[..., None])
        return torch.from_numpy(self._mean.reshape(len(f), -1)).to(features.dtype)
