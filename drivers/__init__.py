"""CAN driver of the ARX-R5-like arm, its safety layer and a physics-backed virtual arm: the hardware layer.

Layers, bottom up (each only uses the public names of the one below):

- `drivers.damiao`: Damiao MIT-mode frames, pure encode / decode (`encode_mit`, `decode_feedback`).
- `drivers.motors`: per-motor-model MIT field ranges (configuration, overridable per motor id).
- `drivers.bus`: python-can bus, receive thread, latest feedback per motor, health counters.
- `drivers.safety`: the safety rules, one small function or class each.
- `drivers.arm`: `ArxR5`, the arm driver: state machine (`driver`), start-up protocol (`startup`),
  fault rules (`rules`), frame building (`frames`).
- `drivers.virtual_arm`: MuJoCo arm behind emulated motors on a python-can bus (the test bench):
  life cycle (`arm`), physics (`physics`), motor protocol (`motors`), cameras (`camera`), fault
  injection (`faults`).
- `drivers.sim_hand`: an emulated hand that pulls a link of the virtual arm.

None of these imports `meco_envs` or `meco_policy`, except the virtual arm, which takes the env's
scenes through `meco_envs.arm_scene.ArmScene` alone. The loop that joins camera, policy and arm is
`robot_loop`; `drivers.run_arm` and `drivers.record` are only its command names.

Errors derive from `drivers.errors.DriverError`; settings live in `drivers.config`.
"""
