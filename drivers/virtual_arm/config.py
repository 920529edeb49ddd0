"""Settings and counters of the virtual arm."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, NamedTuple

from drivers.errors import ConfigError
from drivers.motors import DAMIAO_FACTORY_RANGES, MitRanges
from drivers.realtime import check_priority
from robots.arx_r5 import ARM_JOINTS, GRIPPER_MOTOR_ID, GRIPPER_MOTOR_MODEL, GRIPPER_STROKE_M, NUM_ARM_JOINTS


def _default_motor_models() -> Mapping[int, str]:
    models = {spec.motor_id: spec.motor_model for spec in ARM_JOINTS.values()}
    models[GRIPPER_MOTOR_ID] = GRIPPER_MOTOR_MODEL
    return models


@dataclass(frozen=True)
class VirtualArmConfig:
    """Virtual arm settings.

    Attributes:
        interface: python-can interface to join ("virtual" for tests and ``--can sim``).
        channel: Bus channel; must match the driver's.
        task: Task scene to simulate ("stack", "sort"), or None for the bare arm.
        randomized: Build the randomized task scene.
        seed: Seed of the cube start poses and scene randomization.
        physics_dt_s: Physics step (s); None keeps the scene's own. The default 2 ms is the
            driver's control period and small enough for the stiff reflected gripper law
            (the env's task scenes use a coarser step, on which the motor-law gripper is unstable).
        comm_timeout_s: Power-on value of each motor's TIMEOUT register (s, rounded to 50 us); 0 disables
            it. A driver that writes the register changes it (`drivers.arm` does at start-up).
        gripper_rotor_inertia_kg_m2: Output-side inertia of the gripper motor (kg m^2), added to the
            fingers as armature through the transmission. A geared motor's rotor dominates what the
            fingers weigh. Without it, the motor's kd (0.2 N m s/rad, about 650 N s/m at the width)
            would act on a few grams, a time constant far below the physics step.
        initial_qpos_rad: Joint start pose (6,) rad; None = home.
        initial_gripper_width_m: Gripper start opening (m).
        temp_mos_c: Reported MOS temperature (deg C).
        temp_rotor_c: Reported rotor temperature (deg C).
        motor_models: Motor id -> model; its ranges encode the frames.
        model_ranges: Model -> MIT ranges (must match the driver's).
        range_overrides_by_id: Motor id -> ranges replacing the model's.
        ctrl_mode_by_id: Motor id -> power-on CTRL_MODE register (`drivers.damiao.CtrlMode`); MIT otherwise.
            A motor outside MIT mode ignores MIT frames (it neither applies nor answers them).
        ot_value_c: Power-on OT_Value register (deg C). An emulation value: the factory default of a real
            unit was not checked; the maker's table allows [80, 200).
        realtime_priority: SCHED_FIFO priority of the motor/physics thread (1..99), None for normal
            scheduling. Real motors answer from their own firmware; a benchmark that stands the
            virtual arm in for them gives it the driver's priority so that it answers as promptly.
    """

    interface: str = "virtual"
    channel: str = "meco-sim"
    task: str | None = None
    randomized: bool = False
    seed: int = 0
    physics_dt_s: float | None = 0.002
    comm_timeout_s: float = 0.2
    gripper_rotor_inertia_kg_m2: float = 4e-4
    initial_qpos_rad: tuple[float, ...] | None = None
    initial_gripper_width_m: float = GRIPPER_STROKE_M
    temp_mos_c: int = 35
    temp_rotor_c: int = 30
    motor_models: Mapping[int, str] = field(default_factory=_default_motor_models)
    model_ranges: Mapping[str, MitRanges] = field(default_factory=lambda: DAMIAO_FACTORY_RANGES)
    range_overrides_by_id: Mapping[int, MitRanges] | None = None
    ctrl_mode_by_id: Mapping[int, int] | None = None
    ot_value_c: float = 120.0
    realtime_priority: int | None = None

    def __post_init__(self) -> None:
        check_priority(self.realtime_priority, "VirtualArmConfig.realtime_priority")
        if self.physics_dt_s is not None and not 0 < self.physics_dt_s <= 0.01:
            raise ConfigError(f"physics_dt_s must be in (0, 0.01] s, got {self.physics_dt_s}")
        if self.gripper_rotor_inertia_kg_m2 < 0:
            raise ConfigError(f"gripper_rotor_inertia_kg_m2 must be >= 0, got {self.gripper_rotor_inertia_kg_m2}")
        if self.comm_timeout_s < 0:
            raise ConfigError(f"comm_timeout_s must be >= 0 s, got {self.comm_timeout_s}")
        if self.initial_qpos_rad is not None and len(self.initial_qpos_rad) != NUM_ARM_JOINTS:
            raise ConfigError(f"initial_qpos_rad needs {NUM_ARM_JOINTS} values, got {len(self.initial_qpos_rad)}")


class VirtualArmStats(NamedTuple):
    """Counters of the virtual arm."""

    frames_rx: int
    frames_tx: int
    mit_frames: int
    undecodable_frames: int
    physics_steps: int
    catch_up_skips: int
    """Physics steps dropped because the thread fell too far behind wall-clock time."""
    comm_timeouts: int


__all__ = ["VirtualArmConfig", "VirtualArmStats"]
