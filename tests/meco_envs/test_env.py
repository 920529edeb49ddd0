"""Gymnasium conformance, determinism, bad input, cameras and vector envs."""
from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import meco_envs
from meco_envs.env import home_action
from meco_envs.scene import build_task_model
from robots.arx_r5 import GRIPPER_STROKE_M, JOINT_UPPER_RAD

IDS = list(meco_envs.ENV_IDS)


@pytest.mark.filterwarnings("ignore:.*symmetric and normalized")  # joint-space actions are the contract
@pytest.mark.parametrize("env_id", IDS)
def test_check_env(env_id: str) -> None:
    env = gym.make(env_id, image_size=32)
    check_env(env.unwrapped, skip_render_check=False)
    assert env.spec.max_episode_steps == meco_envs.MAX_EPISODE_STEPS[env.unwrapped.task]
    env.close()


@pytest.mark.filterwarnings("ignore:.*symmetric and normalized")
@pytest.mark.parametrize("obs_type", ["state", "pixels_depth_agent_pos", "pixels_agent_pos_state",
                                      "pixels_camera_agent_pos", "all"])
def test_check_env_other_obs_types(obs_type: str) -> None:
    env = gym.make("MecoSortCubes-v0", obs_type=obs_type, cameras=("front", "wrist"), image_size=24)
    check_env(env.unwrapped)
    env.close()


def test_make_with_module_prefix_in_fresh_interpreter() -> None:
    code = ("import gymnasium as gym; env = gym.make('meco_envs:MecoSortCubes-v0', obs_type='state');"
            "obs, info = env.reset(seed=0); print(info['task'])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "Sort the three cubes into a line by size." in out.stdout


def _rollout(env_id: str, seed: int, n: int = 6) -> list[np.ndarray]:
    env = gym.make(env_id, image_size=24)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    frames = [obs["pixels"]["front"], obs["agent_pos"]]
    for _ in range(n):
        obs, *_ = env.step(env.action_space.sample())
        frames += [obs["pixels"]["front"], obs["agent_pos"]]
    frames.append(env.unwrapped.data.qpos.copy())
    env.close()
    return frames


@pytest.mark.parametrize("env_id", ["MecoStackCubes-v0", "MecoSortCubesRandomized-v0"])
def test_same_seed_same_rollout(env_id: str) -> None:
    a, b, c = _rollout(env_id, 5), _rollout(env_id, 5), _rollout(env_id, 6)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[-1], c[-1])


def test_randomization_changes_scene_between_resets() -> None:
    env = gym.make("MecoStackCubesRandomized-v0", obs_type="state").unwrapped
    env.reset(seed=0)
    rgba0, cam0 = env.model.geom_rgba.copy(), env.model.cam_pos.copy()
    env.reset(seed=1)
    assert not np.array_equal(rgba0, env.model.geom_rgba)
    jitter = np.linalg.norm(env.model.cam_pos[0] - cam0[0])
    assert 0 < jitter < 0.1
    clean = gym.make("MecoStackCubes-v0", obs_type="state").unwrapped
    clean.reset(seed=0)
    rgba_clean = clean.model.geom_rgba.copy()
    clean.reset(seed=1)
    np.testing.assert_array_equal(rgba_clean, clean.model.geom_rgba)


def test_non_finite_action_names_index() -> None:
    env = gym.make("MecoStackCubes-v0", obs_type="state")
    env.reset(seed=0)
    action = home_action()
    action[4] = np.nan
    with pytest.raises(ValueError, match=r"action\[4\]"):
        env.step(action)
    action[4], action[6] = 0.0, np.inf
    with pytest.raises(ValueError, match=r"action\[6\]"):
        env.step(action)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(6))


def test_out_of_bounds_action_is_clipped() -> None:
    env = gym.make("MecoStackCubes-v0", obs_type="state").unwrapped
    env.reset(seed=0)
    action = home_action()
    action[0], action[6] = 99.0, 1.0
    env.step(action)
    assert env.data.ctrl[env.probe.arm_actuators[0]] == pytest.approx(JOINT_UPPER_RAD[0], abs=1e-6)
    assert env.data.ctrl[env.probe.gripper_actuator] == pytest.approx(GRIPPER_STROKE_M, abs=1e-6)


def test_instability_truncates_with_reason() -> None:
    env = gym.make("MecoStackCubes-v0", obs_type="state").unwrapped
    env.reset(seed=0)
    env.data.qvel[:] = np.nan
    obs, reward, terminated, truncated, info = env.step(home_action())
    assert truncated and not terminated
    assert "BADQ" in info["truncation_reason"] or "non-finite" in info["truncation_reason"]
    assert env.observation_space.contains(obs)


def test_info_keys_on_reset_and_step() -> None:
    env = gym.make("MecoSortCubes-v0", obs_type="state")
    _, info = env.reset(seed=0)
    keys = {"is_success", "progress", "corrections", "completion_time", "task"}
    assert keys <= set(info)
    assert info["progress"] == 0.0 and info["completion_time"] is None
    _, _, _, _, info = env.step(home_action())
    assert keys <= set(info) and info["task"] == "Sort the three cubes into a line by size."


