"""CubeMemory: a resting cube's estimates are averaged, a moving or held cube's pass through unchanged."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from meco_policy.errors import ShapeError
from meco_policy.model.state_targets import WORKSPACE_CENTER_M, WORKSPACE_SCALE_M
from meco_policy.pipeline.object_memory import CubeMemory

FAR_TCP = np.array([0.3, 0.0, 0.4])


def _features(positions_m: np.ndarray) -> torch.Tensor:
    """(B, 3, 3) positions (m) -> (B, 15) features with yaw 0."""
    f = np.zeros((len(positions_m), 3, 5), dtype=np.float32)
    f[..., :3] = (positions_m - np.asarray(WORKSPACE_CENTER_M)) / np.asarray(WORKSPACE_SCALE_M)
    f[..., 4] = 1.0
    return torch.from_numpy(f.reshape(len(positions_m), 15))


def _positions(features: torch.Tensor) -> np.ndarray:
    f = features.numpy().reshape(-1, 3, 5)[..., :3]
    return f * np.asarray(WORKSPACE_SCALE_M) + np.asarray(WORKSPACE_CENTER_M)


CUBES = np.array([[[0.25, -0.05, 0.022], [0.30, 0.05, 0.022], [0.35, 0.0, 0.022]]])


def test_resting_cubes_converge_to_the_mean_of_noisy_estimates():
    memory, rng = CubeMemory(lambda q: FAR_TCP), np.random.default_rng(0)
    q = np.zeros((1, 7))
    for _ in range(40):
        out = memory(_features(CUBES + rng.normal(0, 0.002, CUBES.shape)), q)
    single = np.abs(rng.normal(0, 0.002, 10000)).mean()
    assert np.abs(_positions(out) - CUBES).mean() < single / 3


def test_a_cube_that_moves_is_passed_through_and_the_others_keep_their_mean():
    memory = CubeMemory(lambda q: FAR_TCP)
    q = np.zeros((1, 7))
    memory(_features(CUBES), q)
    moved = CUBES.copy()
    moved[0, 1] += [0.0, 0.0, 0.03]  # cube 1 lifted 3 cm
    moved[0, 2] += [0.001, 0.0, 0.0]  # cube 2: a 1 mm wobble of the estimate
    out = _positions(memory(_features(moved), q))
    np.testing.assert_allclose(out[0, 1], moved[0, 1], atol=1e-6)
    np.testing.assert_allclose(out[0, 2], CUBES[0, 2] + [0.0005, 0.0, 0.0], atol=1e-6)


def test_a_cube_at_the_tcp_is_never_averaged():
    tcp = CUBES[0, 0] + [0.0, 0.0, 0.01]
    memory = CubeMemory(lambda q: tcp)
    q = np.zeros((1, 7))
    memory(_features(CUBES), q)
    shifted = CUBES.copy()
    shifted[0, 0] += [0.004, 0.0, 0.0]  # within the jump radius, but next to the tcp
    out = _positions(memory(_features(shifted), q))
    np.testing.assert_allclose(out[0, 0], shifted[0, 0], atol=1e-6)


def test_reset_forgets_and_a_bad_shape_is_a_shape_error():
    memory = CubeMemory(lambda q: FAR_TCP)
    q = np.zeros((1, 7))
    memory(_features(CUBES), q)
    memory.reset()
    other = CUBES + 0.003
    np.testing.assert_allclose(_positions(memory(_features(other), q)), other, atol=1e-6)
    with pytest.raises(ShapeError):
        memory(torch.zeros(1, 14), q)
    with pytest.raises(ShapeError):
        memory(_features(CUBES), np.zeros((2, 7)))
