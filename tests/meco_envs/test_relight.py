"""Relit frames: a recorded state rendered again under new looks."""
from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import meco_envs  # noqa: F401  (registers the ids)
from meco_envs.errors import SceneError
from meco_envs.relight import Relighter

LOOK_FIELDS = ("geom_rgba", "geom_matid", "geom_pos", "geom_quat", "light_dir", "light_diffuse", "light_ambient",
               "cam_pos", "cam_quat")


@pytest.fixture(scope="module")
def env_state():
    env = gym.make("MecoStackCubesRandomized-v0", image_size=48)
    env.reset(seed=3)
    u = env.unwrapped
    u.data.qpos[u.probe.arm_qpos] += [0.3, 0.4, -0.2, 0.1, 0.2, 0.3]  # the arm away from home
    u.data.qpos[u.probe.finger_qpos] = 0.015
    mujoco.mj_forward(u.model, u.data)
    yield u, u.render_camera("front"), u.agent_pos(), u.environment_state()
    env.close()


def test_a_state_under_the_episodes_look_renders_the_episodes_frame(env_state):
    u, frame, agent_pos, state = env_state
    relighter = Relighter("stack", size=(48, 48))
    for name in LOOK_FIELDS:
        getattr(relighter.model, name)[:] = getattr(u.model, name)
    relighter.set_state(agent_pos, state)
    again = relighter._renderers.rgb(relighter.data, relighter._cam, 48, 48)
    assert np.array_equal(again, frame)
    relighter.close()


def test_each_frame_gets_a_new_look_and_its_own_camera_pose(env_state):
    _, frame, agent_pos, state = env_state
    relighter = Relighter("stack", size=(48, 48))
    lit = relighter.render(np.stack([agent_pos] * 3), np.stack([state] * 3), np.random.default_rng(0))
    assert lit.images.shape == (3, 48, 48, 3) and lit.intrinsics.shape == (3, 3, 3)
    assert not np.array_equal(lit.images[0], lit.images[1]) and not np.array_equal(lit.images[0], frame)
    assert not np.allclose(lit.extrinsics[0], lit.extrinsics[1])  # the camera jitter is drawn per frame
    same = relighter.render(np.stack([agent_pos] * 3), np.stack([state] * 3), np.random.default_rng(0))
    assert np.array_equal(same.images, lit.images)  # seeded
    relighter.close()


def test_malformed_states_are_refused(env_state):
    _, _, agent_pos, state = env_state
    relighter = Relighter("stack", size=(16, 16))
    with pytest.raises(SceneError, match="expected"):
        relighter.render(agent_pos[None], state[None, :20], np.random.default_rng(0))
    bad = state.copy()
    bad[0] = np.nan
    with pytest.raises(SceneError, match="non-finite"):
        relighter.render(agent_pos[None], bad[None], np.random.default_rng(0))
    relighter.close()
