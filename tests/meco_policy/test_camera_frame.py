"""Camera-frame cube features: the map to the base frame is the camera's motion from its reference pose, and a
camera-frame localiser trains, saves its reference and needs each frame's pose at deployment."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from meco_policy.errors import ConfigError, ShapeError
from meco_policy.model.camera_frame import base_to_reference, reference_to_base
from meco_policy.model.configuration_meco import LocaliserConfig
from meco_policy.model.localiser import WEIGHTS_FILE, CubeLocaliser, load_localiser, save_localiser
from meco_policy.model.state_targets import state_head_targets
from meco_policy.pipeline.localiser_training import load_localiser_frames, reference_pose

from _policy_fixtures import write_synthetic_dataset


def _pose(yaw: float, t: tuple[float, float, float]) -> torch.Tensor:
    c, s = np.cos(yaw), np.sin(yaw)
    pose = torch.eye(4, dtype=torch.float64)
    pose[:2, :2] = torch.tensor([[c, -s], [s, c]])
    pose[:3, 3] = torch.tensor(t)
    return pose


def _features(rng: np.random.Generator, n: int) -> torch.Tensor:
    state = np.zeros((n, 3, 8))
    state[..., 0], state[..., 1], state[..., 2] = rng.uniform(0.2, 0.4, (n, 3)), rng.uniform(-0.1, 0.1, (n, 3)), 0.022
    yaw = rng.uniform(-np.pi, np.pi, (n, 3))
    state[..., 3], state[..., 6], state[..., 7] = np.cos(yaw / 2), np.sin(yaw / 2), 0.044
    return state_head_targets(state.reshape(n, 24))


def test_a_camera_at_its_reference_pose_changes_nothing_and_the_maps_invert():
    rng = np.random.default_rng(0)
    feats, ref = _features(rng, 4), _pose(0.3, (0.7, 0.0, 0.6))
    same = ref.expand(4, 4, 4)
    torch.testing.assert_close(reference_to_base(feats, same, ref), feats, atol=1e-6, rtol=0)
    moved = torch.stack([_pose(0.3 + 0.02 * i, (0.7 + 0.01 * i, 0.005, 0.6)) for i in range(4)])
    round_trip = reference_to_base(base_to_reference(feats, moved, ref), moved, ref)
    torch.testing.assert_close(round_trip, feats, atol=1e-6, rtol=0)


def test_a_shifted_camera_shifts_the_base_positions_by_its_shift_and_turns_the_headings():
    rng = np.random.default_rng(1)
    feats, ref = _features(rng, 1), _pose(0.0, (0.7, 0.0, 0.6))
    shifted = _pose(0.0, (0.72, -0.01, 0.6))[None]
    out = reference_to_base(feats, shifted, ref).view(3, 5)
    torch.testing.assert_close((out[:, :2] - feats.view(3, 5)[:, :2]) * 0.1,
                               torch.tensor([[0.02, -0.01]] * 3), atol=1e-6, rtol=0)
    turned = reference_to_base(feats, _pose(0.1, (0.7, 0.0, 0.6))[None] @ torch.linalg.inv(ref) @ ref, ref).view(3, 5)
    before = torch.atan2(feats.view(3, 5)[:, 3], feats.view(3, 5)[:, 4])
    after = torch.atan2(turned[:, 3], turned[:, 4])
    torch.testing.assert_close(torch.remainder(after - before, 2 * np.pi), torch.full((3,), 0.4), atol=1e-5, rtol=0)


def test_a_camera_frame_localiser_keeps_its_reference_and_needs_each_frames_pose(tmp_path):
    cfg = LocaliserConfig(channels=8, keypoints=4, frame="camera")
    net = CubeLocaliser(cfg)
    ref = _pose(0.0, (0.7, 0.0, 0.6))
    net.reference_extrinsics.copy_(ref)
    save_localiser(net, tmp_path / WEIGHTS_FILE)
    loaded = load_localiser(tmp_path / WEIGHTS_FILE, cfg)
    torch.testing.assert_close(loaded.reference_extrinsics, ref)
    frames = np.random.default_rng(0).integers(0, 255, (2, 96, 96, 3), dtype=np.uint8)
    with pytest.raises(ShapeError, match="camera pose"):
        loaded.locate(frames)
    at_ref = loaded.locate(frames, ref.expand(2, 4, 4).numpy())
    torch.testing.assert_close(at_ref, loaded(torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255), atol=1e-5,
                               rtol=0)
    moved = loaded.locate(frames, _pose(0.0, (0.75, 0.0, 0.6)).expand(2, 4, 4).numpy())
    torch.testing.assert_close((moved - at_ref).view(2, 3, 5)[..., 0], torch.full((2, 3), 0.5), atol=1e-5, rtol=0)
    with pytest.raises(ShapeError):
        loaded.locate(frames, np.full((2, 4, 4), np.nan))
    with pytest.raises(ConfigError):
        LocaliserConfig(frame="pixels")


def test_training_targets_are_in_the_reference_cameras_frame(tmp_path):
    data = write_synthetic_dataset(tmp_path / "ds", episodes=2, length=10)
    paths = sorted(data.glob("episode_*.h5"))
    ref = reference_pose(paths, "front")
    base = load_localiser_frames(paths, "front", 2).targets
    same = load_localiser_frames(paths, "front", 2, ref, "camera").targets  # the synthetic camera never moves
    np.testing.assert_allclose(same, base, atol=1e-5)
    other = ref.copy()
    other[0, 3] += 0.05  # a camera 5 cm further along x sees each cube where one 5 cm further along would be
    shifted = load_localiser_frames(paths, "front", 2, other, "camera").targets
    np.testing.assert_allclose((shifted - base).reshape(-1, 3, 5)[..., 0], 0.5, atol=1e-5)
    assert json.dumps(ref.tolist())  # a plain (4, 4) float pose


def test_auto_frame_picks_image_only_when_the_recorded_camera_moves(tmp_path):
    import h5py

    from meco_policy.model.configuration_meco import MecoConfig
    from meco_policy.pipeline.run_assets import camera_moves, resolve_localiser_frame

    data = write_synthetic_dataset(tmp_path / "ds", episodes=3, length=4)
    cfg = MecoConfig.create("tiny", "fastwam", **{"localiser.frame": "auto"})
    assert not camera_moves(data, "front")
    assert resolve_localiser_frame(cfg, data, "front").localiser.frame == "world"
    with h5py.File(sorted(data.glob("episode_*.h5"))[1], "r+") as f:
        f["camera/front/extrinsics"][:, 0, 3] += 0.01  # a camera 1 cm away in one episode
    assert camera_moves(data, "front")
    assert resolve_localiser_frame(cfg, data, "front").localiser.frame == "image"
    fixed = MecoConfig.create("tiny", "fastwam", **{"localiser.frame": "world"})
    assert resolve_localiser_frame(fixed, data, "front").localiser.frame == "world"  # only auto is resolved
    with pytest.raises(ConfigError, match="auto"):
        CubeLocaliser(LocaliserConfig(frame="auto"))
