"""An emulated hand for kinesthetic teaching in simulation: a PD pull of a link along scripted waypoints.

`ScriptedHand` is an `drivers.virtual_arm.ExternalWrench`: registered with
``VirtualArm.set_external_force("link6", hand)``, it pulls that link's centre of mass toward a
target that moves along a polyline of waypoints at a constant speed, starting at the hand's first
call, then rests on the last waypoint. A rotational damper stands in for the grip of a hand (it
keeps the wrist from swinging freely).
"""

from __future__ import annotations

import numpy as np

from drivers.errors import ConfigError

HAND_BODY = "link6"
"""The link the emulated hand holds."""


class ScriptedHand:
    """PD pull of a body's centre of mass along ``waypoints_m`` (world frame).

    Args:
        waypoints_m: Path (N, 3) m, N >= 2; the first point should be where the body is.
        speed_m_s: Speed of the target along the path (m/s).
        kp_n_per_m: Spring from the body to the target (N/m).
        kd_n_s_per_m: Damping on the velocity error (N s/m).
        max_force_n: Largest force the hand applies (N).
        rot_damping_nm_s: Damping of the body's angular velocity (N m s/rad).
    """

    def __init__(
        self,
        waypoints_m: np.ndarray,
        speed_m_s: float = 0.05,
        kp_n_per_m: float = 400.0,
        kd_n_s_per_m: float = 40.0,
        max_force_n: float = 30.0,
        rot_damping_nm_s: float = 0.2,
    ) -> None:
        points = np.asarray(waypoints_m, dtype=float)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) < 2 or not np.all(np.isfinite(points)):
            raise ConfigError(f"waypoints_m must be finite with shape (N >= 2, 3), got {points.shape}")
        for name, value in (("speed_m_s", speed_m_s), ("max_force_n", max_force_n)):
            if not value > 0:
                raise ConfigError(f"ScriptedHand {name} must be > 0, got {value}")
        if kp_n_per_m < 0 or kd_n_s_per_m < 0 or rot_damping_nm_s < 0:
            raise ConfigError(
                f"ScriptedHand gains must be >= 0, got kp {kp_n_per_m}, kd {kd_n_s_per_m}, rot {rot_damping_nm_s}"
            )
        self.waypoints_m = points
        self.speed_m_s = float(speed_m_s)
        self.kp, self.kd, self.max_force_n = float(kp_n_per_m), float(kd_n_s_per_m), float(max_force_n)
        self.rot_damping = float(rot_damping_nm_s)
        self._arc_m = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
        self._t0_s: float | None = None
        self._last_s: float | None = None

    @property
    def duration_s(self) -> float:
        """Time the target takes from the first waypoint to the last (s)."""
        return float(self._arc_m[-1] / self.speed_m_s)

    @property
    def elapsed_s(self) -> float:
        """Simulation time since the first call (s); 0 before it. Under load the simulation can run behind
        wall-clock time, so this is what tells how far along the path the target went."""
        return 0.0 if self._t0_s is None else self._last_s - self._t0_s

    def target(self, elapsed_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Target position (3,) m and velocity (3,) m/s ``elapsed_s`` after the start."""
        s = float(np.clip(elapsed_s * self.speed_m_s, 0.0, self._arc_m[-1]))
        k = int(np.clip(np.searchsorted(self._arc_m, s, side="right") - 1, 0, len(self._arc_m) - 2))
        segment = self.waypoints_m[k + 1] - self.waypoints_m[k]
        length = float(self._arc_m[k + 1] - self._arc_m[k])
        if length == 0.0:
            return self.waypoints_m[k].copy(), np.zeros(3)
        position = self.waypoints_m[k] + (s - self._arc_m[k]) / length * segment
        moving = 0.0 < elapsed_s * self.speed_m_s < self._arc_m[-1]
        return position, (segment / length * self.speed_m_s if moving else np.zeros(3))

    def __call__(self, time_s: float, position_m: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        """Wrench (6,) on the body: force (N), then a torque (N m) that damps its rotation, world frame.

        Args:
            time_s: Simulation time (s); the path starts at the first call.
            position_m: Body centre of mass (3,) m.
            velocity: Angular (3,) rad/s then linear (3,) m/s velocity of the centre of mass.
        """
        if self._t0_s is None:
            self._t0_s = time_s
        self._last_s = time_s
        goal, goal_velocity = self.target(time_s - self._t0_s)
        force = self.kp * (goal - position_m) + self.kd * (goal_velocity - velocity[3:])
        norm = float(np.linalg.norm(force))
        if norm > self.max_force_n:
            force *= self.max_force_n / norm
        return np.concatenate([force, -self.rot_damping * np.asarray(velocity[:3], dtype=float)])


def distance_to_path(points_m: np.ndarray, waypoints_m: np.ndarray) -> np.ndarray:
    """Distance (N,) m from each point (N, 3) to the polyline ``waypoints_m`` (M, 3)."""
    points = np.asarray(points_m, dtype=float)
    a, b = waypoints_m[:-1], waypoints_m[1:]  # segments (M-1, 3)
    ab = b - a
    denom = np.maximum((ab * ab).sum(axis=1), 1e-12)
    t = np.clip(((points[:, None, :] - a) * ab).sum(axis=2) / denom, 0.0, 1.0)  # (N, M-1)
    nearest = a + t[..., None] * ab
    return np.linalg.norm(points[:, None, :] - nearest, axis=2).min(axis=1)


__all__ = ["HAND_BODY", "ScriptedHand", "distance_to_path"]
