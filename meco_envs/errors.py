"""Exceptions of the `meco_envs` package, rooted at `MecoEnvError`."""

from __future__ import annotations


class MecoEnvError(Exception):
    """Root of every error raised on purpose by `meco_envs`."""


class SceneError(MecoEnvError):
    """The task scene cannot be built (bad task name, missing arm model element)."""


class DatasetError(MecoEnvError):
    """A demonstration dataset is missing, malformed or inconsistent."""


class ExpertError(MecoEnvError):
    """A scripted expert cannot act (unknown task, IK failure it cannot recover from)."""


class CollectError(MecoEnvError):
    """Demonstration collection could not produce the requested dataset."""


__all__ = ["CollectError", "DatasetError", "ExpertError", "MecoEnvError", "SceneError"]
