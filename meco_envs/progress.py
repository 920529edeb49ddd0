"""How often progress bars redraw: often on a terminal, every 30 s into a log file."""
from __future__ import annotations

import sys

LOG_FILE_INTERVAL_S = 30.0
"""A bar redrawn every 0.1 s into a log file is megabytes of one line."""


def refresh_interval() -> float:
    """tqdm's `mininterval` (s) for a bar on stderr: 0.1 on a terminal, `LOG_FILE_INTERVAL_S` otherwise."""
    return 0.1 if sys.stderr.isatty() else LOG_FILE_INTERVAL_S
