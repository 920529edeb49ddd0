"""benchmarks/pose_from_pixels.py: PoseNet's output maps back to the poses it was trained on, noise hits positions only."""

from __future__ import annotations

import numpy as np
import torch

from _benchmark_script import load_benchmark
from meco_envs.dataset import LowDimEpisode
from meco_policy.model.localiser import CubeLocaliser
from meco_policy.pipeline.localiser_training import position_error_mm
from meco_policy.model.state_targets import cube_features, state_head_targets

pose = load_benchmark("pose_from_pixels")


def _environment_state(rng: np.random.Generator, n: int) -> np.ndarray:
    state = np.zeros((n, 3, 8), dtype=np.float32)
    state[..., 0] = rng.uniform(0.2, 0.4, (n, 3))
    state[..., 1] = rng.uniform(-0.15, 0.15, (n, 3))
    state[..., 2] = rng.uniform(0.02, 0.1, (n, 3))
    yaw = rng.uniform(-np.pi, np.pi, (n, 3))
    state[..., 3], state[..., 6] = np.cos(yaw / 2), np.sin(yaw / 2)
    state[..., 7] = 0.04
    return state.reshape(n, 24)


def test_features_to_state_inverts_the_state_head_targets():
    state = _environment_state(np.random.default_rng(0), 16)
    rebuilt = pose.features_to_state(state_head_targets(state).numpy())
    # Same positions and the same yaw up to a quarter turn: what the privileged features read.
    np.testing.assert_allclose(cube_features(rebuilt), cube_features(state), atol=1e-5)
    assert position_error_mm(state_head_targets(rebuilt).numpy(), state_head_targets(state).numpy())["mean"] < 1e-3


def test_position_noise_touches_cube_positions_only_and_keeps_the_originals():
    state = _environment_state(np.random.default_rng(1), 10)
    episode = LowDimEpisode(np.zeros((10, 7), np.float32), state.copy(), np.zeros((10, 7), np.float32), "t", 0)
    noisy = pose.with_position_noise([episode], sigma_m=0.003, copies=2, seed=0)
    assert len(noisy) == 2 and np.array_equal(episode.environment_state, state)
    diff = (noisy[0].environment_state - state).reshape(10, 3, 8)
    assert np.abs(diff[..., :3]).max() > 1e-4 and not diff[..., 3:].any()
    assert 0.002 < diff[..., :3].std() < 0.004
    assert not np.array_equal(noisy[0].environment_state, noisy[1].environment_state)


def test_localiser_maps_images_to_cube_features_that_depend_on_where_things_are():
    torch.manual_seed(0)
    net = CubeLocaliser()
    images = np.zeros((2, 96, 96, 3), np.uint8)
    images[0, 20:30, 20:30] = 255  # a bright square at two places: the output must tell them apart
    images[1, 60:70, 60:70] = 255
    out = net.locate(images)
    assert out.shape == (2, 15) and torch.isfinite(out).all()
    assert not torch.allclose(out[0], out[1])
