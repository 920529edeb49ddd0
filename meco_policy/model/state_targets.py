"""Cube features from the simulator's privileged ``environment_state`` (training-only supervision).

Per cube: x, y, z (m, world = arm base frame) and sin / cos of 4 * yaw. A cube
looks the same every quarter turn, so 4 * yaw has no wrap-around. Used by the
privileged-state baseline (`meco_policy.pipeline.privileged`) as inputs and by the
training-only state head of MECo-WAM (`meco_policy.model.modeling_meco`) as targets.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

CUBE_FIELDS = 8
"""Values per cube in ``environment_state``: x, y, z, qw, qx, qy, qz, edge length."""
FEATURES_PER_CUBE = 5
CUBE_FEATURE_DIM = 3 * FEATURES_PER_CUBE
WORKSPACE_CENTER_M = (0.28, 0.0, 0.05)
WORKSPACE_SCALE_M = (0.1, 0.1, 0.05)
"""Centre and scale that bring cube positions to about unit range (targets of the state head)."""


def cube_features(environment_state: np.ndarray, order: Sequence[int] = (0, 1, 2)) -> np.ndarray:
    """(..., 24) environment_state -> (..., 15) features of the cubes in `order`, float32."""
    cubes = np.asarray(environment_state, dtype=np.float64)
    cubes = cubes.reshape(*cubes.shape[:-1], 3, CUBE_FIELDS)[..., list(order), :]  # (..., 3, 8)
    w, x, y, z = (cubes[..., 3 + i] for i in range(4))
    yaw = np.arctan2(2.0 * (x * y + w * z), 1.0 - 2.0 * (y * y + z * z))  # heading of the cube's x axis
    feats = np.concatenate([cubes[..., :3], np.sin(4 * yaw)[..., None], np.cos(4 * yaw)[..., None]], axis=-1)
    return feats.reshape(*feats.shape[:-2], CUBE_FEATURE_DIM).astype(np.float32)


def state_head_targets(environment_state: torch.Tensor | np.ndarray) -> torch.Tensor:
    """(..., 24) environment_state -> (..., 15) cube features with positions scaled to about unit range."""
    feats = torch.as_tensor(cube_features(np.asarray(environment_state)))
    shape = feats.shape
    feats = feats.view(*shape[:-1], 3, FEATURES_PER_CUBE).clone()
    feats[..., :3] = (feats[..., :3] - torch.tensor(WORKSPACE_CENTER_M)) / torch.tensor(WORKSPACE_SCALE_M)
    return feats.view(shape)


def feature_positions_m(features: torch.Tensor) -> torch.Tensor:
    """(B, 15) cube features -> (B, 3, 3) cube positions (m, float64)."""
    pos = features.double().reshape(len(features), 3, FEATURES_PER_CUBE)[..., :3]
    return pos * torch.tensor(WORKSPACE_SCALE_M, dtype=torch.float64) + torch.tensor(WORKSPACE_CENTER_M, dtype=torch.float64)


def with_positions_m(features: torch.Tensor, positions_m: torch.Tensor) -> torch.Tensor:
    """(B, 15) cube features with their positions replaced by (B, 3, 3) `positions_m` (m), in `features`' dtype."""
    f = features.double().reshape(len(features), 3, FEATURES_PER_CUBE)
    scaled = (positions_m.double() - torch.tensor(WORKSPACE_CENTER_M, dtype=torch.float64)) / torch.tensor(
        WORKSPACE_SCALE_M, dtype=torch.float64)
    return torch.cat([scaled, f[..., 3:]], dim=-1).reshape(len(features), CUBE_FEATURE_DIM).to(features.dtype)
