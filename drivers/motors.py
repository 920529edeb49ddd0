"""Per-motor-model MIT frame ranges (configuration, not codec constants).

A Damiao motor scales every MIT field between a minimum and a maximum that
must match the motor's own PMAX / VMAX / TMAX registers; the KP and KD ranges
are fixed by the firmware. Two tables are kept here:

- `DAMIAO_FACTORY_RANGES`: the maker's factory defaults per model (used by
  default, because a motor fresh from the factory holds these registers).
- `VENDOR_SDK_RANGES`: the single range set the arm vendor's SDK uses for every
  motor (P +-12.5 rad, V +-45 rad/s, T +-18 N m), for motors re-flashed to it.

`ranges_for_motors` builds the per-motor-id table the codec needs, and accepts
overrides per model or per motor id.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import MappingProxyType
from typing import Mapping

from drivers.errors import ConfigError
from robots.arx_r5 import MOTOR_MODEL_TORQUE_MAX_NM


@dataclass(frozen=True)
class MitRanges:
    """Symmetric/positive fixed-point ranges of one motor's MIT fields.

    Positions span [-p_max_rad, p_max_rad], velocities [-v_max_rad_s, v_max_rad_s],
    torques [-t_max_nm, t_max_nm], stiffness [0, kp_max], damping [0, kd_max].

    Attributes:
        p_max_rad: Position range half-width (rad), the motor's PMAX register.
        v_max_rad_s: Velocity range half-width (rad/s), the VMAX register.
        t_max_nm: Torque range half-width (N m), the TMAX register.
        kp_max: Upper end of the stiffness field (N m/rad).
        kd_max: Upper end of the damping field (N m s/rad).
    """

    p_max_rad: float
    v_max_rad_s: float
    t_max_nm: float
    kp_max: float = 500.0
    kd_max: float = 5.0

    def __post_init__(self) -> None:
        for name in ("p_max_rad", "v_max_rad_s", "t_max_nm", "kp_max", "kd_max"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"MitRanges.{name} must be finite and > 0, got {value!r}")


DAMIAO_FACTORY_RANGES: Mapping[str, MitRanges] = MappingProxyType(
    {
        "DM-J4310": MitRanges(p_max_rad=12.5, v_max_rad_s=30.0, t_max_nm=MOTOR_MODEL_TORQUE_MAX_NM["DM-J4310"]),
        "DM-J4340": MitRanges(p_max_rad=12.5, v_max_rad_s=8.0, t_max_nm=MOTOR_MODEL_TORQUE_MAX_NM["DM-J4340"]),
    }
)
"""Damiao factory-default MIT ranges keyed by motor model."""

VENDOR_SDK_RANGES: MitRanges = MitRanges(p_max_rad=12.5, v_max_rad_s=45.0, t_max_nm=18.0)
"""The one range set the arm vendor's SDK applies to every Damiao motor."""


def ranges_for_motors(
    motor_models: Mapping[int, str],
    model_table: Mapping[str, MitRanges] = DAMIAO_FACTORY_RANGES,
    overrides_by_id: Mapping[int, MitRanges] | None = None,
) -> Mapping[int, MitRanges]:
    """Build the read-only motor id -> MIT ranges table.

    Args:
        motor_models: Motor id -> motor model name (e.g. ``{1: "DM-J4340"}``).
        model_table: Model name -> ranges; defaults to the factory table.
        overrides_by_id: Optional ranges that replace the model's for single ids.

    Returns:
        Read-only mapping motor id -> `MitRanges`.

    Raises:
        ConfigError: A model is missing from the table, or an override names an
            id that is not one of the motors.
    """
    overrides = dict(overrides_by_id or {})
    unknown = sorted(set(overrides) - set(motor_models))
    if unknown:
        raise ConfigError(f"range overrides for unknown motor ids {unknown}; motors are {sorted(motor_models)}")
    table: dict[int, MitRanges] = {}
    for motor_id, model in motor_models.items():
        if motor_id in overrides:
            table[motor_id] = overrides[motor_id]
        elif model in model_table:
            table[motor_id] = model_table[model]
        else:
            raise ConfigError(
                f"no MIT ranges for motor model {model!r} (motor id {motor_id}); known models: {sorted(model_table)}"
            )
    return MappingProxyType(table)


__all__ = ["DAMIAO_FACTORY_RANGES", "MitRanges", "VENDOR_SDK_RANGES", "ranges_for_motors"]
