"""The sweep's scheduler: order, the cap on busy jobs, failures and interrupts."""
import pytest

from meco_policy.pipeline.side_by_side import Task, run_side_by_side


class FakeJob:
    """Busy for `polls` checks; records what is busy at once in `log`."""

    def __init__(self, name: str, log: dict, polls: int = 2, ok: bool = True) -> None:
        self.name, self.log, self.polls, self.ok = name, log, polls, ok
        self.stopped = False
        log["started"].append(name)
        log["busy"].add(name)
        log["most"] = max(log["most"], len(log["busy"]))

    @property
    def busy(self) -> bool:
        if self.polls <= 0:
            self.log["busy"].discard(self.name)
            return False
        self.polls -= 1
        return True

    def finish(self) -> bool:
        return self.ok

    def stop(self) -> None:
        self.stopped = True


def _log() -> dict:
    return {"started": [], "busy": set(), "most": 0}


@pytest.mark.parametrize("jobs", [1, 2, 3])
def test_jobs_start_in_order_and_no_more_than_jobs_are_busy(jobs):
    log = _log()
    tasks = [Task(f"t{i}", lambda i=i: FakeJob(f"t{i}", log, polls=1 + i % 3)) for i in range(7)]
    assert run_side_by_side(tasks, jobs, poll_s=0.0, say=lambda _: None) == []
    assert log["started"] == [f"t{i}" for i in range(7)]
    assert log["most"] == jobs and not log["busy"]


def test_failures_are_named_and_the_others_still_run():
    log = _log()
    tasks = [Task("a", lambda: FakeJob("a", log, ok=False)), Task("b", lambda: FakeJob("b", log)),
             Task("c", lambda: FakeJob("c", log, polls=0, ok=False))]  # not busy at all: finished at once
    lines = []
    assert sorted(run_side_by_side(tasks, 2, poll_s=0.0, say=lines.append)) == ["a", "c"]
    assert log["started"] == ["a", "b", "c"] and any("FAILED" in line and ": a " in line for line in lines)


def test_an_error_while_starting_stops_the_busy_jobs():
    log, made = _log(), []

    def start_long():
        made.append(FakeJob("long", log, polls=10 ** 6))
        return made[-1]

    def broken():
        raise RuntimeError("no dataset")

    with pytest.raises(RuntimeError, match="no dataset"):
        run_side_by_side([Task("long", start_long), Task("broken", broken)], 2, poll_s=0.0, say=lambda _: None)
    assert made[0].stopped
