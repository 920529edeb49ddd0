"""Cube features between the arm's base frame and the image: where each cube's centre falls, and its height.

An ``image``-frame localiser (`LocaliserConfig.frame`) reads per cube (u, v, z, sin 4yaw, cos 4yaw): the pixel of
its centre, normalised to [-1, 1] over the pixel centres as the localiser's coordinate grid is, and its height z
(workspace units, as in `state_targets`). Lifting to the base frame intersects that pixel's camera ray with the
horizontal plane at z, using each frame's intrinsics and extrinsics (OpenCV axes, camera-to-base). The depth
along the viewing ray, which one view reads worst, then comes from the calibration and the height (a few
discrete levels for resting cubes) instead of from the cube's apparent size. Headings stay in the base frame.
"""

from __future__ import annotations

import torch

from meco_policy.errors import ShapeError
from meco_policy.model.state_targets import CUBE_FEATURE_DIM, FEATURES_PER_CUBE, feature_positions_m, with_positions_m

MAX_RAY_M = 3.0
"""Longest lift along a camera ray (m): a reading at or above the horizon stays finite."""


def _check(features: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor) -> None:
    b = len(features)
    if features.ndim != 2 or features.shape[1] != CUBE_FEATURE_DIM:
        raise ShapeError(f"features: expected (B, {CUBE_FEATURE_DIM}), got {tuple(features.shape)}")
    if intrinsics.shape != (b, 3, 3) or extrinsics.shape != (b, 4, 4):
        raise ShapeError(f"calibration: expected ({b}, 3, 3) intrinsics and ({b}, 4, 4) extrinsics, got "
                         f"{tuple(intrinsics.shape)} and {tuple(extrinsics.shape)}")
    if not (torch.isfinite(intrinsics).all() and torch.isfinite(extrinsics).all()):
        raise ShapeError("calibration: contains non-finite values")


def image_to_base(features: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor,
                  image_hw: tuple[int, int]) -> torch.Tensor:
    """(B, 15) image-frame features -> (B, 15) base-frame features: each pixel's ray meets the plane at its z.

    Differentiable: training lifts the localiser's readings and takes its loss in the base frame.

    Args:
        intrinsics: (B, 3, 3) pinhole matrices (pixels) at `image_hw`.
        extrinsics: (B, 4, 4) camera-to-base poses, OpenCV axes (z forward).
        image_hw: The images' (height, width).

    Raises:
        ShapeError: mismatched shapes or a non-finite calibration.
    """
    _check(features, intrinsics, extrinsics)
    f = features.double().reshape(len(features), 3, FEATURES_PER_CUBE)
    h, w = image_hw
    pix = torch.stack([(f[..., 0] + 1.0) * (w - 1) / 2.0, (f[..., 1] + 1.0) * (h - 1) / 2.0,
                       torch.ones_like(f[..., 0])], dim=-1)
    ray = pix @ torch.linalg.inv(intrinsics.double()).transpose(1, 2) @ extrinsics.double()[:, :3, :3].transpose(1, 2)
    origin = extrinsics.double()[:, None, :3, 3]
    height = feature_positions_m(features)[..., 2]  # the z feature is scaled as a base-frame z
    down = torch.clamp(ray[..., 2], max=-1e-6)  # a ray at or above the horizon never meets the plane
    reach = torch.clamp((height - origin[..., 2]) / down, 0.0, None)
    reach = torch.minimum(reach, MAX_RAY_M / ray.norm(dim=-1))
    return with_positions_m(features, origin + reach[..., None] * ray)


def cube_pixels(features: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor,
                image_hw: tuple[int, int]) -> torch.Tensor:
    """(B, 15) base-frame features -> (B, 3, 2) each cube centre's pixel (u, v), normalised to [-1, 1] over the
    pixel centres as `image_to_base` reads them (float64; a centre at depth 0 gives no finite pixel, one behind
    the camera a mirrored one).

    Raises:
        ShapeError: mismatched shapes or a non-finite calibration.
    """
    _check(features, intrinsics, extrinsics)
    ext = extrinsics.double()
    in_camera = (feature_positions_m(features) - ext[:, None, :3, 3]) @ ext[:, :3, :3]  # R^T (p - t), row form
    pix = in_camera @ intrinsics.double().transpose(1, 2)
    h, w = image_hw
    u, v = pix[..., 0] / pix[..., 2], pix[..., 1] / pix[..., 2]
    return torch.stack([2.0 * u / (w - 1) - 1.0, 2.0 * v / (h - 1) - 1.0], dim=-1)
