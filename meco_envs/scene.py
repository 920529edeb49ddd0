"""Programmatic task scenes (MuJoCo MjSpec) around the ARX-R5-like arm.

The arm MJCF from `robots.arx_r5` is the root of the spec, with its `base_link` at the
world origin and the table top at z = 0, so the world frame is the arm's base
frame and the IK needs no extra transform. Cubes lie in front of the arm
(+x). The ``front`` camera sits beyond the workspace and looks back at the arm
(image right = world +y); the optional ``wrist`` camera rides on link6.

`build_task_model` is the one entry point that other packages (the CAN virtual
arm) use to get exactly the env's scene. Randomized scenes contain extra
static distractor geoms and a pool of textured materials; `randomize_scene`
then re-draws colours, textures, lighting, distractor poses and a small
camera-pose jitter in place on the compiled model (RoboTwin-2.0-style domain
randomization), so an env compiles its model once and re-randomizes each reset.

Rendering is configured for fast software rendering: no shadows (lights have
``castshadow=false`` and a tiny shadow map), no reflections, no skybox.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from meco_envs.errors import SceneError
from meco_envs.tasks import CUBE_SETS, require_task, sort_slots_xy
from robots.arx_r5 import MJCF_PATH
from robots.arx_r5.scene import require_id

PHYSICS_DT_S = 0.0125
"""Physics time step (s); see README for the speed / grasp-stability trade-off."""
CONTROL_HZ = 10.0
"""Control (action) rate (Hz)."""
N_SUBSTEPS = int(round(1.0 / (CONTROL_HZ * PHYSICS_DT_S)))
"""Physics steps per control step."""

TABLE_HALF_SIZE_M = (0.40, 0.55, 0.02)
TABLE_CENTER_XY_M = (0.25, 0.0)
FRONT_CAMERA_POS_M = np.array([0.68, 0.0, 0.58])
FRONT_CAMERA_TARGET_M = np.array([0.22, 0.0, 0.10])
FRONT_CAMERA_FOVY_DEG = 42.0
WRIST_CAMERA_BODY = "link6"
CAMERA_NAMES = ("front", "wrist")
CAMERA_JITTER_POS_M = 0.015
"""Std of the randomized front camera position jitter (m)."""
CAMERA_JITTER_ROT_RAD = 0.02
"""Std of the randomized front camera orientation jitter (rad, per axis)."""
N_DISTRACTORS = 4
N_TEXTURES = 6
OFFSCREEN_SIZE = (640, 480)
"""Offscreen framebuffer (width, height): the largest image `render` can make."""

CLEAN_CUBE_RGBA = ((0.85, 0.2, 0.15, 1.0), (0.2, 0.65, 0.25, 1.0), (0.2, 0.35, 0.85, 1.0))
CLEAN_TABLE_RGBA = (0.62, 0.5, 0.38, 1.0)
FLOOR_RGBA = (0.30, 0.31, 0.33, 1.0)
SCENE_EXTENT_M = 1.71
"""Model extent (m) that sets the clip planes; the arm and table span about this much."""
SLOT_RGBA = (0.25, 0.22, 0.2, 1.0)
SLOT_MARGIN_M = 0.004
"""How much (m) a slot marker extends beyond its cube's footprint on each side."""
CUBE_TINT_RANGE = (0.7, 1.15)
"""Randomized cube colours scale the clean colour by this range, so each cube keeps its hue name."""


