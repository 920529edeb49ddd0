"""Virtual ARX-R5: MuJoCo physics behind seven emulated Damiao motors on a python-can bus, the driver's test bench.

It joins a python-can bus (the ``virtual`` interface by default) as the seven motors (six joints +
gripper) and behaves as they do: it answers every request and MIT frame with a feedback frame in
the real encoding, applies each motor's MIT law ``tau = kp (p - q) + kd (v - dq) + t_ff``
(torque-limited) at every physics step, and cuts a motor's output after its communication timeout.
It runs the env's task scene, or the bare arm, with real gravity, renders the scene's cameras (so a
policy can see through ``run_arm --can sim``), lets tests inject faults, and applies external
wrenches to links (an emulated hand for kinesthetic-teaching tests).

- `drivers.virtual_arm.arm`: `VirtualArm`, life cycle, the motor/physics thread, state for tests.
- `drivers.virtual_arm.physics`: the scene's model as the motors drive it, and their readings.
- `drivers.virtual_arm.motors`: the motors' protocol (registers, special commands, MIT, feedback).
- `drivers.virtual_arm.camera`: renders and camera parameters of the running scene.
- `drivers.virtual_arm.faults`: fault injection, and `SendFailingBus` for driver-side send errors.
- `drivers.virtual_arm.config`: `VirtualArmConfig`, `VirtualArmStats`.

The env's scene comes through one interface, `meco_envs.arm_scene.ArmScene`.
"""

# First, before any submodule imports mujoco: importing meco_envs picks offscreen rendering (MUJOCO_GL),
# which mujoco reads once, as it loads.
import meco_envs  # noqa: F401

from drivers.virtual_arm.arm import VirtualArm
from drivers.virtual_arm.config import VirtualArmConfig, VirtualArmStats
from drivers.virtual_arm.faults import SendFailingBus
from drivers.virtual_arm.physics import GRIPPER_RAD_PER_M, ExternalWrench

__all__ = [
    "ExternalWrench",
    "GRIPPER_RAD_PER_M",
    "SendFailingBus",
    "VirtualArm",
    "VirtualArmConfig",
    "VirtualArmStats",
]
