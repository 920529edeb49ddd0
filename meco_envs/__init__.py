"""MuJoCo cube tasks for the ARX-R5-like arm: Gymnasium envs, scripted experts, datasets.

Importing the package registers four Gymnasium ids:

==============================  =====================================================
id                              task
==============================  =====================================================
``MecoStackCubes-v0``           stack three sponge cubes into one tower (clean scene)
``MecoSortCubes-v0``            line three cubes up by size along +y (clean scene)
``MecoStackCubesRandomized-v0`` stack, with domain randomization
``MecoSortCubesRandomized-v0``  sort, with domain randomization
==============================  =====================================================

``gymnasium.make("meco_envs:MecoStackCubes-v0")`` imports the package itself.
"""

from __future__ import annotations

import os

# The one place MUJOCO_GL is set: offscreen EGL, which Mesa's llvmpipe serves without a display or GPU.
# mujoco reads it once, when it is first imported, so whatever renders imports meco_envs before mujoco.
os.environ.setdefault("MUJOCO_GL", "egl")

from gymnasium.envs.registration import register, registry  # noqa: E402

from meco_envs.errors import (  # noqa: E402
    CollectError,
    DatasetError,
    ExpertError,
    MecoEnvError,
    SceneError,
)

MAX_EPISODE_STEPS = {"stack": 300, "sort": 300}
"""Time limit per task in control steps (10 Hz)."""

ENV_IDS: dict[str, dict] = {
    "MecoStackCubes-v0": {"task": "stack", "randomized": False},
    "MecoSortCubes-v0": {"task": "sort", "randomized": False},
    "MecoStackCubesRandomized-v0": {"task": "stack", "randomized": True},
    "MecoSortCubesRandomized-v0": {"task": "sort", "randomized": True},
}
"""Registered ids and the `MecoCubeEnv` keyword arguments behind each."""


def _register_all() -> None:
    for env_id, kwargs in ENV_IDS.items():
        if env_id in registry:
            continue
        register(
            id=env_id,
            entry_point="meco_envs.env:MecoCubeEnv",
            max_episode_steps=MAX_EPISODE_STEPS[kwargs["task"]],
            kwargs=dict(kwargs),
        )


_register_all()


def make_expert(env, noise: float = 0.0, place_noise_m: float = 0.0):
    """Scripted expert for `env` (a Meco env, wrapped or not); see `meco_envs.expert`."""
    from meco_envs.expert import make_expert as _make_expert  # here: the IK (mink, daqp) is heavy to import

    return _make_expert(env, noise=noise, place_noise_m=place_noise_m)


__all__ = [
    "ENV_IDS",
    "MAX_EPISODE_STEPS",
    "CollectError",
    "DatasetError",
    "ExpertError",
    "MecoEnvError",
    "SceneError",
    "make_expert",
]
