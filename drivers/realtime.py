"""Real-time scheduling of the driver's threads: Linux SCHED_FIFO, best effort.

A 500 Hz loop on a general-purpose kernel is late whenever the scheduler
gives its core to another process for a few milliseconds. Running the
control and receive threads under SCHED_FIFO puts them ahead of every normal
process. It needs root, CAP_SYS_NICE or an RLIMIT_RTPRIO of at least the
priority (``@realtime - rtprio 99`` in ``/etc/security/limits.conf``);
without it the thread keeps its normal policy and one warning says so.
"""

from __future__ import annotations

import logging
import os
import threading

from drivers.errors import ConfigError

LOG = logging.getLogger(__name__)

FIFO_PRIORITY_RANGE: tuple[int, int] = (1, 99)
"""Priorities Linux accepts for SCHED_FIFO."""

_warned: set[str] = set()
_warn_lock = threading.Lock()


def check_priority(priority: int | None, name: str) -> None:
    """Raise `ConfigError` unless ``priority`` is None or a SCHED_FIFO priority."""
    if priority is None:
        return
    lo, hi = FIFO_PRIORITY_RANGE
    if isinstance(priority, bool) or not isinstance(priority, int) or not lo <= priority <= hi:
        raise ConfigError(f"{name} must be None or an int in {lo}..{hi} (SCHED_FIFO), got {priority!r}")


def promote_current_thread(priority: int | None, role: str) -> bool:
    """Run the calling thread under SCHED_FIFO at ``priority`` (None: leave it as it is).

    Call it from the thread itself: threads it starts afterwards inherit the policy.

    Returns:
        True if the thread now runs under SCHED_FIFO at ``priority``.
    """
    if priority is None:
        return False
    check_priority(priority, f"{role} priority")
    if not hasattr(os, "sched_setscheduler"):
        _warn_once(role, f"{role} thread: this platform has no SCHED_FIFO; it runs at normal priority")
        return False
    try:
        # pid 0 is the calling thread on Linux, not the whole process.
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        _warn_once(
            role,
            f"{role} thread: SCHED_FIFO priority {priority} refused ({exc.strerror or exc}); it runs at normal "
            "priority and its timing suffers under load. Grant CAP_SYS_NICE or an rtprio limit, or set the "
            "priority to None to silence this.",
        )
        return False
    LOG.info("%s thread runs under SCHED_FIFO priority %d", role, priority)
    return True


def thread_policy(thread: threading.Thread | None) -> str:
    """Scheduling policy of a running thread, e.g. "SCHED_FIFO 50" or "SCHED_OTHER" ("not running" if not)."""
    tid = getattr(thread, "native_id", None)
    if thread is None or tid is None or not thread.is_alive():
        return "not running"
    if not hasattr(os, "sched_getscheduler"):
        return "unknown"
    try:
        policy = os.sched_getscheduler(tid)
        priority = os.sched_getparam(tid).sched_priority
    except OSError:
        return "unknown"
    names = {os.SCHED_OTHER: "SCHED_OTHER", os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_RR: "SCHED_RR"}
    name = names.get(policy, f"policy {policy}")
    return f"{name} {priority}" if priority else name


def _warn_once(role: str, message: str) -> None:
    with _warn_lock:
        if role in _warned:
            return
        _warned.add(role)
    LOG.warning(message)


__all__ = ["FIFO_PRIORITY_RANGE", "check_priority", "promote_current_thread", "thread_policy"]
