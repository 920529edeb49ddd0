"""Fixtures of the driver tests (defined in `_driver_helpers`)."""

from _driver_helpers import arm, channel, fast_timeout_sim, gravity_model, limits, raw_bus, sim  # noqa: F401
