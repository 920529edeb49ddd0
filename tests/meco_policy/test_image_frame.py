"""Image-frame cube features: a pixel and a height lift to the point OpenCV projects to that pixel, a moved camera
moves the lifted point with it, and an image-frame localiser trains, and deploys on each frame's calibration."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from _policy_fixtures import SMALL_MODEL, looking_down_pose, small_train_config, write_synthetic_dataset
from meco_policy import load_policy
from meco_policy.errors import ConfigError, ShapeError
from meco_policy.model.configuration_meco import LocaliserConfig
from meco_policy.model.image_frame import MAX_RAY_M, image_to_base
from meco_policy.model.localiser import CubeLocaliser, frames_to_input
from meco_policy.model.state_targets import WORKSPACE_CENTER_M, WORKSPACE_SCALE_M, state_head_targets
from meco_policy.pipeline.localiser_training import load_localiser_frames, train_localiser
from meco_policy.pipeline.training import train

HW = (96, 128)
K = np.array([[110.0, 0.0, 63.5], [0.0, 110.0, 47.5], [0.0, 0.0, 1.0]])
LOCALISER_ON = {**SMALL_MODEL, "localiser.enabled": True, "localiser.train_minutes": 0.02, "localiser.channels": 8,
                "localiser.keypoints": 4, "localiser.frame_stride": 2, "localiser.frame": "image"}


def _cubes(rng: np.random.Generator, n: int) -> torch.Tensor:
    state = np.zeros((n, 3, 8))
    state[..., 0], state[..., 1] = rng.uniform(0.2, 0.4, (n, 3)), rng.uniform(-0.1, 0.1, (n, 3))
    state[..., 2] = rng.choice([0.022, 0.066, 0.11], (n, 3))
    yaw = rng.uniform(-np.pi, np.pi, (n, 3))
    state[..., 3], state[..., 6], state[..., 7] = np.cos(yaw / 2), np.sin(yaw / 2), 0.044
    return state_head_targets(state.reshape(n, 24)).double()


def _as_image_features(feats: torch.Tensor, pose: np.ndarray) -> torch.Tensor:
    """What a perfect image-frame localiser reads: OpenCV's projection of each centre, and the height."""
    f = feats.clone().view(-1, 3, 5)
    pos = (f[..., :3] * torch.tensor(WORKSPACE_SCALE_M) + torch.tensor(WORKSPACE_CENTER_M)).reshape(-1, 3).numpy()
    to_cam = np.linalg.inv(pose)
    pix, _ = cv2.projectPoints(pos, cv2.Rodrigues(to_cam[:3, :3])[0], to_cam[:3, 3], K, None)
    pix = torch.from_numpy(pix.reshape(-1, 3, 2))
    f[..., 0] = 2 * pix[..., 0] / (HW[1] - 1) - 1
    f[..., 1] = 2 * pix[..., 1] / (HW[0] - 1) - 1
    return f.view(-1, 15)


