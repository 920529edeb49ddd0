"""Scene helpers: attaching the arm and the floor + cube test scene."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from robots.arx_r5 import HOME_QPOS_RAD
from robots.arx_r5.errors import InvalidInputError, ModelFileError
from robots.arx_r5.scene import CUBE_BODY, attach_arm, make_cube_scene


def test_attach_arm_places_base_and_prefixes_names():
    spec = mujoco.MjSpec()
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    quat = np.array([np.cos(0.25), 0.0, 0.0, np.sin(0.25)])  # 0.5 rad about z
    attach_arm(spec, prefix="left/", pos_m=(0.2, -0.1, 0.75), quat_wxyz=quat)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.xpos[model.body("left/base_link").id], (0.2, -0.1, 0.75))
    np.testing.assert_allclose(data.xquat[model.body("left/base_link").id], quat, atol=1e-12)
    assert model.actuator("left/act_gripper").id == 6
    np.testing.assert_allclose(model.key("left/home").qpos[:6], HOME_QPOS_RAD)


def test_attach_arm_rejects_bad_arguments(tmp_path):
    with pytest.raises(InvalidInputError, match="quat_wxyz"):
        attach_arm(mujoco.MjSpec(), quat_wxyz=(1.0, 1.0, 0.0, 0.0))
    with pytest.raises(InvalidInputError):
        attach_arm(mujoco.MjSpec(), pos_m=(0.0, 0.0))
    with pytest.raises(ModelFileError):
        attach_arm(mujoco.MjSpec(), mjcf_path=tmp_path / "none.xml")


def test_cube_scene_cube_rests_on_the_floor():
    model = make_cube_scene(cube_size_m=0.04, cube_pos_m=(0.3, 0.05, 0.02))
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    for _ in range(500):
        mujoco.mj_step(model, data)
    np.testing.assert_allclose(data.xpos[model.body(CUBE_BODY).id], (0.3, 0.05, 0.02), atol=1e-3)


@pytest.mark.parametrize(
    "kwargs", [{"cube_size_m": 0.1}, {"cube_mass_kg": 0.0}, {"cube_pos_m": (0.3, 0.0)}, {"timestep_s": -1.0}]
)
def test_cube_scene_rejects_bad_arguments(kwargs):
    with pytest.raises(InvalidInputError):
        make_cube_scene(**kwargs)