def test_camera_params_project_cube_onto_its_pixels() -> None:
    env = gym.make("MecoStackCubes-v0", obs_type="pixels_depth_agent_pos", image_size=(96, 128)).unwrapped
    obs, _ = env.reset(seed=2)
    k = obs["camera"]["front"]["intrinsics"].astype(float)
    cam_to_world = obs["camera"]["front"]["extrinsics"].astype(float)
    seg = env.render_segmentation("front")
    depth = obs["depth"]["front"]
    world_to_cam = np.linalg.inv(cam_to_world)
    for cube, geom in enumerate(env.probe.handles.cube_geoms):
        pos = env.probe.cube_poses(env.data)[cube, :3]
        top = pos + [0.0, 0.0, env.probe.half_sizes_m[cube]]  # centre of the visible top face
        p_cam = world_to_cam @ np.append(top, 1.0)
        assert p_cam[2] > 0  # in front of the camera (OpenCV z forward)
        u, v, _ = (k @ p_cam[:3]) / p_cam[2]
        col, row = int(round(u)), int(round(v))
        assert seg[row, col] == geom
        # Depth is the z of the surface point in the camera frame, up to the face's slope across a pixel.
        assert depth[row, col] == pytest.approx(p_cam[2], abs=0.01)


def test_wrist_camera_and_image_size() -> None:
    env = gym.make("MecoStackCubes-v0", cameras=("front", "wrist"), image_size=(40, 56))
    obs, _ = env.reset(seed=0)
    assert obs["pixels"]["wrist"].shape == (40, 56, 3)
    assert env.observation_space.contains(obs)
    assert env.render().shape == (240, 320, 3)


_VEC_SCRIPT = """
import sys, numpy as np, gymnasium as gym, meco_envs
from meco_envs.env import home_action
if sys.argv[1] == "render_first":
    env = gym.make("MecoStackCubes-v0", image_size=24); env.reset(seed=0); env.close()
envs = gym.make_vec("MecoStackCubes-v0", num_envs=2, vectorization_mode="async", image_size=24)
try:
    obs, info = envs.reset(seed=[0, 1])
    for _ in range(3):
        obs, reward, terminated, truncated, info = envs.step(np.stack([home_action()] * 2))
    assert obs["pixels"]["front"].shape == (2, 24, 24, 3) and obs["agent_pos"].shape == (2, 7)
    assert not np.array_equal(obs["pixels"]["front"][0], obs["pixels"]["front"][1])
    print("VEC OK")
finally:
    envs.close()
"""


def _run_vec(mode: str) -> subprocess.CompletedProcess:
    # A fresh interpreter: this test process has rendered already, and GL state cannot cross a fork.
    return subprocess.run([sys.executable, "-c", _VEC_SCRIPT, mode], capture_output=True, text=True,
                          timeout=120)


def test_async_vector_env_forked_workers() -> None:
    out = _run_vec("clean")
    assert out.returncode == 0 and "VEC OK" in out.stdout, out.stderr[-2000:]


def test_fork_after_render_fails_loudly() -> None:
    out = _run_vec("render_first")
    assert out.returncode != 0
    assert "forked after its parent had rendered" in out.stderr


def test_build_task_model_matches_env_scene() -> None:
    model = build_task_model("sort", randomized=True, rng=np.random.default_rng(0))
    env = gym.make("MecoSortCubesRandomized-v0", obs_type="state").unwrapped
    assert (model.nq, model.nu, model.ngeom, model.ncam) == (env.model.nq, env.model.nu, env.model.ngeom, env.model.ncam)
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, "act_gripper") >= 0
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    table = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "table")
    assert model.geom_type[table] == mujoco.mjtGeom.mjGEOM_PLANE
    assert data.geom_xpos[table][2] == pytest.approx(0.0)
    base = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "base_link")
    np.testing.assert_allclose(data.xpos[base], 0.0)


def test_standalone_scene_reproduces_env_start_state() -> None:
    """What the CAN virtual arm does: its own MjData on build_task_model, started like the env."""
    from meco_envs.probe import SceneProbe

    model = build_task_model("stack")
    data = mujoco.MjData(model)
    probe = SceneProbe(model, "stack")
    probe.set_start_state(model, data, np.random.default_rng(7))
    env = gym.make("MecoStackCubes-v0", obs_type="state").unwrapped
    mujoco.mj_resetData(env.model, env.data)
    env.probe.set_start_state(env.model, env.data, np.random.default_rng(7))
    np.testing.assert_allclose(probe.cube_poses(data), env.probe.cube_poses(env.data))
    np.testing.assert_allclose(probe.agent_pos(data), env.agent_pos(), atol=1e-6)
    state = probe.cube_state(data)
    np.testing.assert_allclose(state.positions_m[:, 2], state.half_sizes_m, atol=2e-3)


def test_bad_constructor_arguments() -> None:
    from meco_envs.env import MecoCubeEnv
    from meco_envs.errors import MecoEnvError, SceneError

    with pytest.raises(MecoEnvError, match="task must be one of"):
        MecoCubeEnv(task="juggle")
    with pytest.raises(MecoEnvError, match="obs_type must be one of"):
        MecoCubeEnv(obs_type="lidar")
    with pytest.raises(SceneError, match="camera must be one of"):
        MecoCubeEnv(cameras=("top",))
    with pytest.raises(ValueError, match="render_mode"):
        MecoCubeEnv(render_mode="human")