def _calib(pose: np.ndarray, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.from_numpy(K).expand(n, 3, 3), torch.from_numpy(pose).expand(n, 4, 4)


def test_a_pixel_and_a_height_lift_to_the_point_opencv_projects_there():
    rng = np.random.default_rng(0)
    feats, pose = _cubes(rng, 6), looking_down_pose()
    lifted = image_to_base(_as_image_features(feats, pose), *_calib(pose, 6), HW)
    torch.testing.assert_close(lifted, feats, atol=1e-6, rtol=0)


def test_the_same_reading_from_a_moved_camera_lifts_to_a_moved_point():
    rng = np.random.default_rng(1)
    feats, pose = _cubes(rng, 2), looking_down_pose()
    reading = _as_image_features(feats, pose)
    moved = pose.copy()
    moved[:3, 3] += [0.02, -0.01, 0.0]  # slid along the table: every ray shifts by the same amount
    shift = (image_to_base(reading, *_calib(moved, 2), HW) - feats).view(2, 3, 5)
    torch.testing.assert_close(shift[..., :2] * 0.1, torch.tensor([0.02, -0.01], dtype=torch.float64).expand(2, 3, 2),
                               atol=1e-6, rtol=0)
    torch.testing.assert_close(shift[..., 2:], torch.zeros(2, 3, 3, dtype=torch.float64), atol=1e-9, rtol=0)
    raised = pose.copy()
    raised[2, 3] += 0.05  # higher up: the same pixel's ray now meets the same plane further away
    far = image_to_base(reading, *_calib(raised, 2), HW).view(2, 3, 5)
    cam_y = pose[1, 3]
    assert ((far[..., 1] * 0.1 - cam_y).abs() > (feats.view(2, 3, 5)[..., 1] * 0.1 - cam_y).abs()).all()


def test_a_reading_above_the_horizon_stays_finite_and_bad_calibrations_are_refused():
    pose = looking_down_pose()
    up = torch.zeros(1, 15, dtype=torch.float64)
    up.view(1, 3, 5)[..., 1] = -5.0  # far above the top edge: the ray points at the sky
    lifted = image_to_base(up, *_calib(pose, 1), HW).view(3, 5)
    pos = lifted[:, :3] * torch.tensor(WORKSPACE_SCALE_M, dtype=torch.float64) + torch.tensor(WORKSPACE_CENTER_M,
                                                                                         dtype=torch.float64)
    assert torch.isfinite(lifted).all() and ((pos - torch.from_numpy(pose[:3, 3])).norm(dim=-1) <= MAX_RAY_M + 1e-6).all()
    with pytest.raises(ShapeError, match="non-finite"):
        image_to_base(up, torch.full((1, 3, 3), np.nan, dtype=torch.float64), _calib(pose, 1)[1], HW)
    with pytest.raises(ShapeError, match="calibration"):
        image_to_base(up, *_calib(pose, 2), HW)
    with pytest.raises(ShapeError, match="features"):
        image_to_base(up[:, :14], *_calib(pose, 1), HW)


def test_an_image_frame_localiser_lifts_its_readings_and_needs_the_intrinsics():
    net = CubeLocaliser(LocaliserConfig(channels=8, keypoints=4, frame="image"))
    frames = np.random.default_rng(0).integers(0, 255, (2, *HW, 3), dtype=np.uint8)
    pose = looking_down_pose()
    with pytest.raises(ShapeError, match="pose and intrinsics"):
        net.locate(frames, pose)
    out = net.locate(frames, pose, K)  # one calibration for the batch
    want = image_to_base(net(frames_to_input(frames)).double(), *_calib(pose, 2), HW).float()
    torch.testing.assert_close(out, want)
    torch.testing.assert_close(net.locate(frames, np.stack([pose] * 2), np.stack([K] * 2)), out)


def test_image_frame_training_compares_lifted_readings_with_base_frame_targets(tmp_path):
    data = write_synthetic_dataset(tmp_path / "ds", episodes=3, length=12, camera_pose=looking_down_pose())
    paths = sorted(data.glob("episode_*.h5"))
    frames = load_localiser_frames(paths, "front", 2, frame="image")
    np.testing.assert_allclose(frames.targets, load_localiser_frames(paths, "front", 2).targets)
    assert frames.intrinsics.shape == (len(frames.images), 3, 3) and frames.extrinsics.shape == (len(frames.images), 4, 4)
    np.testing.assert_allclose(frames.extrinsics[0], looking_down_pose())
    cfg = LocaliserConfig(channels=8, keypoints=4, frame="image", train_minutes=0.01, batch_size=8)
    net, log = train_localiser(frames, frames, cfg, seed=0, quiet=True)
    assert log["steps"] > 0 and np.isfinite(log["held_out_mm"]["mean"])
    windowed = LocaliserConfig(channels=8, keypoints=4, frame="image", train_minutes=0.01, batch_size=8,
                               peak_window=2, cube_keypoints=True)
    net, log = train_localiser(frames, frames, windowed, seed=0, quiet=True)
    assert log["steps"] > 0 and np.isfinite(log["held_out_mm"]["mean"]) and net.peak_window_on  # on after warm-up
    with pytest.raises(ConfigError, match="reference"):
        load_localiser_frames(paths, "front", 2, np.eye(4), frame="image")


def test_an_image_frame_run_reads_the_calibration_from_the_observation(tmp_path):
    pose = looking_down_pose()
    dataset = write_synthetic_dataset(tmp_path / "ds", episodes=3, length=30, camera_pose=pose)
    cfg = small_train_config(dataset, tmp_path / "run", steps=2, model_overrides=json.dumps(LOCALISER_ON))
    policy = load_policy(train(cfg, quiet=True).run_dir)
    assert policy.reads_camera_pose
    rng = np.random.default_rng(0)
    obs = {"agent_pos": rng.uniform(-0.3, 0.3, size=7).astype(np.float32),
           "pixels": {"front": rng.integers(0, 255, size=(96, 96, 3), dtype=np.uint8)}}
    intrinsics = np.array([[115.2, 0, 48], [0, 115.2, 48], [0, 0, 1]])
    with pytest.raises(ShapeError, match="intrinsics"):
        policy.prepare_inputs({**obs, "camera": {"front": {"extrinsics": pose}}})
    at_pose = policy.prepare_inputs({**obs, "camera": {"front": {"extrinsics": pose, "intrinsics": intrinsics}}}).state
    moved = pose.copy()
    moved[0, 3] += 0.01
    shifted = policy.prepare_inputs({**obs, "camera": {"front": {"extrinsics": moved, "intrinsics": intrinsics}}}).state
    cube_x = [7 + 5 * i for i in range(3)]  # a0: 7 joints, then (x, y, z, sin, cos) per cube in workspace units
    torch.testing.assert_close(shifted[0, cube_x] - at_pose[0, cube_x], torch.full((3,), 0.1), atol=1e-4, rtol=0)
    from robot_loop import run_arm

    run = run_arm.with_policy_obs_type(run_arm.RunConfig(), policy)
    assert run.obs_type == run_arm.CAMERA_POSE_OBS_TYPE  # run_arm asks the virtual arm for its camera too
    policy.reset()
    assert np.isfinite(policy.select_action(run_arm.dummy_observation(run))).all()  # its warm-up observation


def test_cube_pixels_are_opencvs_projection_and_lift_back_to_the_cubes():
    from meco_policy.model.image_frame import cube_pixels

    rng = np.random.default_rng(1)
    feats, pose = _cubes(rng, 5), looking_down_pose()
    pixels = cube_pixels(feats, *_calib(pose, 5), HW)
    expected = _as_image_features(feats, pose).view(-1, 3, 5)[..., :2]
    torch.testing.assert_close(pixels, expected, atol=1e-6, rtol=0)  # far below a pixel; OpenCV rounds otherwise
    read = feats.clone().view(-1, 3, 5)
    read[..., :2] = pixels
    torch.testing.assert_close(image_to_base(read.view(-1, 15), *_calib(pose, 5), HW), feats, atol=1e-6, rtol=0)


def _gaussian_log_maps(pixels: torch.Tensor, grid_hw: tuple[int, int], sigma: float, keypoints: int = 4) -> torch.Tensor:
    """(B, K, gh, gw) log-softmax maps whose first three are Gaussians about `pixels` (B, 3, 2) in [-1, 1]."""
    gh, gw = grid_hw
    col, row = (pixels[..., 0] + 1) / 2 * (gw - 1), (pixels[..., 1] + 1) / 2 * (gh - 1)
    d2 = (torch.arange(gw).view(1, 1, 1, gw) - col[..., None, None]) ** 2 + \
        (torch.arange(gh).view(1, 1, gh, 1) - row[..., None, None]) ** 2
    cubes = torch.log_softmax(-d2.flatten(2) / (2 * sigma ** 2), -1).view(len(pixels), 3, gh, gw)
    return torch.cat([cubes, torch.full((len(pixels), keypoints - 3, gh, gw), -np.log(gh * gw))], 1).float()


def test_the_cube_map_loss_is_zero_on_the_cubes_pixels_and_grows_with_the_distance_from_them():
    from meco_policy.model.image_frame import cube_pixels
    from meco_policy.pipeline.localiser_training import MAP_SIGMA_CELLS, LocaliserFrames, cube_map_loss

    rng = np.random.default_rng(2)
    feats, pose = _cubes(rng, 4), looking_down_pose()
    frames = LocaliserFrames(np.zeros((4, *HW, 3), np.uint8), feats.float().numpy(),
                             np.broadcast_to(K, (4, 3, 3)).copy(), np.broadcast_to(pose, (4, 4, 4)).copy())
    idx, grid = np.arange(4), (HW[0] // 4, HW[1] // 4)
    pixels = cube_pixels(feats, *_calib(pose, 4), HW)
    cell = 2.0 / (grid[1] - 1)
    losses = [cube_map_loss(_gaussian_log_maps(pixels + torch.tensor([off * cell, 0.0]), grid, MAP_SIGMA_CELLS),
                            frames, idx) for off in (0, 1, 3)]
    assert losses[0].shape == (4,) and losses[0].abs().max() < 1e-3
    assert (losses[1] > 0.5).all() and (losses[2] > 2 * losses[1]).all()


def test_a_localiser_trained_with_the_map_loss_puts_its_cube_maps_nearer_the_cubes(tmp_path):
    from meco_policy.pipeline.localiser_training import cube_map_loss, readout_with_maps

    data = write_synthetic_dataset(tmp_path / "ds", episodes=3, length=12, camera_pose=looking_down_pose())
    frames = load_localiser_frames(sorted(data.glob("episode_*.h5")), "front", 2, frame="image")
    idx = np.arange(len(frames.images))

    def map_loss_after(weight: float) -> float:
        cfg = LocaliserConfig(channels=8, keypoints=4, frame="image", train_minutes=0.02, batch_size=8, lr=2e-2,
                              cube_keypoints=True, map_loss=weight)
        net, log = train_localiser(frames, frames, cfg, seed=0, quiet=True)
        assert log["steps"] > 0 and np.isfinite(log["held_out_mm"]["mean"])
        with torch.no_grad():
            return cube_map_loss(readout_with_maps(net, frames, idx)[1], frames, idx).mean().item()

    with_loss, without = map_loss_after(1.0), map_loss_after(0.0)
    assert with_loss < 0.8 * without
    with pytest.raises(ConfigError, match="cube_keypoints"):
        LocaliserConfig(frame="image", map_loss=0.01)
    with pytest.raises(ConfigError, match="map_loss"):
        LocaliserConfig(frame="image", cube_keypoints=True, map_loss=-1.0)
