"""mink IK on the MJCF: reachability, per-step behaviour, limits and validation."""

from __future__ import annotations

import mink
import numpy as np
import pytest

from robots.arx_r5 import HOME_QPOS_RAD, JOINT_LOWER_RAD, JOINT_NAMES, JOINT_UPPER_RAD, JOINT_VMAX_RAD_S
from robots.arx_r5.errors import IKError, InvalidInputError, RobotModelError
from robots.arx_r5.ik import IKSolver, pose_errors


def test_ik_reaches_100_random_reachable_poses(ik_solver, kin, random_configs):
    failures = []
    for i, q_true in enumerate(random_configs(100, seed=11)):
        target = kin.fk_tcp(q_true)  # Pinocchio/URDF FK: the check is independent of mink
        result = ik_solver.solve(target, HOME_QPOS_RAD)
        pos_err, rot_err = pose_errors(kin.fk_tcp(result.q), target)
        if not (result.converged and pos_err <= 1e-3 and rot_err <= 1e-2):
            failures.append((i, pos_err, rot_err))
        assert np.all(result.q >= JOINT_LOWER_RAD - 1e-9) and np.all(result.q <= JOINT_UPPER_RAD + 1e-9)
        assert result.pos_err_m == pytest.approx(pos_err, abs=1e-6)
    assert failures == []


def test_ik_reports_non_convergence_for_an_unreachable_pose(ik_solver):
    target = np.eye(4)
    target[:3, 3] = (1.5, 0.0, 0.3)  # twice the reach
    result = ik_solver.solve(target, HOME_QPOS_RAD, max_iters=30, restarts=2)
    assert not result.converged
    assert result.pos_err_m > 0.5
    assert result.iters <= 3 * 30


def test_step_moves_towards_target_within_velocity_and_joint_limits(ik_solver, kin):
    q_goal = np.array([0.6, 1.4, 1.0, -0.3, 0.4, 0.8])
    target = kin.fk_tcp(q_goal)
    q, dt = HOME_QPOS_RAD.copy(), 0.02
    errors = []
    for _ in range(150):
        q_next = ik_solver.step(target, q, dt)
        assert np.all(np.abs(q_next - q) <= JOINT_VMAX_RAD_S * dt + 1e-9)
        assert np.all(q_next >= JOINT_LOWER_RAD - 1e-9) and np.all(q_next <= JOINT_UPPER_RAD + 1e-9)
        q = q_next
        errors.append(pose_errors(kin.fk_tcp(q), target)[0])
    assert errors[-1] < 1e-4
    assert errors[10] < errors[0]


def test_step_clips_a_state_just_past_a_limit(ik_solver, kin):
    q = HOME_QPOS_RAD.copy()
    q[1] = JOINT_LOWER_RAD[1] - 0.01
    q_next = ik_solver.step(kin.fk_tcp(HOME_QPOS_RAD), q, 0.01)
    assert q_next[1] >= JOINT_LOWER_RAD[1] - 1e-9


def test_solver_only_has_the_arm_joints(ik_solver):
    model = ik_solver.model
    assert model.nq == 6 and model.nv == 6
    assert tuple(model.joint(i).name for i in range(model.njnt)) == JOINT_NAMES


def test_posture_target_acts_only_as_a_tiny_bias(kin):
    # Repeated steps settle where the frame task and the posture pull balance:
    # a strong posture cost leaves the tcp off target, the default one does not.
    q_goal = np.array([0.2, 1.6, 1.2, 0.3, -0.5, 0.4])
    target = kin.fk_tcp(q_goal)
    settled = {}
    for cost in (1.0, IKSolver().posture_task.cost[0]):
        solver, q = IKSolver(posture_cost=cost), q_goal.copy()
        for _ in range(100):
            q = solver.step(target, q, 0.05)
        settled[cost] = pose_errors(kin.fk_tcp(q), target)[0]
    strong, default = settled.values()
    assert default < 1e-4
    assert strong > 10 * default


@pytest.mark.parametrize(
    ("target", "q", "dt"),
    [
        (np.eye(3), HOME_QPOS_RAD, 0.01),
        (np.diag([1.0, 1.0, -1.0, 1.0]), HOME_QPOS_RAD, 0.01),  # a reflection, not a rotation
        (np.full((4, 4), np.nan), HOME_QPOS_RAD, 0.01),
        (np.eye(4), np.zeros(7), 0.01),
        (np.eye(4), HOME_QPOS_RAD, 0.0),
        (np.eye(4), HOME_QPOS_RAD, float("nan")),
    ],
)
def test_bad_step_input_raises_typed_error(ik_solver, target, q, dt):
    with pytest.raises(InvalidInputError):
        ik_solver.step(target, q, dt)


def test_bad_solve_input_raises_typed_error(ik_solver):
    with pytest.raises(RobotModelError, match="max_iters"):
        ik_solver.solve(np.eye(4), HOME_QPOS_RAD, max_iters=0)
    with pytest.raises(InvalidInputError, match="q_init"):
        ik_solver.solve(np.eye(4), [0.0] * 3)


def test_bad_solver_settings_raise_typed_error():
    with pytest.raises(InvalidInputError, match="mink"):
        IKSolver(position_cost=-1.0)
    with pytest.raises(InvalidInputError, match="solve_dt"):
        IKSolver(solve_dt=0.0)


def test_qp_failure_is_reported_as_ik_error(ik_solver, monkeypatch):
    def no_solution(*args, **kwargs):
        raise mink.NoSolutionFound("daqp")

    monkeypatch.setattr(mink, "solve_ik", no_solution)
    with pytest.raises(IKError, match="no solution"):
        ik_solver.step(np.eye(4), HOME_QPOS_RAD, 0.01)
