"""Shared test setup: headless rendering must be chosen before mujoco is imported."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
