"""Jobs started in order with at most a given number busy at once: how the ablation sweep shares the machine's
cores between its runs and localisers. It is kept apart from the sweep so any job can test it."""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Protocol


class Job(Protocol):
    """A started piece of work."""

    @property
    def busy(self) -> bool:
        """Whether it still uses its core."""

    def finish(self) -> bool:
        """Collect it once not busy; whether it succeeded."""

    def stop(self) -> None:
        """End it early (on an interrupt), keeping what it saved."""


@dataclass(frozen=True)
class Task:
    """A job to start: `label` names it in the progress lines, `start` starts it."""

    label: str
    start: Callable[[], Job]


def run_side_by_side(tasks: list[Task], jobs: int, poll_s: float = 5.0,
                     say: Callable[[str], None] = lambda line: print(line, flush=True)) -> list[str]:
    """Start `tasks` in order, each once fewer than `jobs` are busy, and wait for them all; returns the labels of
    those that failed. An error while starting one, or an interrupt, stops the busy ones before it propagates."""
    queue, running, failed = list(tasks), [], []
    done, total = 0, len(tasks)
    try:
        while queue or running:
            while queue and len(running) < jobs:
                task = queue.pop(0)
                job = task.start()
                if job.busy:
                    running.append((task, job, time.monotonic()))
                    say(f"[{time.strftime('%H:%M')}] started {task.label}")
                    continue
                done += 1  # nothing to do (already there)
                if not job.finish():
                    failed.append(task.label)
            for entry in list(running):
                task, job, began = entry
                if job.busy:
                    continue
                running.remove(entry)
                done += 1
                ok = job.finish()
                if not ok:
                    failed.append(task.label)
                say(f"[{time.strftime('%H:%M')}] {'done' if ok else 'FAILED'} ({done}/{total}): {task.label} "
                    f"after {(time.monotonic() - began) / 60:.1f} min")
            if running and (len(running) >= jobs or not queue):
                time.sleep(poll_s)
    finally:
        for _, job, _ in running:
            job.stop()
    return failed
