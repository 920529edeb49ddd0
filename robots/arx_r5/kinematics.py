"""Forward kinematics, Jacobian and gravity torques of the arm (Pinocchio, URDF).

The URDF holds eight joints: the six arm joints and the two finger slides.
`ArmKinematics` locks the fingers at a chosen opening and works on the
reduced six-joint model, so every function takes and returns arrays over
`JOINT_NAMES` only. The fingers are mirror images, so their combined centre
of mass, and hence the gravity torques of the arm, do not depend on the
opening; the fingers' mass stays in the model as part of the gripper load.

Frames: "base" is the URDF root `base_link`; "tcp" is the fixed frame 0.155 m
along link6 x.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin

from robots.arx_r5 import (
    FINGER_TRAVEL_M,
    GRIPPER_JOINT_NAMES,
    JOINT_NAMES,
    NUM_ARM_JOINTS,
    TCP_SITE,
    URDF_PATH,
)
from robots.arx_r5.errors import InvalidInputError, ModelFileError

STANDARD_GRAVITY_M_S2: float = 9.81
"""Gravity magnitude (m/s^2); matches MuJoCo's default ``option/gravity``."""


_EYE3 = np.eye(3)
_BOTTOM_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def as_joint_vector(q: object, name: str = "q") -> np.ndarray:
    """Validate and convert a six-joint vector.

    Args:
        q: Array-like of shape (6,), finite values (rad).
        name: Argument name used in the error message.

    Returns:
        A float64 copy of shape (6,).

    Raises:
        InvalidInputError: Wrong shape, non-numeric or non-finite values.
    """
    try:
        arr = np.array(q, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name}: expected a numeric array of shape (6,), got {q!r}") from exc
    if arr.shape != (NUM_ARM_JOINTS,):
        raise InvalidInputError(f"{name}: expected shape ({NUM_ARM_JOINTS},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name}: expected finite values, got {arr}")
    return arr


def as_transform(transform: object, name: str = "transform", atol: float = 1e-6) -> np.ndarray:
    """Validate a homogeneous transform.

    Args:
        transform: Array-like (4, 4): rotation block orthonormal with det +1,
            bottom row (0, 0, 0, 1), translation in metres.
        name: Argument name used in the error message.
        atol: Tolerance on orthonormality and the bottom row.

    Returns:
        A float64 copy of shape (4, 4).

    Raises:
        InvalidInputError: Wrong shape, non-finite values or not a rigid transform.
    """
    try:
        arr = np.array(transform, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name}: expected a numeric (4, 4) array, got {transform!r}") from exc
    if arr.shape != (4, 4):
        raise InvalidInputError(f"{name}: expected shape (4, 4), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name}: expected finite values")
    rot = arr[:3, :3]
    # Plain max-abs checks: np.allclose costs more than an IK step needs to.
    if float(np.max(np.abs(rot.T @ rot - _EYE3))) > atol or np.linalg.det(rot) < 0.0:
        raise InvalidInputError(f"{name}: rotation block is not a proper rotation matrix")
    if float(np.max(np.abs(arr[3] - _BOTTOM_ROW))) > atol:
        raise InvalidInputError(f"{name}: bottom row must be (0, 0, 0, 1), got {arr[3]}")
    return arr


def _load_urdf(urdf_path: Path) -> pin.Model:
    if not Path(urdf_path).is_file():
        raise ModelFileError(f"URDF not found: {urdf_path}")
    model = pin.buildModelFromUrdf(str(urdf_path))
    expected = (*JOINT_NAMES, *GRIPPER_JOINT_NAMES)
    names = tuple(model.names[1:])
    if names != expected:
        raise ModelFileError(f"{urdf_path}: expected joints {expected} in order, got {names}")
    if not model.existFrame(TCP_SITE):
        raise ModelFileError(f"{urdf_path}: no frame named {TCP_SITE!r}")
    return model


class ArmKinematics:
    """Pinocchio kinematics and statics of the six arm joints.

    Args:
        urdf_path: URDF to load (defaults to the package's `arx_r5.urdf`).
        finger_opening_m: Travel of each finger (m, 0..0.044) at which the
            fingers are locked. It moves no frame of the arm and, by symmetry,
            changes no gravity torque.

    Raises:
        ModelFileError: The URDF is missing or lacks a needed joint or frame.
        InvalidInputError: `finger_opening_m` out of range.
    """

    def __init__(self, urdf_path: Path = URDF_PATH, finger_opening_m: float = FINGER_TRAVEL_M) -> None:
        if not 0.0 <= float(finger_opening_m) <= FINGER_TRAVEL_M:
            raise InvalidInputError(
                f"finger_opening_m: expected 0..{FINGER_TRAVEL_M} m, got {finger_opening_m}"
            )
        full = _load_urdf(Path(urdf_path))
        q_ref = pin.neutral(full)
        finger_ids = [full.getJointId(n) for n in GRIPPER_JOINT_NAMES]
        for jid in finger_ids:
            q_ref[full.joints[jid].idx_q] = float(finger_opening_m)
        self.model: pin.Model = pin.buildReducedModel(full, finger_ids, q_ref)
        self.model.gravity.linear = np.array([0.0, 0.0, -STANDARD_GRAVITY_M_S2])
        self.data: pin.Data = self.model.createData()
        self._tcp_id: int = self.model.getFrameId(TCP_SITE)
        self._zero = np.zeros(NUM_ARM_JOINTS)

    def fk_tcp(self, q: object) -> np.ndarray:
        """Pose of the tcp frame in the base frame.

        Args:
            q: Arm joint positions (6,), rad.

        Returns:
            Homogeneous transform `tcp_in_base`, shape (4, 4), metres.
        """
        q = as_joint_vector(q)
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[self._tcp_id].homogeneous.copy()

    def jacobian_tcp(self, q: object) -> np.ndarray:
        """Geometric Jacobian of the tcp, LOCAL_WORLD_ALIGNED.

        The twist is that of the tcp origin with both parts expressed in base
        axes: rows 0-2 linear velocity (m/s per rad/s), rows 3-5 angular
        velocity (rad/s per rad/s).

        Args:
            q: Arm joint positions (6,), rad.

        Returns:
            Jacobian of shape (6, 6).
        """
        q = as_joint_vector(q)
        return pin.computeFrameJacobian(
            self.model, self.data, q, self._tcp_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        ).copy()

    def gravity_torques(self, q: object, payload_kg: float = 0.0) -> np.ndarray:
        """Joint torques that hold the arm static against gravity (RNEA, zero velocity).

        The gripper (housing and both fingers) is part of the model. An extra
        held object can be added as a point mass at the tcp.

        Args:
            q: Arm joint positions (6,), rad.
            payload_kg: Point mass at the tcp (kg), >= 0.

        Returns:
            Torques (6,), N m, to be applied by the motors (feed-forward).
        """
        q = as_joint_vector(q)
        payload_kg = float(payload_kg)
        if not np.isfinite(payload_kg) or payload_kg < 0.0:
            raise InvalidInputError(f"payload_kg: expected a finite value >= 0, got {payload_kg}")
        tau = pin.rnea(self.model, self.data, q, self._zero, self._zero).copy()
        if payload_kg > 0.0:
            jac = pin.computeFrameJacobian(
                self.model, self.data, q, self._tcp_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
            )
            # Holding m at the tcp needs the upward force -m*g there: tau = J_v^T (-m g).
            tau -= jac[:3].T @ (payload_kg * self.model.gravity.linear)
        return tau


__all__ = ["ArmKinematics", "STANDARD_GRAVITY_M_S2", "as_joint_vector", "as_transform"]
