"""Differential inverse kinematics of the arm with mink, on the MJCF.

The solver works on an arm-only copy of the MJCF (finger joints, their
tendon, equality, actuators and keyframe removed), so its configuration is
exactly the six `JOINT_NAMES` and the fingers can never move. One QP per
step: a FrameTask on the `tcp` site plus a small PostureTask, subject to the
joint position limits (ConfigurationLimit) and velocity limits
(VelocityLimit), solved with daqp.

The base frame is the MJCF world frame: `base_link` sits at the origin.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import mink
import mujoco
import numpy as np

from robots.arx_r5 import (
    GRIPPER_JOINT_NAMES,
    HOME_QPOS_RAD,
    JOINT_LOWER_RAD,
    JOINT_NAMES,
    JOINT_UPPER_RAD,
    JOINT_VMAX_RAD_S,
    MJCF_PATH,
    TCP_SITE,
)
from robots.arx_r5.errors import IKError, InvalidInputError, ModelFileError
from robots.arx_r5.kinematics import as_joint_vector, as_transform


class IKResult(NamedTuple):
    """Outcome of `IKSolver.solve`.

    Attributes:
        q: Final arm joint positions (6,), rad.
        pos_err_m: Distance between the reached and target tcp positions (m).
        rot_err_rad: Angle of the residual tcp rotation (rad).
        converged: Both errors are within the requested tolerances.
        iters: QP steps taken.
    """

    q: np.ndarray
    pos_err_m: float
    rot_err_rad: float
    converged: bool
    iters: int


def load_arm_only_model(mjcf_path: Path = MJCF_PATH) -> mujoco.MjModel:
    """Compile the MJCF without the gripper's degrees of freedom.

    Args:
        mjcf_path: Robot MJCF.

    Returns:
        A model whose joints are exactly `JOINT_NAMES`, in order.

    Raises:
        ModelFileError: The file is missing or lacks a needed joint or the tcp site.
    """
    if not Path(mjcf_path).is_file():
        raise ModelFileError(f"MJCF not found: {mjcf_path}")
    spec = mujoco.MjSpec.from_file(str(mjcf_path))
    # Everything that references the finger joints has to go before the joints.
    for element in [*spec.actuators, *spec.tendons, *spec.equalities, *spec.keys]:
        spec.delete(element)
    for name in GRIPPER_JOINT_NAMES:
        joint = spec.joint(name)
        if joint is None:
            raise ModelFileError(f"{mjcf_path}: no joint named {name!r}")
        spec.delete(joint)
    model = spec.compile()
    names = tuple(model.joint(i).name for i in range(model.njnt))
    if names != JOINT_NAMES:
        raise ModelFileError(f"{mjcf_path}: expected joints {JOINT_NAMES}, got {names}")
    if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, TCP_SITE) < 0:
        raise ModelFileError(f"{mjcf_path}: no site named {TCP_SITE!r}")
    return model


def _positive_seconds(value: object, name: str) -> float:
    """Validate a duration: a finite number > 0 (s)."""
    try:
        seconds = float(value)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name}: expected a number of seconds, got {value!r}") from exc
    if not (np.isfinite(seconds) and seconds > 0.0):
        raise InvalidInputError(f"{name}: expected a finite value > 0 s, got {value}")
    return seconds


def pose_errors(reached: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    """Position (m) and rotation-angle (rad) error between two (4, 4) poses."""
    pos_err = float(np.linalg.norm(reached[:3, 3] - target[:3, 3]))
    cos_angle = (np.trace(target[:3, :3].T @ reached[:3, :3]) - 1.0) / 2.0
    return pos_err, float(np.arccos(np.clip(cos_angle, -1.0, 1.0)))


class IKSolver:
    """mink IK for the tcp site, reusing one Configuration, task set and limit set.

    Args:
        mjcf_path: Robot MJCF.
        position_cost: FrameTask position cost (1/m).
        orientation_cost: FrameTask orientation cost (1/rad).
        posture_cost: PostureTask cost (1/rad); only regularises, keep it small.
        lm_damping: Levenberg-Marquardt damping of the frame task (keeps steps
            bounded near singularities and for unreachable targets).
        posture_target: Joint positions (6,) the posture task pulls towards;
            defaults to `HOME_QPOS_RAD`.
        solve_dt: Integration step (s) of one `solve` iteration; together with
            the velocity limits it caps the per-iteration joint change.
    """

    def __init__(
        self,
        mjcf_path: Path = MJCF_PATH,
        *,
        position_cost: float = 1.0,
        orientation_cost: float = 0.5,
        posture_cost: float = 1e-4,
        lm_damping: float = 1e-3,
        posture_target: object = HOME_QPOS_RAD,
        solve_dt: float = 0.05,
    ) -> None:
        solve_dt = _positive_seconds(solve_dt, "solve_dt")
        self.model = load_arm_only_model(mjcf_path)
        self.configuration = mink.Configuration(self.model)
        try:
            self.frame_task = mink.FrameTask(
                TCP_SITE, "site", position_cost=position_cost, orientation_cost=orientation_cost,
                lm_damping=lm_damping,
            )
            self.posture_task = mink.PostureTask(self.model, cost=posture_cost)
        except mink.MinkError as exc:
            raise InvalidInputError(f"IK task costs/damping rejected by mink: {exc}") from exc
        self.posture_task.set_target(as_joint_vector(posture_target, "posture_target"))
        self.tasks = [self.frame_task, self.posture_task]
        self.limits = [
            mink.ConfigurationLimit(self.model),
            mink.VelocityLimit(self.model, dict(zip(JOINT_NAMES, JOINT_VMAX_RAD_S))),
        ]
        self.solve_dt = solve_dt

    def set_posture_target(self, q: object) -> None:
        """Set the joint positions (6,), rad, that the posture task pulls towards."""
        self.posture_task.set_target(as_joint_vector(q, "posture_target"))

    def tcp_in_base(self, q: object) -> np.ndarray:
        """MuJoCo forward kinematics of the tcp site: (4, 4) pose for joints `q` (6,)."""
        self.configuration.update(as_joint_vector(q))
        return self.configuration.get_transform_frame_to_world(TCP_SITE, "site").as_matrix()

    def _qp_step(self, dt: float) -> np.ndarray:
        """Solve one QP at the current configuration; return the integrated joints (6,)."""
        try:
            velocity = mink.solve_ik(
                self.configuration, self.tasks, dt, solver="daqp", limits=self.limits
            )
        except mink.NoSolutionFound as exc:
            raise IKError(f"daqp found no solution at q={self.configuration.q}: {exc}") from exc
        return self.configuration.integrate(velocity, dt)

    def step(self, tcp_in_base: object, q: object, dt: float) -> np.ndarray:
        """One QP step towards a tcp target, for per-control-step use.

        Args:
            tcp_in_base: Target tcp pose (4, 4) in the base frame, metres.
            q: Current arm joint positions (6,), rad; clipped into the joint
                limits first (a measured state can sit just past a limit).
            dt: Control period (s); joint velocities stay within the limits over it.

        Returns:
            Next arm joint positions (6,), rad, within the joint limits.
        """
        target = as_transform(tcp_in_base, "tcp_in_base")
        dt = _positive_seconds(dt, "dt")
        q = np.clip(as_joint_vector(q), JOINT_LOWER_RAD, JOINT_UPPER_RAD)
        self.configuration.update(q)
        self.frame_task.set_target(mink.SE3.from_matrix(target))
        return self._qp_step(dt)

    def solve(
        self,
        tcp_in_base: object,
        q_init: object,
        max_iters: int = 200,
        pos_tol_m: float = 1e-3,
        rot_tol_rad: float = 1e-2,
        restarts: int = 50,
        seed: int = 0,
    ) -> IKResult:
        """Iterate QP steps from `q_init` until the tcp reaches the target.

        Differential IK can stall at a joint limit or in a far branch of the
        arm. When an attempt stalls or runs out of iterations, the solver
        restarts from a random configuration within the limits: joint 1
        faces the target (or away from it), the other joints follow an
        arcsine distribution, which favours the limits where the stubborn
        basins lie. The generator is seeded with `seed`, so results are
        reproducible. A converged first attempt costs about 10-20 steps.

        Args:
            tcp_in_base: Target tcp pose (4, 4) in the base frame, metres.
            q_init: Initial arm joint positions (6,), rad.
            max_iters: Maximum QP steps per attempt (>= 1).
            pos_tol_m: Position tolerance (m).
            rot_tol_rad: Rotation tolerance (rad).
            restarts: Extra attempts from random configurations (>= 0).
            seed: Seed of the restart configurations.

        Returns:
            The first converged `IKResult`, else the attempt with the smallest
            error; `iters` counts the QP steps of all attempts.
        """
        target = as_transform(tcp_in_base, "tcp_in_base")
        q = as_joint_vector(q_init, "q_init")
        if int(max_iters) < 1 or int(restarts) < 0:
            raise InvalidInputError(
                f"max_iters >= 1 and restarts >= 0 expected, got {max_iters} and {restarts}"
            )
        self.frame_task.set_target(mink.SE3.from_matrix(target))
        rng = np.random.default_rng(seed)
        base_yaws = _base_yaw_candidates(target)
        best: IKResult | None = None
        total_iters = 0
        for attempt in range(int(restarts) + 1):
            if attempt > 0:
                span = JOINT_UPPER_RAD - JOINT_LOWER_RAD
                q = JOINT_LOWER_RAD + rng.beta(0.5, 0.5, size=span.shape) * span
                q[0] = base_yaws[attempt % len(base_yaws)]
            result = self._descend(target, q, int(max_iters), pos_tol_m, rot_tol_rad)
            total_iters += result.iters
            if best is None or _error_score(result) < _error_score(best):
                best = result
            if result.converged:
                break
        return best._replace(iters=total_iters)

    def _descend(
        self, target: np.ndarray, q: np.ndarray, max_iters: int, pos_tol_m: float, rot_tol_rad: float
    ) -> IKResult:
        """One attempt: QP steps until converged, stalled or `max_iters` steps."""
        self.configuration.update(np.clip(q, JOINT_LOWER_RAD, JOINT_UPPER_RAD))
        best_score, since_best, iters = np.inf, 0, 0
        while True:
            reached = self.configuration.get_transform_frame_to_world(TCP_SITE, "site").as_matrix()
            pos_err, rot_err = pose_errors(reached, target)
            converged = pos_err <= pos_tol_m and rot_err <= rot_tol_rad
            result = IKResult(self.configuration.q.copy(), pos_err, rot_err, converged, iters)
            score = _error_score(result)
            if score < 0.95 * best_score:
                best_score, since_best = score, 0
            else:
                since_best += 1
            if converged or iters >= max_iters or since_best > _STALL_ITERS:
                return result
            self.configuration.update(self._qp_step(self.solve_dt))
            iters += 1


_STALL_ITERS: int = 15
"""Steps without a 5 % error decrease after which an attempt counts as stalled."""


def _base_yaw_candidates(target: np.ndarray) -> np.ndarray:
    """Joint-1 angles (rad) that face the target, or face away from it, within the limits.

    The arm reaches forward or folds back over its base, so the tcp azimuth
    phi is served by joint 1 near phi or phi + pi; restarts seed joint 1 there.
    """
    phi = float(np.arctan2(target[1, 3], target[0, 3]))
    candidates = np.array([phi, phi + np.pi, phi - np.pi, phi + 2 * np.pi, phi - 2 * np.pi])
    inside = (candidates >= JOINT_LOWER_RAD[0]) & (candidates <= JOINT_UPPER_RAD[0])
    return candidates[inside]


def _error_score(result: IKResult) -> float:
    """Scalar pose error used to rank attempts: metres plus 0.1 m per radian."""
    return result.pos_err_m + 0.1 * result.rot_err_rad


__all__ = ["IKResult", "IKSolver", "load_arm_only_model", "pose_errors"]
