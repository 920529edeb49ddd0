"""Shared test setup: headless rendering must be chosen before mujoco is imported.

Importing `meco_envs` sets ``MUJOCO_GL`` (its one place); test modules that import mujoco themselves are
collected after this file.
"""
import meco_envs  # noqa: F401
