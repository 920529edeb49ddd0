"""The MJCF, the URDF and `robots.arx_r5` constants describe the same arm."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from robots.arx_r5 import (
    ARM_JOINTS,
    DRIVER_KD,
    DRIVER_KP,
    FINGER_TRAVEL_M,
    GRIPPER_JOINT_NAMES,
    GRIPPER_STROKE_M,
    HOME_QPOS_RAD,
    JOINT_LOWER_RAD,
    JOINT_NAMES,
    JOINT_TORQUE_LIMIT_NM,
    JOINT_TORQUE_MAX_NM,
    MOTOR_MODEL_TORQUE_MAX_NM,
    JOINT_UPPER_RAD,
    LINK_MASSES_KG,
    MJCF_PATH,
    TCP_OFFSET_IN_LINK6_M,
    TCP_SITE,
    URDF_PATH,
)

ALL_JOINTS = (*JOINT_NAMES, *GRIPPER_JOINT_NAMES)


def _urdf_joints() -> dict[str, ET.Element]:
    root = ET.parse(URDF_PATH).getroot()
    return {j.get("name"): j for j in root.findall("joint")}


def _floats(text: str) -> np.ndarray:
    return np.array([float(v) for v in text.split()])


def _rotation_angle(rot_a: np.ndarray, rot_b: np.ndarray) -> float:
    cos_angle = (np.trace(rot_a.T @ rot_b) - 1.0) / 2.0
    return float(np.arccos(np.clip(cos_angle, -1.0, 1.0)))


def test_tcp_pose_urdf_equals_mjcf_over_200_random_configs(mj_model, kin, random_configs):
    data = mujoco.MjData(mj_model)
    site = mj_model.site(TCP_SITE).id
    finger_rng = np.random.default_rng(7)
    pos_errs, rot_errs = [], []
    for q in random_configs(200, seed=0):
        data.qpos[:6] = q
        data.qpos[6:8] = finger_rng.uniform(0.0, FINGER_TRAVEL_M)  # fingers must not move the tcp
        mujoco.mj_kinematics(mj_model, data)
        tcp_in_base = kin.fk_tcp(q)
        pos_errs.append(np.linalg.norm(tcp_in_base[:3, 3] - data.site_xpos[site]))
        rot_errs.append(_rotation_angle(tcp_in_base[:3, :3], data.site_xmat[site].reshape(3, 3)))
    assert max(pos_errs) < 1e-6
    assert max(rot_errs) < 1e-5


def test_tcp_at_zero_matches_the_facts_and_sits_on_link6_x(mj_model, kin):
    # Facts: at q = 0 the tcp is near (0.253, 0, 0.164) m.
    np.testing.assert_allclose(kin.fk_tcp(np.zeros(6))[:3, 3], (0.253, 0.0, 0.164), atol=1e-3)
    np.testing.assert_allclose(mj_model.site(TCP_SITE).pos, TCP_OFFSET_IN_LINK6_M, atol=0)
    assert mj_model.body(mj_model.site(TCP_SITE).bodyid[0]).name == "link6"


def test_joint_axes_and_limits_match_between_files_and_constants(mj_model):
    urdf = _urdf_joints()
    for k, name in enumerate(ALL_JOINTS):
        joint = mj_model.joint(name)
        np.testing.assert_allclose(_floats(urdf[name].find("axis").get("xyz")), joint.axis, atol=0)
        limit = urdf[name].find("limit")
        urdf_range = (float(limit.get("lower")), float(limit.get("upper")))
        np.testing.assert_allclose(urdf_range, joint.range, atol=0)
        if k < 6:
            spec = ARM_JOINTS[name]
            np.testing.assert_allclose(joint.range, (spec.lower_rad, spec.upper_rad), atol=0)
            assert float(limit.get("velocity")) == spec.vmax_rad_s
            assert float(limit.get("effort")) == spec.torque_max_nm
        else:
            np.testing.assert_allclose(joint.range, (0.0, FINGER_TRAVEL_M), atol=0)
    # The fingers are mirrored and the right one mimics the left.
    np.testing.assert_allclose(mj_model.joint("finger_left").axis, -mj_model.joint("finger_right").axis)
    assert urdf["finger_right"].find("mimic").get("joint") == "finger_left"


def test_joint_axes_match_in_the_world_at_random_configs(mj_model, random_configs):
    pin_model = pin.buildModelFromUrdf(str(URDF_PATH))
    pin_data = pin_model.createData()
    data = mujoco.MjData(mj_model)
    for q in random_configs(20, seed=3):
        data.qpos[:6] = q
        mujoco.mj_kinematics(mj_model, data)
        pin.forwardKinematics(pin_model, pin_data, np.r_[q, 0.0, 0.0])
        for name in ALL_JOINTS:
            jid = pin_model.getJointId(name)
            axis_local = _floats(_urdf_joints()[name].find("axis").get("xyz"))
            axis_world = pin_data.oMi[jid].rotation @ axis_local
            np.testing.assert_allclose(axis_world, data.xaxis[mj_model.joint(name).id], atol=1e-12)
            np.testing.assert_allclose(
                pin_data.oMi[jid].translation, data.xanchor[mj_model.joint(name).id], atol=1e-12
            )


def test_inertials_match_between_files_and_constants(mj_model):
    pin_model = pin.buildModelFromUrdf(str(URDF_PATH))
    for body, mass_kg in LINK_MASSES_KG.items():
        if body == "base_link":
            # Pinocchio folds the fixed root link into the universe; read it from the URDF.
            link = ET.parse(URDF_PATH).getroot().find("link[@name='base_link']/inertial")
            assert float(link.find("mass").get("value")) == mass_kg
            np.testing.assert_allclose(_floats(link.find("origin").get("xyz")), mj_model.body(body).ipos)
            continue
        inertia = pin_model.inertias[pin_model.getJointId(_joint_of(body))]
        mj_body = mj_model.body(body)
        assert mj_body.mass[0] == pytest.approx(mass_kg, abs=1e-12)
        assert inertia.mass == pytest.approx(mass_kg, abs=1e-12)
        np.testing.assert_allclose(inertia.lever, mj_body.ipos, atol=1e-12)
        # MuJoCo stores principal inertia with its frame in iquat.
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, mj_body.iquat)
        rot = rot.reshape(3, 3)
        np.testing.assert_allclose(inertia.inertia, rot @ np.diag(mj_body.inertia) @ rot.T, atol=1e-12)
    total = sum(LINK_MASSES_KG.values())
    assert mj_model.body("base_link").subtreemass[0] == pytest.approx(total, abs=1e-12)


def _joint_of(body: str) -> str:
    parents = {f"link{i}": f"joint{i}" for i in range(1, 7)}
    parents.update(finger_left_link="finger_left", finger_right_link="finger_right")
    return parents[body]


def test_mjcf_contract_names_keyframe_and_actuators(mj_model):
    assert tuple(mj_model.joint(i).name for i in range(mj_model.njnt)) == ALL_JOINTS
    assert mj_model.body(1).name == "base_link" and mj_model.body_parentid[1] == 0
    np.testing.assert_allclose(mj_model.body("base_link").pos, 0.0)
    names = tuple(mj_model.actuator(i).name for i in range(mj_model.nu))
    assert names == (*(f"act_{j}" for j in JOINT_NAMES), "act_gripper")
    for k, name in enumerate(JOINT_NAMES):
        act = mj_model.actuator(f"act_{name}")
        assert mj_model.joint(act.trnid[0]).name == name
        np.testing.assert_allclose(act.ctrlrange, (JOINT_LOWER_RAD[k], JOINT_UPPER_RAD[k]))
        torque_range = (-JOINT_TORQUE_LIMIT_NM[k], JOINT_TORQUE_LIMIT_NM[k])
        np.testing.assert_allclose(act.forcerange, torque_range)
        # The env's servo has the real driver's stiffness and damping (position actuator bias: -kp q - kv dq).
        np.testing.assert_allclose(act.gainprm[0], DRIVER_KP[k])
        np.testing.assert_allclose(act.biasprm[:3], (0.0, -DRIVER_KP[k], -DRIVER_KD[k]))
        # PD + gravity feed-forward together stay within what the motor can be commanded.
        np.testing.assert_allclose(mj_model.jnt_actfrcrange[mj_model.joint(name).id], torque_range)
        assert mj_model.jnt_actgravcomp[mj_model.joint(name).id] == 1
    np.testing.assert_allclose(mj_model.actuator("act_gripper").ctrlrange, (0.0, GRIPPER_STROKE_M))
    home = mj_model.key("home")
    np.testing.assert_allclose(home.qpos, np.r_[HOME_QPOS_RAD, FINGER_TRAVEL_M, FINGER_TRAVEL_M])
    np.testing.assert_allclose(home.ctrl, np.r_[HOME_QPOS_RAD, GRIPPER_STROKE_M])


def test_robot_geoms_never_collide_with_each_other_but_with_the_scene(mj_model):
    for g in range(mj_model.ngeom):
        # contype 2 & conaffinity 1 == 0 for robot pairs; scene geoms default to 1/1.
        assert (mj_model.geom_contype[g], mj_model.geom_conaffinity[g]) == (2, 1)


def test_mjcf_attaches_with_mjspec_and_dm_control(tmp_path):
    parent = mujoco.MjSpec()
    # Same options as the arm file, so MuJoCo reports no attach conflict.
    parent.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    parent.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    parent.option.impratio = 10.0
    parent.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=(1, 1, 0.1))
    frame = parent.worldbody.add_frame(pos=(0.1, 0.2, 0.7))
    parent.attach(mujoco.MjSpec.from_file(str(MJCF_PATH)), prefix="arm/", frame=frame)
    model = parent.compile()
    np.testing.assert_allclose(model.body("arm/base_link").pos, (0.1, 0.2, 0.7))
    np.testing.assert_allclose(model.key("arm/home").qpos[:6], HOME_QPOS_RAD)

    from dm_control import mjcf

    arena = mjcf.RootElement(model="arena")
    arena.worldbody.add("geom", type="plane", size=(1, 1, 0.1))
    site = arena.worldbody.add("site", name="mount", pos=(0, 0, 0.7))
    site.attach(mjcf.from_path(str(MJCF_PATH)))
    physics = mjcf.Physics.from_mjcf_model(arena)
    assert physics.model.nu == 7
    assert physics.model.site("arx_r5/tcp").id >= 0


def test_joint_torque_limit_is_the_smaller_of_joint_peak_and_motor_range():
    for k, spec in enumerate(ARM_JOINTS.values()):
        motor = MOTOR_MODEL_TORQUE_MAX_NM[spec.motor_model]
        assert JOINT_TORQUE_LIMIT_NM[k] == min(JOINT_TORQUE_MAX_NM[k], motor)
    np.testing.assert_allclose(JOINT_TORQUE_LIMIT_NM, [28, 28, 28, 10, 10, 10])
