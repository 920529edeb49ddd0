"""Confidence intervals: over seeds, mean and 95% half-width by Student t (the ablation table's ± column); over
episodes, the 95% Wilson interval of one success rate."""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

# Two-sided 95% Student t critical values for 1..30 degrees of freedom.
_T95 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
        2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
        2.045, 2.042)


def mean_ci95(values: Sequence[float]) -> tuple[float, float]:
    """Mean and 95% confidence half-width (Student t; 0 for a single value)."""
    x = np.asarray([v for v in values if v is not None], dtype=np.float64)
    if x.size == 0:
        return float("nan"), float("nan")
    if x.size == 1:
        return float(x[0]), 0.0
    df = x.size - 1
    t = _T95[df - 1] if df <= len(_T95) else 1.960
    return float(x.mean()), float(t * x.std(ddof=1) / math.sqrt(x.size))


def wilson_ci95(successes: int, n: int) -> tuple[float, float]:
    """The 95% Wilson score interval of `successes` out of `n` episodes, in percent."""
    if n <= 0:
        raise ValueError(f"n: expected > 0, got {n}")
    z = 1.959964
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return 100 * (centre - half), 100 * (centre + half)