def look_at_quat(pos: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Quaternion (w, x, y, z) of a MuJoCo camera at `pos` looking at `target`.

    MuJoCo cameras look along their -z axis with +y up in the image.
    """
    forward = np.asarray(target, float) - np.asarray(pos, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    cam_up = np.cross(right, forward)
    rot = np.column_stack([right, cam_up, -forward])
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rot.flatten())
    return quat


def _add_assets(spec: mujoco.MjSpec, randomized: bool) -> None:
    if not randomized:
        return
    # A fixed pool of procedural textures; episodes pick one per object and tint it.
    builtins = [mujoco.mjtBuiltin.mjBUILTIN_CHECKER, mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
                mujoco.mjtBuiltin.mjBUILTIN_FLAT]
    for k in range(N_TEXTURES):
        spec.add_texture(
            name=f"rand_tex_{k}", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=builtins[k % 3],
            width=32, height=32, rgb1=[1.0, 1.0, 1.0], rgb2=[0.35 + 0.1 * k] * 3,
            mark=mujoco.mjtMark.mjMARK_RANDOM, random=0.05 + 0.05 * k, markrgb=[0.5, 0.5, 0.5],
        )
        spec.add_material(name=f"rand_mat_{k}", textures=["", f"rand_tex_{k}"],
                          texrepeat=[2 + k, 2 + k])


def _add_cameras(spec: mujoco.MjSpec) -> None:
    spec.worldbody.add_camera(
        name="front", pos=FRONT_CAMERA_POS_M,
        quat=look_at_quat(FRONT_CAMERA_POS_M, FRONT_CAMERA_TARGET_M), fovy=FRONT_CAMERA_FOVY_DEG,
    )
    hand = spec.body(WRIST_CAMERA_BODY)
    if hand is None:
        raise SceneError(f"arm model has no body {WRIST_CAMERA_BODY!r} for the wrist camera")
    # link6 x is the approach axis; look along it from above the hand, slightly tilted in.
    rot = np.column_stack([[0.0, -1.0, 0.0], [0.2, 0.0, 1.0], [-1.0, 0.0, 0.2]])
    rot /= np.linalg.norm(rot, axis=0)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rot.flatten())
    hand.add_camera(name="wrist", pos=[0.04, 0.0, 0.06], quat=quat, fovy=70.0)


def _add_cubes(spec: mujoco.MjSpec, task: str) -> None:
    cubes = CUBE_SETS[task]
    for k, (name, half, mass) in enumerate(zip(cubes.names, cubes.half_sizes_m, cubes.masses_kg)):
        body = spec.worldbody.add_body(name=name, pos=[0.3, -0.1 + 0.1 * k, half])
        body.add_freejoint(name=f"{name}_joint")
        body.add_geom(
            name=f"{name}_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=[half] * 3, mass=mass,
            rgba=CLEAN_CUBE_RGBA[k], friction=[1.0, 0.01, 0.0001], condim=4,
            solref=list(cubes.solref), solimp=[0.9, 0.95, 0.002, 0.5, 2.0],
        )


def _add_slot_markers(spec: mujoco.MjSpec, task: str) -> None:
    """Flat, collision-free squares on the table marking the sort slots (visual only)."""
    half = np.asarray(CUBE_SETS[task].half_sizes_m)
    for k, (xy, h) in enumerate(zip(sort_slots_xy(half), half)):
        spec.worldbody.add_geom(
            name=f"slot_{k}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[h + SLOT_MARGIN_M] * 2 + [0.0005],
            pos=[xy[0], xy[1], 0.0005], rgba=SLOT_RGBA, contype=0, conaffinity=0,
        )


def _add_distractors(spec: mujoco.MjSpec) -> None:
    shapes = [
        (mujoco.mjtGeom.mjGEOM_CYLINDER, [0.025, 0.04, 0.0]),
        (mujoco.mjtGeom.mjGEOM_BOX, [0.03, 0.02, 0.015]),
        (mujoco.mjtGeom.mjGEOM_SPHERE, [0.025, 0.0, 0.0]),
        (mujoco.mjtGeom.mjGEOM_CAPSULE, [0.015, 0.03, 0.0]),
    ]
    for k in range(N_DISTRACTORS):
        gtype, size = shapes[k % len(shapes)]
        spec.worldbody.add_geom(name=f"distractor_{k}", type=gtype, size=size,
                                pos=[0.6, -0.3 + 0.2 * k, 0.05], rgba=[0.5, 0.5, 0.5, 1.0])


def build_scene_spec(task: str, randomized: bool = False) -> mujoco.MjSpec:
    """Compose the task scene around the arm: table, floor, light, cameras, cubes.

    Args:
        task: ``"stack"`` or ``"sort"``.
        randomized: Add the texture pool and distractor geoms.

    Returns:
        An uncompiled spec (the caller may add more before compiling).
    """
    require_task(task)
    # The arm file is the root of the scene, so its element names (joint1..,
    # act_gripper, tcp) stay exactly as in robots/arx_r5 for every consumer;
    # attaching it under an empty prefix would do the same but warns on stdout.
    spec = mujoco.MjSpec.from_file(str(MJCF_PATH))
    if spec.body("base_link") is None:
        raise SceneError(f"{MJCF_PATH} has no root body 'base_link'")
    for key in list(spec.keys):
        spec.delete(key)  # the arm's keyframe does not cover the cube joints
    spec.modelname = f"meco_{task}{'_randomized' if randomized else ''}"
    spec.option.timestep = PHYSICS_DT_S
    spec.visual.quality.shadowsize = 0
    # Software rendering cost: no multisampling, coarse tessellation of round geoms.
    spec.visual.quality.offsamples = 0
    spec.visual.quality.numslices = 12
    spec.visual.quality.numstacks = 6
    spec.visual.quality.numquads = 1
    spec.visual.global_.offwidth, spec.visual.global_.offheight = OFFSCREEN_SIZE
    # The clip planes scale with the extent (znear 0.01x, zfar 50x); fixed so that the floor's size,
    # which the compiler would count, leaves them and the depth range where they were.
    spec.stat.extent = SCENE_EXTENT_M
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.35, 0.35, 0.35]
    spec.visual.headlight.specular = [0.0, 0.0, 0.0]
    _add_assets(spec, randomized)

    world = spec.worldbody
    # The table top is a plane (box-plane contacts cost half of box-box ones);
    # a visual-only slab below it gives the table its thickness in images.
    world.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_PLANE,
                   size=[TABLE_HALF_SIZE_M[0], TABLE_HALF_SIZE_M[1], 0.05],
                   pos=[*TABLE_CENTER_XY_M, 0.0], rgba=CLEAN_TABLE_RGBA)
    world.add_geom(name="table_slab", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(TABLE_HALF_SIZE_M),
                   pos=[*TABLE_CENTER_XY_M, -TABLE_HALF_SIZE_M[2] - 1e-4], rgba=CLEAN_TABLE_RGBA,
                   contype=0, conaffinity=0)
    # The floor is a flat untextured box: a textured plane cost 0.4 ms of a 1.5 ms 96x96 frame on
    # llvmpipe (benchmarks/bench_env.py), for a background the task never uses.
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_BOX, size=[3.0, 3.0, 0.01],
                   pos=[0.0, 0.0, -0.76], rgba=FLOOR_RGBA, contype=0, conaffinity=0)
    world.add_light(name="key_light", pos=[0.3, -0.3, 1.5], dir=[0.0, 0.2, -1.0],
                    castshadow=False, diffuse=[0.6, 0.6, 0.6], specular=[0.1, 0.1, 0.1])
    _add_cameras(spec)
    _add_cubes(spec, task)
    if task == "sort":
        _add_slot_markers(spec, task)
    if randomized:
        _add_distractors(spec)
    return spec


@dataclass(frozen=True)
class SceneHandles:
    """Ids of the scene elements that envs and randomization touch.

    Attributes:
        cube_bodies: Body ids of the three cubes.
        cube_geoms: Geom ids of the three cubes.
        cube_qpos: First qpos address (7 per cube: xyz + quat) of each cube.
        cube_qvel: First qvel address (6 per cube) of each cube.
        table_geom: Geom id of the table top (a plane at z = 0).
        table_slab_geom: Geom id of the table's visual-only slab.
        distractor_geoms: Geom ids of the distractors (empty when clean).
        texture_materials: Material ids of the randomization texture pool.
        light: Id of the key light.
        front_camera: Camera id of ``front``.
    """

    cube_bodies: tuple[int, ...]
    cube_geoms: tuple[int, ...]
    cube_qpos: tuple[int, ...]
    cube_qvel: tuple[int, ...]
    table_geom: int
    table_slab_geom: int
    distractor_geoms: tuple[int, ...]
    texture_materials: tuple[int, ...]
    light: int
    front_camera: int

    @classmethod
    def from_model(cls, model: mujoco.MjModel, task: str) -> "SceneHandles":
        """Look the elements up by name in a model built by `build_scene_spec`."""
        def oid(kind: mujoco.mjtObj, name: str) -> int:
            return require_id(model, kind, name, SceneError)

        names = CUBE_SETS[require_task(task)].names
        joints = [oid(mujoco.mjtObj.mjOBJ_JOINT, f"{n}_joint") for n in names]
        distractors = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"distractor_{k}")
                       for k in range(N_DISTRACTORS)]
        mats = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, f"rand_mat_{k}")
                for k in range(N_TEXTURES)]
        return cls(
            cube_bodies=tuple(oid(mujoco.mjtObj.mjOBJ_BODY, n) for n in names),
            cube_geoms=tuple(oid(mujoco.mjtObj.mjOBJ_GEOM, f"{n}_geom") for n in names),
            cube_qpos=tuple(int(model.jnt_qposadr[j]) for j in joints),
            cube_qvel=tuple(int(model.jnt_dofadr[j]) for j in joints),
            table_geom=oid(mujoco.mjtObj.mjOBJ_GEOM, "table"),
            table_slab_geom=oid(mujoco.mjtObj.mjOBJ_GEOM, "table_slab"),
            distractor_geoms=tuple(i for i in distractors if i >= 0),
            texture_materials=tuple(i for i in mats if i >= 0),
            light=oid(mujoco.mjtObj.mjOBJ_LIGHT, "key_light"),
            front_camera=oid(mujoco.mjtObj.mjOBJ_CAMERA, "front"),
        )


def _random_rgba(rng: np.random.Generator, lo: float = 0.15, hi: float = 1.0) -> np.ndarray:
    return np.append(rng.uniform(lo, hi, size=3), 1.0)


def _small_rotation_quat(rng: np.random.Generator, std_rad: float) -> np.ndarray:
    """A random rotation (w, x, y, z) with a rotation vector drawn from N(0, std_rad^2 I)."""
    rotvec = rng.normal(0.0, std_rad, size=3)
    angle = float(np.linalg.norm(rotvec))
    quat = np.array([1.0, 0.0, 0.0, 0.0])
    if angle > 0.0:
        mujoco.mju_axisAngle2Quat(quat, rotvec / angle, angle)
    return quat


def _sample_distractor_xy(rng: np.random.Generator) -> np.ndarray:
    """Distractor spots away from every cube start, path and line target."""
    if rng.uniform() < 0.5:
        return np.array([rng.uniform(0.52, 0.6), rng.uniform(-0.35, 0.35)])
    side = rng.choice([-1.0, 1.0])
    return np.array([rng.uniform(0.1, 0.45), side * rng.uniform(0.33, 0.42)])


def randomize_scene(
    model: mujoco.MjModel, handles: SceneHandles, nominal: "NominalScene", rng: np.random.Generator
) -> None:
    """Re-draw the visual randomization of a randomized scene in place.

    Draws table colours, cube tints (each cube keeps its hue), textures, the key light's direction,
    colour and intensity, distractor poses and colours, and a small jitter of
    the front camera pose around its nominal pose.

    Args:
        model: Compiled randomized scene (modified in place).
        handles: Its element ids.
        nominal: Nominal values captured right after compiling.
        rng: Random generator (the env's ``np_random``).
    """
    mats = handles.texture_materials
    if not mats or not handles.distractor_geoms:
        raise SceneError("randomize_scene needs a scene built with randomized=True")
    for g in (*handles.cube_geoms, handles.table_geom):
        model.geom_matid[g] = mats[rng.integers(len(mats))] if rng.uniform() < 0.7 else -1
    model.geom_rgba[handles.table_geom] = _random_rgba(rng)
    for g, rgba in zip(handles.cube_geoms, CLEAN_CUBE_RGBA):
        # Instructions name cubes by colour: tint the clean colour instead of drawing a new hue.
        tint = rng.uniform(*CUBE_TINT_RANGE) * rng.uniform(0.9, 1.1, size=3)
        model.geom_rgba[g] = np.append(np.clip(np.asarray(rgba[:3]) * tint, 0.0, 1.0), 1.0)
    model.geom_matid[handles.table_slab_geom] = model.geom_matid[handles.table_geom]
    model.geom_rgba[handles.table_slab_geom] = model.geom_rgba[handles.table_geom]
    for g in handles.distractor_geoms:
        xy = _sample_distractor_xy(rng)
        model.geom_pos[g] = [xy[0], xy[1], nominal.distractor_z[g]]
        yaw = rng.uniform(-np.pi, np.pi)
        model.geom_quat[g] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        model.geom_rgba[g] = _random_rgba(rng, 0.05, 1.0)
    li = handles.light
    direction = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), -1.0])
    model.light_dir[li] = direction / np.linalg.norm(direction)
    model.light_diffuse[li] = rng.uniform(0.35, 0.8) * rng.uniform(0.8, 1.0, size=3)
    model.light_ambient[li] = rng.uniform(0.0, 0.25, size=3)
    cam = handles.front_camera
    model.cam_pos[cam] = nominal.front_cam_pos + rng.normal(0.0, CAMERA_JITTER_POS_M, size=3)
    jitter = _small_rotation_quat(rng, CAMERA_JITTER_ROT_RAD)
    quat = np.zeros(4)
    mujoco.mju_mulQuat(quat, jitter, nominal.front_cam_quat)
    model.cam_quat[cam] = quat


@dataclass(frozen=True)
class NominalScene:
    """Values of a freshly compiled scene that randomization perturbs around.

    Attributes:
        front_cam_pos: Nominal front camera position (m), (3,).
        front_cam_quat: Nominal front camera orientation (w, x, y, z), (4,).
        distractor_z: Resting centre height (m) of each distractor geom, by geom id.
    """

    front_cam_pos: np.ndarray
    front_cam_quat: np.ndarray
    distractor_z: dict[int, float]

    @classmethod
    def from_model(cls, model: mujoco.MjModel, handles: SceneHandles) -> "NominalScene":
        """Capture the nominal values from a compiled scene."""
        z = {}
        for g in handles.distractor_geoms:
            gtype, size = model.geom_type[g], model.geom_size[g]
            if gtype == mujoco.mjtGeom.mjGEOM_BOX:
                z[g] = float(size[2])
            elif gtype == mujoco.mjtGeom.mjGEOM_SPHERE:
                z[g] = float(size[0])
            else:  # cylinder and capsule stand upright
                z[g] = float(size[1] + (size[0] if gtype == mujoco.mjtGeom.mjGEOM_CAPSULE else 0.0))
        cam = handles.front_camera
        return cls(model.cam_pos[cam].copy(), model.cam_quat[cam].copy(), z)


def build_task_model(
    task: str, randomized: bool = False, rng: np.random.Generator | None = None
) -> mujoco.MjModel:
    """Compile the task scene, randomized with `rng` when `randomized`.

    This is the scene the Gymnasium envs run; the CAN virtual arm uses it to
    simulate the same table, cubes and cameras. Cube start poses are state,
    not model: place them with `meco_envs.probe.SceneProbe(model, task).set_start_state`.

    Args:
        task: ``"stack"`` or ``"sort"``.
        randomized: Build the randomized variant and draw one randomization.
        rng: Generator for the randomization (default: seeded with 0).

    Returns:
        The compiled model (world frame = arm base frame, table top at z = 0).
    """
    model = build_scene_spec(task, randomized).compile()
    if randomized:
        handles = SceneHandles.from_model(model, task)
        nominal = NominalScene.from_model(model, handles)
        randomize_scene(model, handles, nominal, rng if rng is not None else np.random.default_rng(0))
    return model
