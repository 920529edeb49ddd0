"""benchmarks/paired_eval.py: layouts matched by seed, discordant counts, the exact McNemar p-value."""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from _benchmark_script import load_benchmark

pe = load_benchmark("paired_eval")


def _results(path: Path, successes: dict[int, bool]) -> Path:
    path.mkdir(parents=True)
    episodes = [{"seed": s, "success": ok, "progress": 1.0 if ok else 0.0} for s, ok in successes.items()]
    (path / "results.json").write_text(json.dumps({"episodes": episodes}))
    return path


def test_exact_mcnemar_matches_hand_binomials():
    assert pe.mcnemar_exact(0, 0) == 1.0
    assert pe.mcnemar_exact(3, 3) == pytest.approx(1.0)
    assert pe.mcnemar_exact(5, 0) == pytest.approx(2 / 32)  # both tails of 5 coin flips all one way
    assert pe.mcnemar_exact(12, 3) == pytest.approx(2 * sum(math.comb(15, k) for k in range(4)) / 2 ** 15)
    with pytest.raises(ValueError):
        pe.mcnemar_exact(-1, 2)


def test_pairs_match_by_seed_and_pool(tmp_path, capsys):
    a = _results(tmp_path / "a", {100: True, 101: True, 102: False, 103: True, 999: True})
    b = _results(tmp_path / "b", {103: False, 102: True, 101: True, 100: False})  # other order, no seed 999
    [r] = pe.main([str(a), str(b / "results.json")])
    assert (r.layouts, r.success_a, r.success_b, r.only_a, r.only_b) == (4, 3, 2, 2, 1)
    assert r.p_value == pytest.approx(1.0)
    assert "only A 2, only B 1" in capsys.readouterr().out

    c = _results(tmp_path / "c", {200: True, 201: True, 202: True})
    d = _results(tmp_path / "d", {200: False, 201: False, 202: False})
    [pooled] = pe.main(["--pool", str(a), str(b), str(c), str(d)])
    assert (pooled.layouts, pooled.only_a, pooled.only_b) == (7, 5, 1)
    assert pooled.p_value == pytest.approx(pe.mcnemar_exact(5, 1))


def test_bad_input_is_a_clear_error(tmp_path):
    a = _results(tmp_path / "a", {1: True})
    with pytest.raises(FileNotFoundError, match="no results.json"):
        pe.load_successes(tmp_path / "missing")
    (tmp_path / "bad.json").write_text('{"episodes": [{"seed": 1}]}')
    with pytest.raises(ValueError, match="not an evaluation results file"):
        pe.load_successes(tmp_path / "bad.json")
    other = _results(tmp_path / "other", {2: True})
    with pytest.raises(ValueError, match="shares no evaluation seed"):
        pe.main([str(a), str(other)])
    with pytest.raises(SystemExit):
        pe.main([str(a)])  # not a pair
