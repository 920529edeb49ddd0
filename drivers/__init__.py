"""CAN driver of the ARX-R5-like arm, its safety layer and a physics-backed virtual arm.

Layers, bottom up (each only uses the public names of the one below):

- `drivers.damiao`: Damiao MIT-mode frames, pure encode / decode (`encode_mit`, `decode_feedback`).
- `drivers.motors`: per-motor-model MIT field ranges (configuration, overridable per motor id).
- `drivers.bus`: python-can bus, receive thread, latest feedback per motor, health counters.
- `drivers.safety`: the safety rules, one small function or class each.
- `drivers.arm`: `ArxR5`, the arm driver (start-up, 500 Hz control thread, shutdown).
- `drivers.virtual_arm`: MuJoCo arm behind emulated motors on a python-can bus (the test bench).
- `drivers.run_arm`: ``python -m drivers.run_arm``, a policy on the arm over CAN.

Errors derive from `drivers.errors.DriverError`; settings live in `drivers.config`.
"""
