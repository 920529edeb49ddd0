"""Cube features between the arm's base frame and a reference camera pose.

A localiser in the ``camera`` frame (`LocaliserConfig.frame`) regresses where each cube would sit in the base
frame if the camera stood at its reference pose. With the camera's true pose E (camera-to-base, from
``obs["camera"][cam]["extrinsics"]``) and the reference pose R, the map to the base frame is the rigid motion
M = E R^-1: positions p -> M p, headings turn by M's rotation about z. Distances are unchanged, so held-out
errors (mm) read the same in either frame.
"""

from __future__ import annotations

import torch

from meco_policy.errors import ShapeError
from meco_policy.model.state_targets import CUBE_FEATURE_DIM, FEATURES_PER_CUBE, feature_positions_m, with_positions_m


def _motion(extrinsics: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """(B, 4, 4) camera poses and the (4, 4) reference -> (B, 4, 4) reference-to-base motions E R^-1."""
    if extrinsics.ndim != 3 or extrinsics.shape[1:] != (4, 4) or reference.shape != (4, 4):
        raise ShapeError(f"extrinsics: expected (B, 4, 4) and a (4, 4) reference, got {tuple(extrinsics.shape)} "
                         f"and {tuple(reference.shape)}")
    if not torch.isfinite(extrinsics).all():
        raise ShapeError("extrinsics: contains non-finite values")
    return extrinsics.double() @ torch.linalg.inv(reference.double())


def _apply(features: torch.Tensor, motion: torch.Tensor) -> torch.Tensor:
    """Move (B, 15) cube features by the (B, 4, 4) rigid motions."""
    if features.ndim != 2 or features.shape[1] != CUBE_FEATURE_DIM or len(motion) != len(features):
        raise ShapeError(f"features: expected (B, {CUBE_FEATURE_DIM}) matching {len(motion)} extrinsics, "
                         f"got {tuple(features.shape)}")
    pos = feature_positions_m(features) @ motion[:, :3, :3].transpose(1, 2) + motion[:, None, :3, 3]
    f = with_positions_m(features, pos).double().reshape(len(features), 3, FEATURES_PER_CUBE)
    turn = 4.0 * torch.atan2(motion[:, 1, 0], motion[:, 0, 0])[:, None]  # features hold sin / cos of 4 yaw
    s, c = f[..., 3].clone(), f[..., 4].clone()
    f[..., 3] = s * torch.cos(turn) + c * torch.sin(turn)
    f[..., 4] = c * torch.cos(turn) - s * torch.sin(turn)
    return f.reshape(len(features), CUBE_FEATURE_DIM).to(features.dtype)


def reference_to_base(features: torch.Tensor, extrinsics: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """(B, 15) features in the reference camera's frame -> the base frame, for cameras at `extrinsics`."""
    return _apply(features, _motion(extrinsics, reference))


def base_to_reference(features: torch.Tensor, extrinsics: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """(B, 15) features in the base frame -> the reference camera's frame (the localiser's training targets)."""
    return _apply(features, torch.linalg.inv(_motion(extrinsics, reference)))
