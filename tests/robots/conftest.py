"""Shared fixtures of the robot-model tests."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from robots.arx_r5 import JOINT_LOWER_RAD, JOINT_UPPER_RAD, MJCF_PATH
from robots.arx_r5.ik import IKSolver
from robots.arx_r5.kinematics import ArmKinematics


@pytest.fixture(scope="session")
def mj_model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(MJCF_PATH))


@pytest.fixture(scope="session")
def kin() -> ArmKinematics:
    return ArmKinematics()


@pytest.fixture(scope="session")
def ik_solver() -> IKSolver:
    return IKSolver()


def _draw_configs(n: int, seed: int) -> np.ndarray:
    """`n` arm configurations (n, 6) drawn uniformly within the joint limits (rad)."""
    return np.random.default_rng(seed).uniform(JOINT_LOWER_RAD, JOINT_UPPER_RAD, size=(n, 6))


@pytest.fixture(scope="session")
def random_configs():
    """Callable `(n, seed) -> (n, 6)` of uniform configurations within the limits."""
    return _draw_configs
