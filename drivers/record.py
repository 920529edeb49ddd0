"""``python -m drivers.record``: the command name users know, kept; the recorder is `robot_loop.record`.

Like `drivers.run_arm`, an entry point that imports upward; nothing in `drivers` imports it.
"""

import sys

from robot_loop.record import main

if __name__ == "__main__":
    sys.exit(main())
