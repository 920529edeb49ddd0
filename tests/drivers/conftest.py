"""Fixtures of the driver tests (defined in `_driver_helpers`)."""

from _driver_helpers import arm, channel, gravity_model, limits, sim  # noqa: F401
