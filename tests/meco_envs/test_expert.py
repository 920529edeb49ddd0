"""Scripted experts on a few seeds per id (the 100-seed figure is benchmarks/expert_success.py)."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import meco_envs
from meco_envs.errors import ExpertError
from meco_envs.expert import nearest_face_yaw, step_pose, topdown_pose
from meco_envs.rollout import rollout_expert


@pytest.mark.parametrize("env_id, seed", [
    ("MecoStackCubes-v0", 0), ("MecoStackCubes-v0", 1), ("MecoSortCubes-v0", 0), ("MecoSortCubes-v0", 1),
    ("MecoStackCubesRandomized-v0", 2), ("MecoSortCubesRandomized-v0", 2),
])
def test_expert_succeeds_in_short_episodes(env_id: str, seed: int) -> None:
    env = gym.make(env_id, obs_type="state")
    actions: list[np.ndarray] = []
    result = rollout_expert(env, meco_envs.make_expert(env), seed=seed,
                            on_step=lambda o, a, i: actions.append(a))
    assert result.success and result.steps <= 200
    assert result.final_info["progress"] == 1.0
    assert result.final_info["completion_time"] == pytest.approx(result.steps * 0.1, abs=1e-6)
    assert all(env.action_space.contains(a) for a in actions)


def test_noisy_expert_is_seeded_and_differs_from_clean() -> None:
    def actions(noise: float, seed: int) -> np.ndarray:
        env = gym.make("MecoStackCubes-v0", obs_type="state")
        out: list[np.ndarray] = []
        rollout_expert(env, meco_envs.make_expert(env, noise=noise), seed=seed,
                       on_step=lambda o, a, i: out.append(a), max_steps=20)
        return np.array(out)

    noisy_a, noisy_b, clean = actions(1.0, 4), actions(1.0, 4), actions(0.0, 4)
    np.testing.assert_array_equal(noisy_a, noisy_b)
    assert np.abs(noisy_a - clean).max() > 1e-3


def test_bad_expert_arguments() -> None:
    env = gym.make("MecoSortCubes-v0", obs_type="state")
    with pytest.raises(ExpertError, match="noise"):
        meco_envs.make_expert(env, noise=-1.0)
    with pytest.raises(ExpertError, match="no expert"):
        meco_envs.make_expert(gym.make("CartPole-v1"))


def test_pose_helpers() -> None:
    pose = topdown_pose(np.array([0.3, 0.0, 0.1]), 0.4)
    np.testing.assert_allclose(pose[:3, 0], [0, 0, -1], atol=1e-12)  # approach axis down
    np.testing.assert_allclose(np.linalg.det(pose[:3, :3]), 1.0)
    goal = topdown_pose(np.array([0.5, 0.0, 0.1]), 1.4)
    step = step_pose(pose, goal, max_dist=0.05, max_angle=0.2)
    assert np.linalg.norm(step[:3, 3] - pose[:3, 3]) == pytest.approx(0.05)
    rel = pose[:3, :3].T @ step[:3, :3]
    assert np.arccos((np.trace(rel) - 1) / 2) == pytest.approx(0.2, abs=1e-9)
    # Cube faces repeat every 90 degrees; the chosen one is within 45 degrees of the preference.
    assert abs(nearest_face_yaw(0.1, 1.5) - 1.5) <= np.pi / 4
