"""benchmarks/localiser_errors.py: each (frame, cube) lands in the class its simulator state says."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

_SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "localiser_errors.py"
_spec = importlib.util.spec_from_file_location("localiser_errors", _SCRIPT)
localiser_errors = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(localiser_errors)

EDGE = 0.044


def _state(positions: list[tuple[float, float, float]]) -> np.ndarray:
    s = np.zeros((1, 3, 8), dtype=np.float32)
    s[0, :, :3] = positions
    s[0, :, 3] = 1.0  # identity orientation
    s[0, :, 7] = EDGE
    return s.reshape(1, 24)


def _names(state: np.ndarray) -> list[str]:
    return [localiser_errors.CLASSES[k] for k in localiser_errors.cube_classes(state)[0]]


def test_resting_cubes_on_the_table_and_on_a_cube():
    h = EDGE / 2
    assert _names(_state([(0.3, 0.0, h), (0.3, 0.1, h), (0.3, 0.1, 3 * h)])) == ["on table", "on table", "on a cube"]


def test_a_carried_cube_marks_the_resting_cube_below_it_only():
    h = EDGE / 2
    state = _state([(0.3, 0.0, h), (0.3, 0.01, 3 * h + 0.02), (0.3, 0.15, h)])
    assert _names(state) == ["under the carried cube", "carried", "on table"]


def test_a_cube_lifted_beside_a_resting_cube_does_not_mark_it():
    h = EDGE / 2
    state = _state([(0.3, 0.0, h), (0.3, 0.06, h + 0.05), (0.3, 0.15, h)])
    assert _names(state) == ["on table", "carried", "on table"]


def test_summary_rows_split_the_errors_by_class():
    err = np.array([[1.0, 2.0, 9.0]])
    cls = np.array([[0, 0, 3]])
    rows = {r["class"]: r for r in localiser_errors.summarise(err, cls)}
    assert rows["on table"]["mean"] == 1.5 and rows["carried"]["mean"] == 9.0
    assert rows["on a cube"]["samples"] == 0 and "mean" not in rows["on a cube"]
    assert rows["all"]["samples"] == 3
