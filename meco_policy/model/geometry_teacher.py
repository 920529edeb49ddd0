"""Frozen geometry teachers: the source of the 4D tokens g0, g1, g2, gh and of the distillation targets.

Both teachers put one token on every cell of the video patch grid (``MecoConfig.patch_grid``), so token i of a
geometry slot and token i of a video slot cover the same image region.

- :class:`SimGeometryTeacher` uses what the simulator knows exactly: recorded depth (m, along the optical axis),
  intrinsics and camera-to-world extrinsics (OpenCV axes). Each pixel is back-projected to a 3D point in the
  world frame; each patch is split into ``subcells x subcells`` cells and its token concatenates the cells' mean
  points (m). A patch is valid when enough of its pixels have finite depth below ``max_depth_m``.
- :class:`VGGTTeacher` wraps the public ``vggt`` package (facebookresearch/vggt) and a local checkpoint: it reads
  the aggregator's patch tokens of one layer (final by default, as in the paper) for the frames of a chunk
  processed jointly, and average-pools them onto the patch grid. It never downloads anything.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from meco_policy.errors import ShapeError, TeacherUnavailableError, expect_shape
from meco_policy.model.configuration_meco import MecoConfig, TeacherConfig

VGGT_INSTALL_HINT = (
    "install the package with `pip install git+https://github.com/facebookresearch/vggt` and download the "
    "VGGT-1B weights (model.pt from the facebook/VGGT-1B model page) to a local file, then pass its path"
)


class GeometryTokens(NamedTuple):
    """Teacher output for a batch of frame sequences.

    Attributes:
        tokens: (B, F, N_patch, D_geo) float32.
        valid: (B, F, N_patch) bool, False where the teacher has no reliable geometry.
    """

    tokens: torch.Tensor
    valid: torch.Tensor


@dataclass(frozen=True)
class TeacherFrames:
    """What a teacher may read for B sequences of F frames (the chunk's keyframes).

    Attributes:
        pixels: (B, F, H, W, 3) uint8 RGB, or None.
        depth: (B, F, H, W) float depth in m along the optical axis, or None.
        intrinsics: (B, 3, 3) or (B, F, 3, 3) pinhole matrices (pixels), or None.
        extrinsics: (B, F, 4, 4) camera-to-world transforms (OpenCV axes, m), or None.
    """

    pixels: torch.Tensor | None = None
    depth: torch.Tensor | None = None
    intrinsics: torch.Tensor | None = None
    extrinsics: torch.Tensor | None = None


class GeometryTeacher(abc.ABC):
    """Frozen frames -> geometry tokens on the video patch grid."""

    token_dim: int
    grid_hw: tuple[int, int]

    @abc.abstractmethod
    def encode(self, frames: TeacherFrames) -> GeometryTokens:
        """Geometry tokens for every frame of every sequence."""


# ------------------------------------------------------------------------------------------------ sim
def backproject_to_world(depth_m: torch.Tensor, intrinsics: torch.Tensor, camera_to_world: torch.Tensor) -> torch.Tensor:
    """Back-project every pixel to a world-frame point.

    Pixel (u, v) with integer indices is the pixel centre (OpenCV); the camera frame has x right, y down,
    z forward, and depth is the z coordinate.

    Args:
        depth_m: (N, H, W) depth in m.
        intrinsics: (N, 3, 3) pinhole matrices.
        camera_to_world: (N, 4, 4) transforms.

    Returns:
        (N, H, W, 3) points in m, world frame.
    """
    n, h, w = depth_m.shape
    v, u = torch.meshgrid(torch.arange(h, dtype=depth_m.dtype, device=depth_m.device),
                          torch.arange(w, dtype=depth_m.dtype, device=depth_m.device), indexing="ij")
    pixels = torch.stack([u, v, torch.ones_like(u)], dim=-1).reshape(1, h * w, 3)  # (1, HW, 3)
    rays = pixels @ torch.linalg.inv(intrinsics).transpose(1, 2)  # (N, HW, 3), z = 1
    points_cam = rays * depth_m.reshape(n, h * w, 1)
    rotation, translation = camera_to_world[:, :3, :3], camera_to_world[:, :3, 3]
    points_world = points_cam @ rotation.transpose(1, 2) + translation.unsqueeze(1)
    return points_world.reshape(n, h, w, 3)


class SimGeometryTeacher(GeometryTeacher):
    """Exact simulator geometry: per-patch 3D points in the world frame.

    Args:
        config: Teacher settings (``subcells``, ``max_depth_m``, ``min_valid_fraction``).
        grid_hw: Patch grid (rows, cols), the video token grid.
        image_hw: Frame size (H, W) in pixels; must be divisible by grid * subcells.
    """

    def __init__(self, config: TeacherConfig, grid_hw: tuple[int, int], image_hw: tuple[int, int]) -> None:
        s = config.subcells
        for axis, size, cells in zip("HW", image_hw, grid_hw):
            if size % (cells * s):
                raise ShapeError(f"image_hw: {axis}={size} is not divisible by grid {cells} x subcells {s}")
        self.config, self.grid_hw, self.image_hw = config, tuple(grid_hw), tuple(image_hw)
        self.token_dim = 3 * s * s

    @classmethod
    def from_config(cls, config: MecoConfig) -> "SimGeometryTeacher":
        """Teacher on the model's patch grid and frame size."""
        return cls(config.teacher, config.patch_grid, config.tokenizer.image_hw)

    def encode_depth(self, depth_m, intrinsics, camera_to_world) -> tuple[torch.Tensor, torch.Tensor]:
        """Tokens of N independent frames.

        Args:
            depth_m: (N, H, W) float depth in m (numpy or torch).
            intrinsics: (3, 3) shared or (N, 3, 3).
            camera_to_world: (N, 4, 4).

        Returns:
            tokens (N, N_patch, 3 * subcells**2) float32 in m, valid (N, N_patch) bool.
        """
        depth = torch.as_tensor(np.asarray(depth_m) if not torch.is_tensor(depth_m) else depth_m).to(torch.float64)
        n = depth.shape[0]
        expect_shape("depth_m", tuple(depth.shape), (None, *self.image_hw))
        k = torch.as_tensor(intrinsics, dtype=torch.float64)
        k = k.expand(n, 3, 3) if k.dim() == 2 else k
        expect_shape("intrinsics", tuple(k.shape), (n, 3, 3))
        pose = torch.as_tensor(camera_to_world, dtype=torch.float64)
        expect_shape("camera_to_world", tuple(pose.shape), (n, 4, 4))
        finite = torch.isfinite(depth)
        valid_px = finite & (depth > 0) & (depth < self.config.max_depth_m)
        points = backproject_to_world(torch.where(finite, depth, torch.zeros_like(depth)), k, pose)
        return self._pool(points, valid_px)

    def _pool(self, points: torch.Tensor, valid_px: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n, h, w, _ = points.shape
        (gh, gw), s = self.grid_hw, self.config.subcells
        ch, cw = h // (gh * s), w // (gw * s)
        weight = valid_px.to(points.dtype).reshape(n, gh, s, ch, gw, s, cw)
        pts = points.reshape(n, gh, s, ch, gw, s, cw, 3)
        cell_sum = (pts * weight.unsqueeze(-1)).sum((3, 6))  # (N, gh, s, gw, s, 3)
        cell_count = weight.sum((3, 6))  # (N, gh, s, gw, s)
        patch_count = cell_count.sum((2, 4))  # (N, gh, gw)
        patch_mean = cell_sum.sum((2, 4)) / patch_count.clamp_min(1.0).unsqueeze(-1)  # (N, gh, gw, 3)
        cell_mean = cell_sum / cell_count.clamp_min(1.0).unsqueeze(-1)
        # Empty cells of a valid patch take the patch mean so the token stays a plausible point set.
        fill = patch_mean[:, :, None, :, None, :].expand_as(cell_mean)
        cell_mean = torch.where((cell_count > 0).unsqueeze(-1), cell_mean, fill)
        valid = patch_count / float(s * s * ch * cw) >= self.config.min_valid_fraction  # (N, gh, gw)
        tokens = cell_mean.permute(0, 1, 3, 2, 4, 5).reshape(n, gh * gw, s * s * 3)  # patch-major, cells row-major
        tokens = tokens * valid.reshape(n, gh * gw, 1)
        return tokens.to(torch.float32), valid.reshape(n, gh * gw)

    def encode(self, frames: TeacherFrames) -> GeometryTokens:
        """Tokens for (B, F) frames from ``depth``, ``intrinsics`` and ``extrinsics``."""
        if frames.depth is None or frames.intrinsics is None or frames.extrinsics is None:
            raise ShapeError("frames: the sim teacher needs depth, intrinsics and extrinsics")
        b, f = frames.depth.shape[:2]
        k = torch.as_tensor(frames.intrinsics)
        k = k.unsqueeze(1).expand(b, f, 3, 3) if k.dim() == 3 else k
        tokens, valid = self.encode_depth(torch.as_tensor(frames.depth).flatten(0, 1), k.flatten(0, 1),
                                          torch.as_tensor(frames.extrinsics).flatten(0, 1))
        return GeometryTokens(tokens.view(b, f, *tokens.shape[1:]), valid.view(b, f, -1))


# ----------------------------------------------------------------------------------------------- VGGT
class VGGTTeacher(GeometryTeacher):
    """Adapter over a VGGT-like model: ``model.aggregator(images) -> (tokens_per_layer, patch_start_idx)``.

    ``images`` is (B, S, 3, H, W) in [0, 1] with H, W multiples of the 14-pixel patch; each layer's tokens are
    (B, S, P, D) with the camera/register tokens before ``patch_start_idx``.

    Args:
        model: The frozen model (a ``vggt.models.vggt.VGGT`` or any module with that ``aggregator``).
        grid_hw: Output patch grid (rows, cols).
        image_size: Frames are resized to image_size x image_size.
        layer: Aggregator layer to read (-1 = final).
        token_dim: Expected token size D.
        patch_size: Pixel size of one VGGT patch.
    """

    def __init__(self, model: nn.Module, grid_hw: tuple[int, int], image_size: int = 518, layer: int = -1,
                 token_dim: int = 2048, patch_size: int = 14) -> None:
        if not hasattr(model, "aggregator"):
            raise TeacherUnavailableError("model: expected a VGGT-like module with an `aggregator` attribute")
        if image_size % patch_size:
            raise ShapeError(f"image_size: {image_size} is not a multiple of the patch size {patch_size}")
        self.model = model.eval().requires_grad_(False)
        self.grid_hw, self.image_size, self.layer = tuple(grid_hw), image_size, layer
        self.token_dim, self.patch_size = token_dim, patch_size

    @classmethod
    def from_checkpoint(cls, path: str | Path, config: MecoConfig, device: torch.device | str = "cpu") -> "VGGTTeacher":
        """Build ``vggt.models.vggt.VGGT`` and load local weights (``.pt`` state dict or ``.safetensors``).

        Raises:
            TeacherUnavailableError: the ``vggt`` package or the weights file is missing.
        """
        try:
            from vggt.models.vggt import VGGT
        except ImportError as exc:
            raise TeacherUnavailableError(f"the `vggt` package is not importable ({exc}); {VGGT_INSTALL_HINT}") from exc
        path = Path(path)
        if not path.is_file():
            raise TeacherUnavailableError(f"VGGT weights not found at {path}; {VGGT_INSTALL_HINT}")
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            state = load_file(str(path))
        else:
            state = torch.load(str(path), map_location="cpu", weights_only=True)
        model = VGGT()
        model.load_state_dict(state)
        t = config.teacher
        return cls(model.to(device), config.patch_grid, t.vggt_image_size, t.vggt_layer, t.vggt_token_dim)

    @torch.no_grad()
    def encode(self, frames: TeacherFrames) -> GeometryTokens:
        """Pool one aggregator layer's patch tokens of the F frames (processed jointly) onto the grid."""
        if frames.pixels is None:
            raise ShapeError("frames: the VGGT teacher needs pixels (B, F, H, W, 3)")
        pixels = torch.as_tensor(frames.pixels)
        if pixels.dim() != 5 or pixels.shape[-1] != 3:
            raise ShapeError(f"frames.pixels: expected (B, F, H, W, 3), got {tuple(pixels.shape)}")
        b, f, h, w, _ = pixels.shape
        device = next(self.model.parameters()).device
        x = pixels.to(device=device, dtype=torch.float32)
        x = x / 255.0 if pixels.dtype == torch.uint8 else x
        x = x.permute(0, 1, 4, 2, 3).reshape(b * f, 3, h, w)
        x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear", align_corners=False,
                          antialias=True).clamp(0.0, 1.0)
        layers, patch_start = self.model.aggregator(x.view(b, f, 3, self.image_size, self.image_size))
        tokens = layers[self.layer][:, :, patch_start:]  # (B, F, P, D)
        side = self.image_size // self.patch_size
        if tokens.shape[2] != side * side or tokens.shape[3] != self.token_dim:
            raise ShapeError(f"aggregator tokens: expected (B, F, {side * side}, {self.token_dim}) after the "
                             f"first {patch_start}, got {tuple(tokens.shape)}")
        grid = tokens.reshape(b * f, side, side, self.token_dim).permute(0, 3, 1, 2)  # (BF, D, side, side)
        pooled = F.adaptive_avg_pool2d(grid.float(), self.grid_hw)  # (BF, D, gh, gw)
        out = pooled.flatten(2).transpose(1, 2).reshape(b, f, -1, self.token_dim)
        valid = torch.ones(out.shape[:3], dtype=torch.bool, device=out.device)
        return GeometryTokens(out, valid)


def build_teacher(config: MecoConfig, vggt_checkpoint: str | Path | None = None,
                  device: torch.device | str = "cpu") -> GeometryTeacher:
    """The teacher named by ``config.teacher.kind`` (``vggt`` needs a local checkpoint path)."""
    if config.teacher.kind == "sim":
        return SimGeometryTeacher.from_config(config)
    if vggt_checkpoint is None:
        raise TeacherUnavailableError(f"teacher.kind='vggt' needs vggt_checkpoint; {VGGT_INSTALL_HINT}")
    return VGGTTeacher.from_checkpoint(vggt_checkpoint, config, device)
