"""What the robot-side commands (`robot_loop.run_arm`, `robot_loop.record`) share on the command line."""

from __future__ import annotations

import argparse
import logging
import math
import sys
from typing import Callable

from drivers.errors import DriverError, SafetyViolation
from meco_envs.errors import MecoEnvError

EXIT_OK = 0
EXIT_ERROR = 2
EXIT_SAFETY_STOP = 3
HZ_RANGE = (2.0, 100.0)
"""--hz bounds: at 1 Hz the 1 s target watchdog damps between two targets; above 100 Hz the loop (render,
observation, policy) cannot keep up (``--hz 1e6`` ran at about 145 Hz with a scripted policy)."""


def bounded_float(lo: float, hi: float, why: str):
    """An argparse type: a finite float > 0 in [lo, hi]; errors name the value, the range and ``why``."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number in [{lo:g}, {hi:g}], got {text!r}") from None
        if not math.isfinite(value) or value <= 0:
            raise argparse.ArgumentTypeError(f"must be a finite number > 0 in [{lo:g}, {hi:g}], got {text}")
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"{value:g} is outside [{lo:g}, {hi:g}]: {why}")
        return value

    return parse


class OneLineErrorParser(argparse.ArgumentParser):
    """Usage errors are one line on stderr (no usage block), exit code 2."""

    def error(self, message: str):
        self.exit(EXIT_ERROR, f"{self.prog}: error: {message}\n")


def run_command(name: str, body: Callable[[], int], scene_context: str = "") -> int:
    """``body()``'s exit code; an expected failure becomes one line on stderr and its exit code.

    Args:
        name: The command's name, first on the line.
        body: Parses, runs and returns the exit code.
        scene_context: Put before a simulated scene's error (`MecoEnvError`).
    """
    try:
        return body()
    except MecoEnvError as exc:
        print(f"{name}: error: {scene_context}{exc}", file=sys.stderr)
        return EXIT_ERROR
    except SafetyViolation as exc:
        print(f"{name}: safety stop: {exc}", file=sys.stderr)
        return EXIT_SAFETY_STOP
    except DriverError as exc:  # ConfigError from parsing among them
        print(f"{name}: error: {exc}", file=sys.stderr)
        return EXIT_ERROR


def configure_logging(verbose: bool) -> None:
    """INFO with ``-v``, else WARNING, as ``LEVEL logger: message``."""
    level = logging.INFO if verbose else logging.WARNING
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")


__all__ = ["EXIT_ERROR", "EXIT_OK", "EXIT_SAFETY_STOP", "HZ_RANGE", "OneLineErrorParser", "bounded_float",
           "configure_logging", "run_command"]
