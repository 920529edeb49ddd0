"""Exceptions of the `robots.arx_r5` package.

Every error raised on purpose by the model, kinematics and IK helpers derives
from `RobotModelError`, so callers can catch the package's failures in one place.
"""

from __future__ import annotations


class RobotModelError(Exception):
    """Root of all errors raised by `robots.arx_r5`."""


class InvalidInputError(RobotModelError, ValueError):
    """An argument has the wrong shape, type or a non-finite value."""


class ModelFileError(RobotModelError):
    """A model file is missing or lacks a joint, frame or site the package needs."""


class IKError(RobotModelError):
    """The IK quadratic program has no solution (for example an infeasible limit set)."""


__all__ = ["IKError", "InvalidInputError", "ModelFileError", "RobotModelError"]
