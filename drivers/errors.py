"""Exceptions of the `drivers` package, rooted at `DriverError`.

Every error the driver raises on purpose derives from `DriverError`, so a
caller (for example `python -m drivers.run_arm`) can catch the whole family
and print one clear line instead of a traceback.
"""

from __future__ import annotations


class DriverError(Exception):
    """Root of every error raised on purpose by `drivers`."""


class ConfigError(DriverError):
    """A configuration value is missing, out of range or inconsistent."""


class CodecError(DriverError):
    """A CAN frame cannot be encoded or decoded (bad length, id, field value)."""


class BusError(DriverError):
    """The CAN bus failed: a send error, bus-off, or the interface went away."""


class NotConnected(DriverError):
    """The CAN interface cannot be opened, or motors do not answer."""


class RegisterError(DriverError):
    """A motor register read or write got no answer, or an answer that disagrees with the request."""


class StaleFeedback(DriverError):
    """Motor feedback is older than the allowed age."""


class SafetyViolation(DriverError):
    """A safety rule refused an action or stopped the arm (the arm is left damping)."""


class StartupError(SafetyViolation):
    """The arm refused to start (bad feedback, motor error, pose far from command)."""


class TargetError(DriverError, ValueError):
    """A joint or gripper target has the wrong shape or type."""


class SourceError(DriverError):
    """A policy, trajectory or camera source for `run_arm` is missing or invalid."""


class RecordError(DriverError):
    """A recorded episode cannot be saved (too short), or the dataset folder does not fit the session."""


__all__ = [
    "BusError",
    "CodecError",
    "ConfigError",
    "DriverError",
    "NotConnected",
    "RecordError",
    "RegisterError",
    "SafetyViolation",
    "SourceError",
    "StaleFeedback",
    "StartupError",
    "TargetError",
]
