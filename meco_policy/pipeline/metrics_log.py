"""A run's metrics.jsonl: one JSON record per logged step, appended by rank 0 and read by the reports."""
from __future__ import annotations

import json
import warnings
from pathlib import Path

from meco_policy.pipeline.atomic import atomic_write_bytes
from meco_policy.pipeline.checkpoint import CheckpointWarning

METRICS_FILE = "metrics.jsonl"


def _intact_lines(path: Path) -> list[str]:
    """The lines of metrics file `path` that parse as a JSON record with a step; a line torn by a kill
    mid-write (or otherwise damaged) is dropped with a warning."""
    keep, torn = [], 0
    for ln in path.read_text().splitlines():
        try:
            record = json.loads(ln) if ln.strip() else None
        except json.JSONDecodeError:
            record = None
            torn += 1
        if isinstance(record, dict) and isinstance(record.get("step"), int):
            keep.append(ln)
    if torn:
        warnings.warn(f"{path}: dropped {torn} torn line(s)", CheckpointWarning, stacklevel=3)
    return keep


class MetricsLog:
    """Append-only JSONL metrics (rank 0); on resume, lines past the resumed step (and torn lines) are dropped."""

    def __init__(self, path: Path, resume_step: int | None) -> None:
        self.path = path
        if resume_step is not None and path.is_file():
            keep = [ln for ln in _intact_lines(path) if json.loads(ln)["step"] <= resume_step]
            atomic_write_bytes(path, ("\n".join(keep) + "\n" if keep else "").encode())
        elif resume_step is None and path.is_file():
            path.unlink()

    def write(self, record: dict) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(record, sort_keys=True) + "\n")


def read_metrics(path: Path) -> list[dict]:
    """Records of a metrics.jsonl file (empty list if missing)."""
    if not Path(path).is_file():
        return []
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
