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
                            on_step=lambda o, a, i, e: actions.append(a))
    assert result.success and result.steps <= 200
    assert result.final_info["progress"] == 1.0
    assert result.final_info["completion_time"] == pytest.approx(result.steps * 0.1, abs=1e-6)
    assert all(env.action_space.contains(a) for a in actions)


@pytest.mark.parametrize("seed", [100000, 100007])
def test_stack_expert_places_each_cube_within_a_third_of_the_success_tolerance(seed: int) -> None:
    # The learner's margin is the success rule minus the expert's own error; expert version 1 left 6-9 mm here.
    from meco_envs.tasks import STACK_XY_TOL_FRAC

    env = gym.make("MecoStackCubes-v0", obs_type="state")
    assert rollout_expert(env, meco_envs.make_expert(env), seed=seed).success
    u = env.unwrapped
    p, half = u.probe.cube_state(u.data).positions_m, u.probe.half_sizes_m
    order = np.argsort(p[:, 2])
    for lower, upper in zip(order[:-1], order[1:]):
        offset = float(np.hypot(*(p[upper, :2] - p[lower, :2])))
        assert offset <= STACK_XY_TOL_FRAC * half[lower] / 3, (lower, upper, offset)


def test_noisy_expert_is_seeded_and_differs_from_clean() -> None:
    def actions(noise: float, seed: int) -> np.ndarray:
        env = gym.make("MecoStackCubes-v0", obs_type="state")
        out: list[np.ndarray] = []
        rollout_expert(env, meco_envs.make_expert(env, noise=noise), seed=seed,
                       on_step=lambda o, a, i, e: out.append(e), max_steps=20)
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


def _first_actions(env: gym.Env, xy: np.ndarray, yaw: np.ndarray, steps: int = 20) -> np.ndarray:
    """The clean expert's first `steps` actions from the layout (xy, yaw)."""
    env.reset(seed=0, options={"cube_xy": xy, "cube_yaw": yaw})
    expert = meco_envs.make_expert(env)
    out = []
    for _ in range(steps):
        action = expert.act()
        out.append(action)
        env.step(action)
    return np.array(out)


@pytest.mark.parametrize("env_id", ["MecoStackCubes-v0", "MecoSortCubes-v0"])
def test_plan_is_continuous_in_the_layout(env_id: str) -> None:
    """Nearby start layouts give nearby first actions, over sampled layouts and across old tie points."""
    from meco_envs.tasks import reach_bearing, sample_start_poses

    env = gym.make(env_id, obs_type="state")
    task = env.unwrapped.task
    rng = np.random.default_rng(7)
    layouts = [sample_start_poses(task, np.random.default_rng(100 + k)) for k in range(6)]
    if task == "stack":
        # Two cubes at the same distance from the base: the old expert's tower-base tie.
        xy = np.array([[0.26, -0.09], [0.26, 0.09], [0.34, 0.0]])
        layouts.append((np.column_stack([xy, np.full(3, 0.022)]), reach_bearing(xy) + 0.1))
    for pos, yaw in layouts:
        base = _first_actions(env, pos[:, :2], yaw)
        step = rng.normal(size=(3, 2))
        near = _first_actions(env, pos[:, :2] + 0.003 * step / np.linalg.norm(step, axis=1, keepdims=True),
                              yaw + rng.choice([-0.03, 0.03], size=3))
        assert np.abs(near - base)[:, :6].max() < 0.08, "a 3 mm / 0.03 rad change moved a joint target far"


def test_grasp_wrist_angle_is_continuous_across_yaw() -> None:
    """Sweeping the first cube's yaw over the start range moves the grasp wrist target smoothly."""
    from meco_envs.tasks import START_YAW_SPREAD_RAD, reach_bearing

    env = gym.make("MecoStackCubes-v0", obs_type="state")
    xy = np.array([[0.30, -0.10], [0.25, 0.08], [0.36, 0.10]])
    wrist = []
    for u in np.linspace(-START_YAW_SPREAD_RAD, START_YAW_SPREAD_RAD, 9):
        yaw = reach_bearing(xy) + np.array([u, 0.0, 0.0])  # cube 0 is grasped first by default
        wrist.append(_first_actions(env, xy, yaw, steps=20)[-1, 5])
    jumps = np.abs(np.diff(wrist))
    assert jumps.max() < 0.25 and jumps.max() < 2.5 * np.median(jumps) + 1e-3


def test_dart_labels_are_clean_and_executed_actions_are_perturbed() -> None:
    def run(noise: float) -> tuple[np.ndarray, np.ndarray]:
        env = gym.make("MecoStackCubes-v0", obs_type="state")
        labels, executed = [], []
        rollout_expert(env, meco_envs.make_expert(env, noise=noise), seed=3,
                       on_step=lambda o, a, i, e: (labels.append(a), executed.append(e)), max_steps=12)
        return np.array(labels), np.array(executed)

    labels, executed = run(1.0)
    clean_labels, clean_executed = run(0.0)
    np.testing.assert_array_equal(clean_labels, clean_executed)  # a clean expert executes its labels
    assert np.abs(executed - labels)[:, :6].max() > 0.005  # noisy: the executed joints carry the noise ...
    assert np.all(executed[:, 6] == labels[:, 6])  # ... the gripper does not ...
    # ... and the labels do not: in free-space approach they equal the clean expert's labels exactly,
    # although the arm was pushed off the clean trajectory by the executed noise.
    np.testing.assert_allclose(labels[:8], clean_labels[:8], atol=1e-6)


def test_placement_noise_shifts_only_the_executed_place_and_the_expert_re_grasps() -> None:
    env = gym.make("MecoStackCubes-v0", obs_type="state")
    expert = meco_envs.make_expert(env, place_noise_m=0.012)
    labels, executed, placing = [], [], []
    result = rollout_expert(env, expert, seed=3, on_step=lambda o, a, i, e: (
        labels.append(a), executed.append(e), placing.append(expert._offset_step)))
    labels, executed, placing = np.array(labels), np.array(executed), np.array(placing)
    assert placing.any() and not placing[:10].any()
    np.testing.assert_array_equal(labels[~placing], executed[~placing])  # the offset is only in the place phases
    assert np.abs(executed - labels)[placing, :6].max() > 0.005
    assert np.all(executed[:, 6] == labels[:, 6])  # the gripper is never shifted
    # A 12 mm std misplaces some cubes beyond the 11 mm rule; the expert checks and places them again.
    assert result.success and result.final_info["corrections"] >= 1
    with pytest.raises(ExpertError, match="place_noise_m"):
        meco_envs.make_expert(env, place_noise_m=float("nan"))
