"""benchmarks/localiser_vs_closed_loop.py: rank correlation, same-seed pair agreement, and what it reads."""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from _benchmark_script import load_benchmark

lvc = load_benchmark("localiser_vs_closed_loop")


def test_spearman_follows_rank_order_and_averages_ties():
    assert lvc.spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert lvc.spearman([1, 2, 3, 4], [9, 7, 5, 1]) == pytest.approx(-1.0)
    assert lvc.spearman([5, 1, 5], [3, 1, 2]) == pytest.approx(3 ** 0.5 / 2)  # x's ties share rank 2.5
    assert math.isnan(lvc.spearman([1, 1, 1], [1, 2, 3]))
    with pytest.raises(ValueError):
        lvc.spearman([1, 2], [1, 2, 3])


def _run(root: Path, name: str, variant: str, seed: int, sr: float, sr_exact: float, confused: float) -> str:
    run = root / name
    for folder, source, rate in (("Env-v0", "pixels", sr), ("Env-v0-priv", "privileged", sr_exact)):
        (run / "eval" / folder).mkdir(parents=True)
        (run / "eval" / folder / "results.json").write_text(json.dumps(
            {"env": "Env-v0", "config": {"object_source": source}, "success_rate": {"mean": rate}}))
    (run / "train_config.json").write_text(json.dumps({"env": "Env-v0", "variant": variant, "seed": seed}))
    classes = [{"class": c, "mean": 3.0, "p90": 6.0} for c in ("all", "carried")]
    errors = root / f"{name}.json"
    errors.write_text(json.dumps({"each frame": classes, "each frame confused": {"episodes": confused}}))
    return f"{run}={errors}"


def test_pairs_are_ordered_by_the_measure_and_the_gap_is_exact_minus_pixels(tmp_path, capsys):
    args = [_run(tmp_path, "m0", "meco", 0, 94, 94, 0.01), _run(tmp_path, "f0", "fastwam", 0, 88, 94, 0.10),
            _run(tmp_path, "m1", "meco", 1, 86, 96, 0.18), _run(tmp_path, "f1", "fastwam", 1, 90, 98, 0.05),
            _run(tmp_path, "m2", "meco", 2, 80, 90, 0.02), _run(tmp_path, "f2", "fastwam", 2, 92, 96, 0.20)]
    lvc.main(args)
    rows = [lvc.load_row(Path(a.split("=")[0]), Path(a.split("=")[1])) for a in args]
    assert [r["gap"] for r in rows] == [0, 6, 10, 8, 10, 4]
    # seeds 0 and 1: the less-confused localiser is the higher-SR run's; seed 2: the other way round
    assert lvc.pair_agreement(rows, "confused episodes %") == (2, 3)
    assert lvc.pair_agreement(rows, "mean mm") == (0, 0)  # equal means order no pair
    assert "| confused episodes % |" in capsys.readouterr().out


def test_a_run_without_its_exact_pose_evaluation_is_named(tmp_path):
    arg = _run(tmp_path, "m0", "meco", 0, 94, 94, 0.01)
    (tmp_path / "m0" / "eval" / "Env-v0-priv" / "results.json").unlink()
    with pytest.raises(FileNotFoundError, match="on the exact cube poses on Env-v0"):
        lvc.main([arg])
    with pytest.raises(SystemExit):
        lvc.main(["no-equals-sign"])
