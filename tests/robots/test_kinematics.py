"""Pinocchio kinematics: Jacobian, gravity torques and input validation."""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from robots.arx_r5 import FINGER_TRAVEL_M, HOME_QPOS_RAD
from robots.arx_r5.errors import InvalidInputError, ModelFileError, RobotModelError
from robots.arx_r5.kinematics import ArmKinematics


def _rotation_log(rot: np.ndarray) -> np.ndarray:
    return pin.log3(rot)


def test_jacobian_matches_finite_differences(kin, random_configs):
    h = 1e-6
    for q in random_configs(20, seed=1):
        jac = kin.jacobian_tcp(q)
        pose = kin.fk_tcp(q)
        for k in range(6):
            dq = np.zeros(6)
            dq[k] = h
            plus, minus = kin.fk_tcp(q + dq), kin.fk_tcp(q - dq)
            lin = (plus[:3, 3] - minus[:3, 3]) / (2 * h)
            # World-aligned angular velocity: log(R(q+h) R(q)^T) / h.
            ang = (_rotation_log(plus[:3, :3] @ pose[:3, :3].T)
                   - _rotation_log(minus[:3, :3] @ pose[:3, :3].T)) / (2 * h)
            np.testing.assert_allclose(jac[:3, k], lin, atol=1e-7)
            np.testing.assert_allclose(jac[3:, k], ang, atol=1e-7)


def test_gravity_torques_equal_mujoco_bias_at_zero_velocity(kin, mj_model, random_configs):
    data = mujoco.MjData(mj_model)
    finger_rng = np.random.default_rng(5)
    for q in random_configs(50, seed=2):
        data.qpos[:6] = q
        data.qpos[6:8] = finger_rng.uniform(0.0, FINGER_TRAVEL_M)  # symmetric: no effect
        data.qvel[:] = 0.0
        mujoco.mj_forward(mj_model, data)
        np.testing.assert_allclose(kin.gravity_torques(q), data.qfrc_bias[:6], atol=1e-10)


def test_gravity_torques_are_the_gradient_of_potential_energy_with_payload(kin, random_configs):
    payload_kg, g = 0.3, 9.81
    h = 1e-6

    def potential_j(q: np.ndarray) -> float:
        arm = pin.computePotentialEnergy(kin.model, kin.data, q)
        return arm + payload_kg * g * kin.fk_tcp(q)[2, 3]

    for q in random_configs(10, seed=4):
        grad = np.array([
            (potential_j(q + h * e) - potential_j(q - h * e)) / (2 * h) for e in np.eye(6)
        ])
        np.testing.assert_allclose(kin.gravity_torques(q, payload_kg=payload_kg), grad, atol=1e-6)


def test_payload_increases_shoulder_torque_when_arm_is_stretched(kin):
    q = np.array([0.0, 1.0, 0.5, 0.0, 0.0, 0.0])
    extra = kin.gravity_torques(q, payload_kg=0.5) - kin.gravity_torques(q)
    reach_m = np.linalg.norm(kin.fk_tcp(q)[:2, 3] - (0.02, 0.0))
    assert abs(extra[1]) == pytest.approx(0.5 * 9.81 * reach_m, rel=1e-6)


def test_finger_opening_does_not_change_tcp_or_gravity():
    closed, opened = ArmKinematics(finger_opening_m=0.0), ArmKinematics(finger_opening_m=FINGER_TRAVEL_M)
    for q in (HOME_QPOS_RAD, np.array([0.3, 1.2, 0.7, -0.4, 0.9, 1.1])):
        np.testing.assert_allclose(closed.fk_tcp(q), opened.fk_tcp(q), atol=1e-15)
        np.testing.assert_allclose(closed.gravity_torques(q), opened.gravity_torques(q), atol=1e-12)


@pytest.mark.parametrize(
    "bad_q",
    [np.zeros(5), np.zeros((6, 1)), np.array([0, 0, np.nan, 0, 0, 0]), [0, 0, np.inf, 0, 0, 0], "abcdef", None],
)
def test_bad_joint_vector_raises_typed_error(kin, bad_q):
    for fn in (kin.fk_tcp, kin.jacobian_tcp, kin.gravity_torques):
        with pytest.raises(InvalidInputError, match="q"):
            fn(bad_q)


def test_bad_payload_and_model_arguments_raise_typed_errors(kin, tmp_path):
    with pytest.raises(InvalidInputError, match="payload_kg"):
        kin.gravity_torques(HOME_QPOS_RAD, payload_kg=-1.0)
    with pytest.raises(InvalidInputError, match="finger_opening_m"):
        ArmKinematics(finger_opening_m=0.1)
    with pytest.raises(ModelFileError):
        ArmKinematics(urdf_path=tmp_path / "missing.urdf")
    assert issubclass(InvalidInputError, RobotModelError) and issubclass(ModelFileError, RobotModelError)


def test_fk_returns_an_independent_copy(kin):
    pose = kin.fk_tcp(HOME_QPOS_RAD)
    pose[:] = 0.0
    assert kin.fk_tcp(HOME_QPOS_RAD)[3, 3] == 1.0
