"""Geometry teachers: exact back-projection on a synthetic camera, patch pooling/validity, VGGT plumbing."""

import math

import numpy as np
import pytest
import torch
from torch import nn

from meco_policy.errors import ShapeError, TeacherUnavailableError
from meco_policy.model.configuration_meco import MecoConfig, TeacherConfig
from meco_policy.model.geometry_teacher import (
    SimGeometryTeacher, TeacherFrames, VGGTTeacher, backproject_to_world, build_teacher,
)

K = torch.tensor([[50.0, 0.0, 15.5], [0.0, 50.0, 15.5], [0.0, 0.0, 1.0]])


def _pose(yaw_rad=0.0, t=(0.0, 0.0, 0.0)):
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    pose = torch.eye(4, dtype=torch.float64)
    pose[:3, :3] = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    pose[:3, 3] = torch.tensor(t)
    return pose


def test_backprojection_inverts_the_pinhole_projection():
    depth = torch.full((1, 32, 32), 2.0, dtype=torch.float64)
    pose = _pose(0.3, (0.1, -0.2, 0.5))
    pts = backproject_to_world(depth, K.double()[None], pose[None])
    # re-project pixel (u=20, v=7) back into the camera
    p_world = pts[0, 7, 20]
    p_cam = pose[:3, :3].T @ (p_world - pose[:3, 3])
    uvw = K.double() @ p_cam
    torch.testing.assert_close(uvw[:2] / uvw[2], torch.tensor([20.0, 7.0], dtype=torch.float64))
    torch.testing.assert_close(p_cam[2], torch.tensor(2.0, dtype=torch.float64))


def test_sim_tokens_are_patch_mean_points_in_world_frame():
    teacher = SimGeometryTeacher(TeacherConfig(subcells=1), grid_hw=(2, 2), image_hw=(32, 32))
    depth = np.full((1, 32, 32), 1.0, np.float32)
    tokens, valid = teacher.encode_depth(depth, K, _pose(t=(1.0, 2.0, 3.0))[None])
    assert tokens.shape == (1, 4, 3) and valid.all()
    # top-left patch: pixels u, v in 0..15 -> mean x = (7.5 - 15.5) / 50 * 1 m, shifted by the translation
    torch.testing.assert_close(tokens[0, 0], torch.tensor([1.0 - 0.16, 2.0 - 0.16, 4.0]))
    torch.testing.assert_close(tokens[0, 3], torch.tensor([1.0 + 0.16, 2.0 + 0.16, 4.0]))
    # translating the camera moves every token by the same offset: relations are frame-consistent
    moved, _ = teacher.encode_depth(depth, K, _pose(t=(0.0, 0.0, 0.0))[None])
    torch.testing.assert_close(tokens - moved, torch.tensor([1.0, 2.0, 3.0]).expand(1, 4, 3))


def test_sim_validity_and_subcell_filling():
    cfg = TeacherConfig(subcells=2, max_depth_m=5.0, min_valid_fraction=0.5)
    teacher = SimGeometryTeacher(cfg, grid_hw=(2, 2), image_hw=(32, 32))
    depth = np.full((1, 32, 32), 1.0, np.float32)
    depth[0, :16, 16:] = np.inf  # top-right patch: no depth
    depth[0, 16:, :16] = 9.0  # bottom-left patch: beyond max depth
    depth[0, 16:24, 16:24] = 0.0  # bottom-right patch: one of four subcells empty (75 % valid)
    tokens, valid = teacher.encode_depth(depth, K, _pose()[None])
    assert valid.tolist() == [[True, False, False, True]]
    assert tokens.shape == (1, 4, 12) and torch.isfinite(tokens).all()
    assert torch.count_nonzero(tokens[0, 1]) == 0
    cells = tokens[0, 3].view(4, 3)
    torch.testing.assert_close(cells[0], cells[1:].mean(0))  # the empty cell takes the patch mean


