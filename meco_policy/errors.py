"""Exception hierarchy of :mod:`meco_policy`.

Every error raised on purpose by this package derives from :class:`MecoPolicyError`, so callers can catch the
package's failures in one place without swallowing unrelated bugs.
"""

from __future__ import annotations


class MecoPolicyError(Exception):
    """Root of all errors raised by ``meco_policy``."""


class ConfigError(MecoPolicyError, ValueError):
    """A configuration value, or a combination of values, is invalid."""


class ShapeError(MecoPolicyError, ValueError):
    """A tensor argument has the wrong shape, dtype or device."""


class CheckpointError(MecoPolicyError):
    """A checkpoint file is missing, unreadable or does not match the configuration."""


class TrainingDiverged(MecoPolicyError):
    """The loss or the gradient norm became NaN or infinite; the run stops without checkpointing."""


class SweepRunFailed(MecoPolicyError):
    """A run of a sweep failed, or was stopped before the end of its budget; the same command retries it."""


class TeacherUnavailableError(MecoPolicyError):
    """An optional geometry teacher (its package or its weights) is not installed."""


def expect_shape(name: str, tensor_shape: tuple[int, ...], expected: tuple[int | None, ...]) -> None:
    """Raise :class:`ShapeError` unless ``tensor_shape`` matches ``expected``.

    Args:
        name: Argument name shown in the message.
        tensor_shape: Shape received.
        expected: Expected shape; ``None`` entries match any size.
    """
    ok = len(tensor_shape) == len(expected) and all(
        want is None or want == got for want, got in zip(expected, tensor_shape)
    )
    if not ok:
        shown = "(" + ", ".join("*" if e is None else str(e) for e in expected) + ")"
        raise ShapeError(f"{name}: expected shape {shown}, got {tuple(tensor_shape)}")
