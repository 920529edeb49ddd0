"""The paper's real-world metrics of closed-loop episodes, their aggregation and their table.

Keys of results.json:
    success_rate     SR, % of episodes with `info["is_success"]` at the end.
    progress_rate    PR, mean final `info["progress"]` (fraction of sub-goals reached), in %.
    corrections      CR, mean final `info["corrections"]` (re-grasps/drops beyond the minimum), count.
    completion_time  CT, mean seconds to success over the successful episodes (None if none).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

METRIC_KEYS = ("success_rate", "progress_rate", "corrections", "completion_time")


@dataclass(frozen=True)
class EpisodeResult:
    """Outcome of one rollout.

    Attributes:
        seed: env seed of the episode.
        success: task solved at the end of the episode.
        progress: fraction of sub-goals reached, in [0, 1].
        corrections: re-grasps/drops beyond the minimum, count.
        completion_time: sim seconds to success, or None if not solved.
        steps: env steps taken.
    """

    seed: int
    success: bool
    progress: float
    corrections: float
    completion_time: float | None
    steps: int


def aggregate(episodes: Sequence[EpisodeResult]) -> dict:
    """Aggregate episodes into the four metrics with means and per-episode values.

    CT is averaged over successful episodes only: an unsolved episode has no completion time.
    """
    if not episodes:
        raise ValueError("episodes: expected at least one EpisodeResult, got none")
    times = [e.completion_time for e in episodes if e.success and e.completion_time is not None]
    per = {
        "success_rate": [100.0 * float(e.success) for e in episodes],
        "progress_rate": [100.0 * float(e.progress) for e in episodes],
        "corrections": [float(e.corrections) for e in episodes],
        "completion_time": [e.completion_time if e.success else None for e in episodes],
    }
    means = {
        "success_rate": float(np.mean(per["success_rate"])),
        "progress_rate": float(np.mean(per["progress_rate"])),
        "corrections": float(np.mean(per["corrections"])),
        "completion_time": float(np.mean(times)) if times else None,
    }
    return {k: {"mean": means[k], "per_episode": per[k]} for k in METRIC_KEYS}


def _cell(value: float | None, digits: int) -> str:
    return "--" if value is None else f"{value:.{digits}f}"


def format_table(rows: dict[str, dict], task: str, max_tests: int = 3) -> str:
    """Markdown table in the layout of the paper's real-world table (SR/PR/CR/CT, tests then Avg).

    Args:
        rows: method name -> results dict (as returned by `aggregate` / stored in results.json).
        task: instruction shown as the section header.
        max_tests: per-episode columns shown before the average (the rest only enter the average).
    """
    n = min(max_tests, min(len(r["success_rate"]["per_episode"]) for r in rows.values()))
    tests = [f"T{i + 1}" for i in range(n)]
    groups = (("SR (%) ↑", "success_rate", 0, 1), ("PR (%) ↑", "progress_rate", 0, 1),
              ("CR (#) ↓", "corrections", 0, 2), ("CT (s) ↓", "completion_time", 2, 2))
    header = ["Method"] + [f"{g[0]} {t}" for g in groups for t in tests + ["Avg"]]
    lines = [f"*{task}*", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, res in rows.items():
        solved = [v > 0 for v in res["success_rate"]["per_episode"]]
        cells = [name]
        for _, key, d_test, d_avg in groups:
            per = res[key]["per_episode"]
            # As in the paper, CR and CT of a failed test are shown as "--".
            hide = key in ("corrections", "completion_time")
            cells += ["--" if hide and not solved[i] else _cell(per[i], d_test) for i in range(n)]
            cells.append(_cell(res[key]["mean"], d_avg))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