def test_sim_encode_batches_frames_and_checks_inputs():
    config = MecoConfig.create("tiny", "meco")
    teacher = build_teacher(config)
    assert teacher.token_dim == config.teacher.geometry_dim == 12
    frames = TeacherFrames(depth=torch.ones(2, 4, 96, 96), intrinsics=K.expand(2, 3, 3),
                           extrinsics=torch.eye(4).expand(2, 4, 4, 4))
    out = teacher.encode(frames)
    assert out.tokens.shape == (2, 4, 16, 12) and out.valid.shape == (2, 4, 16)
    with pytest.raises(ShapeError, match="needs depth"):
        teacher.encode(TeacherFrames(pixels=torch.zeros(1, 4, 96, 96, 3, dtype=torch.uint8)))
    with pytest.raises(ShapeError, match="depth_m"):
        teacher.encode_depth(np.ones((1, 48, 96)), K, torch.eye(4)[None])


class TinyAggregatorModel(nn.Module):
    """Random stand-in with VGGT's aggregator interface: (B, S, 3, H, W) in [0, 1] -> ([layers], start)."""

    def __init__(self, dim=8, patch=14, special=5):
        super().__init__()
        self.patch, self.special = patch, special
        self.aggregator = self._aggregate
        self.embed = nn.Conv2d(3, dim // 2, patch, stride=patch)
        self.calls = []

    def _aggregate(self, images):
        b, s, _, h, w = images.shape
        self.calls.append((tuple(images.shape), float(images.min()), float(images.max())))
        x = self.embed(images.flatten(0, 1)).flatten(2).transpose(1, 2).view(b, s, -1, self.embed.out_channels)
        frame_mean = x.mean(1, keepdim=True).expand_as(x)  # "global" attention across frames
        tokens = torch.cat([x, frame_mean], -1)  # (B, S, P, dim), frame + global halves like VGGT
        special = torch.zeros(b, s, self.special, tokens.shape[-1])
        layer = torch.cat([special, tokens], 2)
        return [layer * 0.5, layer], self.special


def test_vggt_adapter_pools_patch_tokens_onto_the_grid():
    torch.manual_seed(0)
    model = TinyAggregatorModel()
    teacher = VGGTTeacher(model, grid_hw=(2, 2), image_size=56, layer=-1, token_dim=8)
    pixels = torch.randint(0, 256, (2, 3, 32, 32, 3), dtype=torch.uint8)
    out = teacher.encode(TeacherFrames(pixels=pixels))
    assert out.tokens.shape == (2, 3, 4, 8) and out.valid.all()
    shape, lo, hi = model.calls[-1]
    assert shape == (2, 3, 3, 56, 56) and 0.0 <= lo and hi <= 1.0
    # reference: the final layer's 4x4 patch map averaged in 2x2 blocks, token 1 = grid row 0, column 1
    layers, start = model.aggregator(torch.nn.functional.interpolate(
        pixels.flatten(0, 1).permute(0, 3, 1, 2).float() / 255.0, size=(56, 56), mode="bilinear",
        align_corners=False, antialias=True).clamp(0, 1).view(2, 3, 3, 56, 56))
    patch_map = layers[-1][:, :, start:].view(2, 3, 4, 4, 8)
    torch.testing.assert_close(out.tokens[:, :, 1], patch_map[:, :, 0:2, 2:4].mean((2, 3)))
    half = VGGTTeacher(model, grid_hw=(2, 2), image_size=56, layer=0, token_dim=8).encode(TeacherFrames(pixels=pixels))
    torch.testing.assert_close(half.tokens, out.tokens * 0.5)


def test_vggt_adapter_checks_token_size_and_reports_missing_package(tmp_path):
    teacher = VGGTTeacher(TinyAggregatorModel(), grid_hw=(2, 2), image_size=56, token_dim=16)
    with pytest.raises(ShapeError, match="aggregator tokens"):
        teacher.encode(TeacherFrames(pixels=torch.zeros(1, 2, 32, 32, 3, dtype=torch.uint8)))
    config = MecoConfig.create("tiny", "meco", teacher={"kind": "vggt"})
    with pytest.raises(TeacherUnavailableError, match="pip install"):
        build_teacher(config, vggt_checkpoint=tmp_path / "model.pt")
    with pytest.raises(TeacherUnavailableError, match="needs vggt_checkpoint"):
        build_teacher(config)
