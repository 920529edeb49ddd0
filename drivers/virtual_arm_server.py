"""The virtual arm as its own process: ``python -m drivers.virtual_arm_server``.

A real arm is a separate device, so the driver's control thread never competes
with the arm's physics for the Python GIL. In one process it does: the
virtual arm's MuJoCo steps and frame handling delay the driver's cycles. This
entry point runs the virtual arm alone in a process on a python-can interface
that crosses processes (``udp_multicast``, which needs ``msgpack``), so timing
measurements see only the driver's own cost.

    python -m drivers.virtual_arm_server --interface udp_multicast --channel 239.74.163.2 [--task stack]

It prints one ``ready`` line once it listens, serves until SIGTERM, SIGINT or
``--seconds``, and prints its counters as one JSON line on exit.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

from drivers.errors import NotConnected
from drivers.virtual_arm import VirtualArm, VirtualArmConfig

DEFAULT_MULTICAST_GROUP = "239.74.163.2"
"""An IPv4 multicast group in the administratively scoped range (stays on this host)."""


def serve(config: VirtualArmConfig, seconds: float | None, ready_stream=sys.stdout) -> dict:
    """Run the virtual arm until a stop signal or `seconds` elapse; return its counters."""
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    with VirtualArm(config) as sim:
        print("ready", flush=True, file=ready_stream)
        stop.wait(timeout=seconds)
        return sim.stats()._asdict()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m drivers.virtual_arm_server", description=__doc__.splitlines()[0])
    parser.add_argument("--interface", default="udp_multicast", help="python-can interface that crosses processes")
    parser.add_argument("--channel", default=DEFAULT_MULTICAST_GROUP)
    parser.add_argument("--task", choices=["stack", "sort"], default=None, help="task scene; default the bare arm")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--seconds", type=float, default=None, help="stop after this long (default: until a signal)")
    args = parser.parse_args(argv)
    config = VirtualArmConfig(interface=args.interface, channel=args.channel, task=args.task, seed=args.seed)
    try:
        stats = serve(config, args.seconds)
    except NotConnected as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(stats), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
