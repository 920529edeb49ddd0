"""Closed-loop MuJoCo behaviour: holding home, gripper width control, grasp and lift."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from robots.arx_r5 import GRIPPER_STROKE_M, HOME_QPOS_RAD, TCP_SITE
from robots.arx_r5.ik import IKSolver
from robots.arx_r5.scene import CUBE_BODY, make_cube_scene

# Gripper pointing straight down, fingers closing along world y: tool x = -z_world.
TOOL_DOWN_IN_BASE = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


def _tool_down_pose(pos_m: np.ndarray) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = TOOL_DOWN_IN_BASE
    pose[:3, 3] = pos_m
    return pose


def _drive(model, data, q_from, q_to, width_m, duration_s, on_step=None) -> None:
    """Ramp the joint targets linearly over 80 % of `duration_s`, then hold."""
    n = int(round(duration_s / model.opt.timestep))
    for i in range(n):
        alpha = min(1.0, (i + 1) / (0.8 * n))
        data.ctrl[:6] = q_from + (q_to - q_from) * alpha
        data.ctrl[6] = width_m
        mujoco.mj_step(model, data)
        if on_step is not None:
            on_step()


def test_home_pose_is_held_under_gravity_for_5_s(mj_model):
    data = mujoco.MjData(mj_model)
    mujoco.mj_resetDataKeyframe(mj_model, data, mj_model.key("home").id)
    mujoco.mj_forward(mj_model, data)
    site = mj_model.site(TCP_SITE).id
    start = data.site_xpos[site].copy()
    drift = 0.0
    for _ in range(int(round(5.0 / mj_model.opt.timestep))):
        mujoco.mj_step(mj_model, data)
        drift = max(drift, float(np.linalg.norm(data.site_xpos[site] - start)))
    assert drift < 1e-3
    np.testing.assert_allclose(data.qpos[:6], HOME_QPOS_RAD, atol=1e-3)
    # Gravity really acts on the arm, and the motors (PD + gravity feed-forward,
    # routed through the actuators by actuatorgravcomp) carry all of it.
    assert np.linalg.norm(data.qfrc_bias[:6]) > 1.0
    np.testing.assert_allclose(data.qfrc_actuator[:6], data.qfrc_bias[:6], atol=1e-3)
    assert np.all(np.abs(data.qfrc_passive[:6]) < 1e-3)


@pytest.mark.parametrize("width_m", [0.0, 0.03, 0.07, GRIPPER_STROKE_M])
def test_gripper_ctrl_is_the_total_width_with_mirrored_fingers(mj_model, width_m):
    data = mujoco.MjData(mj_model)
    mujoco.mj_resetDataKeyframe(mj_model, data, mj_model.key("home").id)
    _drive(mj_model, data, HOME_QPOS_RAD, HOME_QPOS_RAD, width_m, 1.0)
    left, right = data.qpos[6], data.qpos[7]
    assert left + right == pytest.approx(width_m, abs=5e-4)
    assert left == pytest.approx(right, abs=1e-4)


@pytest.mark.parametrize("cube_size_m", [0.03, 0.04, 0.05])
def test_gripper_grasps_a_cube_and_lifts_it_10cm_without_slipping(cube_size_m):
    model = make_cube_scene(cube_size_m=cube_size_m, cube_pos_m=(0.3, 0.0, cube_size_m / 2))
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    mujoco.mj_forward(model, data)
    cube, site = model.body(CUBE_BODY).id, model.site(TCP_SITE).id
    cube_start = data.xpos[cube].copy()

    ik = IKSolver()
    # Finger tips reach 25 mm past the tcp: a tcp 33 mm above the floor clears it by 8 mm.
    grasp_tcp = np.array([cube_start[0], cube_start[1], 0.033])
    above = ik.solve(_tool_down_pose(grasp_tcp + (0, 0, 0.12)), HOME_QPOS_RAD)
    grasp = ik.solve(_tool_down_pose(grasp_tcp), above.q)
    lifted = ik.solve(_tool_down_pose(grasp_tcp + (0, 0, 0.10)), grasp.q)
    assert above.converged and grasp.converged and lifted.converged

    _drive(model, data, HOME_QPOS_RAD, above.q, GRIPPER_STROKE_M, 1.5)
    _drive(model, data, above.q, grasp.q, GRIPPER_STROKE_M, 1.0)
    np.testing.assert_allclose(data.xpos[cube], cube_start, atol=2e-3)  # not pushed by the approach
    _drive(model, data, grasp.q, grasp.q, 0.0, 0.6)
    width_m = data.qpos[6] + data.qpos[7]
    assert width_m == pytest.approx(cube_size_m, abs=3e-3)  # stopped by the cube, not closed

    cube_in_tcp = data.xpos[cube] - data.site_xpos[site]
    slip = []
    _drive(model, data, grasp.q, lifted.q, 0.0, 1.5,
           on_step=lambda: slip.append(np.linalg.norm(data.xpos[cube] - data.site_xpos[site] - cube_in_tcp)))
    _drive(model, data, lifted.q, lifted.q, 0.0, 0.5)
    assert data.xpos[cube][2] - cube_start[2] > 0.095
    assert max(slip) < 3e-3
