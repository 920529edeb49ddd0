"""``python -m drivers.run_arm``: the command name users know, kept; the loop is `robot_loop.run_arm`.

This entry point is the one place in `drivers` that imports upward (policy, env, camera). Nothing in
`drivers` imports it, so the hardware layer itself stays free of `meco_envs` and `meco_policy`.
"""

import sys

from robot_loop.run_arm import main

if __name__ == "__main__":
    sys.exit(main())
