"""benchmarks/pixel_targets.py: the targets table pairs seeds for meco - fastwam and skips runs without results."""
from __future__ import annotations

import importlib.util
from pathlib import Path

_SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "pixel_targets.py"
_spec = importlib.util.spec_from_file_location("pixel_targets", _SCRIPT)
targets = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(targets)


def _row(variant: str, seed: int, sr: float | None) -> dict:
    row = {"env": "MecoStackCubes-v0", "variant": variant, "seed": seed, "wall_min": 50.0}
    if sr is not None:
        row.update(success_rate=sr, progress_rate=sr)
    return row


def test_difference_is_over_paired_seeds_only():
    rows = [_row("meco", 0, 80), _row("meco", 1, 90), _row("meco", 2, 100),
            _row("fastwam", 0, 70), _row("fastwam", 1, 86), _row("fastwam", 2, None)]  # seed 2 failed
    table = targets.targets_table(rows)
    assert "| MecoStackCubes-v0 | meco | 3 | 80, 90, 100 | 90.0 ± 24.8 |" in table
    assert "| MecoStackCubes-v0 | fastwam | 2 | 70, 86 |" in table
    assert "meco - fastwam = +7.0 ± 38.1 SR points over 2 paired seeds" in table
