"""The robot-side loops, above the hardware layer, the env and the policy.

- `robot_loop.session`: bring-up shared by both loops (virtual arm or CAN bus, camera, started driver).
- `robot_loop.run_arm`: camera + arm state -> the env's observation dict -> policy -> joint targets
  (``python -m drivers.run_arm``).
- `robot_loop.record`: kinesthetic teaching into the env's episode format (``python -m drivers.record``).
- `robot_loop.cli`: exit codes and argument types both commands share.

It imports `drivers`, `meco_envs` and (for a trained policy) `meco_policy`; none of them imports it.
"""
