"""Attach the arm into a MuJoCo scene, a minimal floor + cube scene, and name lookups in a compiled scene.

`attach_arm` is the supported way to put `arx_r5.xml` into a task scene with
`mujoco.MjSpec`. `make_cube_scene` builds the small scene the robot tests use
(floor, light, one free cube); task environments build their own. `require_id`
is the one "name -> id, or raise" that the env and the virtual arm share.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import mujoco
import numpy as np

from robots.arx_r5 import MJCF_PATH
from robots.arx_r5.errors import InvalidInputError, ModelFileError

CUBE_BODY: str = "cube"
"""Name of the free cube body in `make_cube_scene`."""


def attach_arm(
    parent: mujoco.MjSpec,
    prefix: str = "arm/",
    pos_m: Sequence[float] = (0.0, 0.0, 0.0),
    quat_wxyz: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
    mjcf_path: Path = MJCF_PATH,
) -> None:
    """Attach the arm to the world body of `parent`, in place.

    The arm's keyframe `home` is merged into the parent (MuJoCo fills the
    parent's other degrees of freedom with their defaults). The parent keeps
    its own `<option>`; copy the arm's `cone="elliptic"` and `impratio` for
    stable grasps (see the README).

    Args:
        parent: Scene spec to attach into.
        prefix: Prefix for every arm element name (`arm/joint1`, `arm/tcp`, ...).
        pos_m: Position (3,) of `base_link` in the parent world frame (m).
        quat_wxyz: Orientation (4,) of `base_link`, unit quaternion (w, x, y, z).
        mjcf_path: Robot MJCF.
    """
    if not Path(mjcf_path).is_file():
        raise ModelFileError(f"MJCF not found: {mjcf_path}")
    pos = np.asarray(pos_m, dtype=np.float64)
    quat = np.asarray(quat_wxyz, dtype=np.float64)
    if pos.shape != (3,) or quat.shape != (4,) or not np.all(np.isfinite(np.r_[pos, quat])):
        raise InvalidInputError(f"pos_m (3,) and quat_wxyz (4,) must be finite, got {pos}, {quat}")
    if not np.isclose(np.linalg.norm(quat), 1.0, atol=1e-6):
        raise InvalidInputError(f"quat_wxyz: expected a unit quaternion, got {quat}")
    frame = parent.worldbody.add_frame(pos=pos, quat=quat)
    parent.attach(mujoco.MjSpec.from_file(str(mjcf_path)), prefix=prefix, frame=frame)


def make_cube_scene(
    cube_size_m: float = 0.04,
    cube_pos_m: Sequence[float] = (0.3, 0.0, 0.02),
    cube_mass_kg: float = 0.05,
    timestep_s: float = 0.002,
) -> mujoco.MjModel:
    """Floor, light, the arm at the origin and one free cube resting on the floor.

    Args:
        cube_size_m: Cube edge length (m).
        cube_pos_m: Initial cube centre (3,) in the world (m).
        cube_mass_kg: Cube mass (kg).
        timestep_s: Physics time step (s).

    Returns:
        The compiled model; its keyframe `home` puts the arm at home and the
        cube at `cube_pos_m`.
    """
    cube_pos = np.asarray(cube_pos_m, dtype=np.float64)
    if cube_pos.shape != (3,) or not np.all(np.isfinite(cube_pos)):
        raise InvalidInputError(f"cube_pos_m: expected 3 finite values (m), got {cube_pos_m}")
    if not (0.0 < cube_size_m < 0.088 and cube_mass_kg > 0.0 and timestep_s > 0.0):
        raise InvalidInputError(
            "cube_size_m in (0, 0.088) m, cube_mass_kg > 0 and timestep_s > 0 expected, got "
            f"{cube_size_m}, {cube_mass_kg}, {timestep_s}"
        )
    # Start from the arm's own spec: its options and names stay as they are.
    spec = mujoco.MjSpec.from_file(str(MJCF_PATH))
    spec.option.timestep = timestep_s
    world = spec.worldbody
    world.add_light(pos=(0.0, 0.0, 2.0), dir=(0.0, 0.0, -1.0))
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=(2.0, 2.0, 0.1))
    cube = world.add_body(name=CUBE_BODY, pos=cube_pos)
    cube.add_freejoint(name="cube_free")
    half = cube_size_m / 2.0
    cube.add_geom(
        name="cube_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=(half, half, half),
        mass=cube_mass_kg, condim=4, friction=(1.0, 0.02, 0.0001), rgba=(0.8, 0.2, 0.2, 1.0),
    )
    home = spec.key("home")
    home.qpos = [*home.qpos, *cube_pos, 1.0, 0.0, 0.0, 0.0]
    return spec.compile()


def require_id(
    model: mujoco.MjModel, kind: mujoco.mjtObj, name: str, error: type[Exception] = ModelFileError
) -> int:
    """Id of the element ``name`` of type ``kind`` in ``model``.

    Raises:
        error: The model has no such element (the caller's package error; `ModelFileError` by default).
    """
    i = mujoco.mj_name2id(model, kind, name)
    if i < 0:
        raise error(f"model has no {kind.name} named {name!r}")
    return i


__all__ = ["CUBE_BODY", "attach_arm", "make_cube_scene", "require_id"]
