"""`ArxR5`, the arm driver, split by job.

- `drivers.arm.driver`: `ArxR5`, the state machine (modes, targets, control thread, start-up and shutdown order).
- `drivers.arm.startup`: register checks and the enable handshake on an open bus.
- `drivers.arm.rules`: the fault rules run on every feedback snapshot, and the start-up refusals.
- `drivers.arm.frames`: the MIT frames of each mode (damping, gravity compensation, tracking, the gripper).
- `drivers.arm.types`: motor ids and names, control modes, the records the driver returns.
"""

from drivers.arm.driver import ArxR5, load_gravity_model
from drivers.arm.types import (
    ALL_MOTOR_IDS,
    JOINT_MOTOR_IDS,
    MOTOR_NAMES,
    ArmState,
    ControlMode,
    GravityModel,
    LoopStats,
)

__all__ = ["ALL_MOTOR_IDS", "ArmState", "ArxR5", "ControlMode", "GravityModel", "JOINT_MOTOR_IDS", "LoopStats",
           "MOTOR_NAMES", "load_gravity_model"]
