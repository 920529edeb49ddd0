"""ACT-style temporal ensembling: the action for this step, averaged over every live chunk's prediction of it."""

from __future__ import annotations

from collections import deque

import numpy as np


def ensembled_action(chunks: deque[np.ndarray], decay: float) -> np.ndarray:
    """Weighted mean of each chunk's action for the current step, float32 (..., 7).

    Args:
        chunks: Chunks ([B,] H, 7), oldest first, one predicted per step; the newest is for this step's
            observation, so chunk k (from the end) contributes its action k.
        decay: Weights exp(-decay * i), the oldest chunk at i = 0.
    """
    ages = range(len(chunks) - 1, -1, -1)
    preds = np.stack([c[..., age, :] for c, age in zip(chunks, ages)])  # (K, [B,] 7) oldest first
    weights = np.exp(-decay * np.arange(len(preds))).reshape(-1, *([1] * (preds.ndim - 1)))
    return ((weights * preds).sum(0) / weights.sum()).astype(np.float32)
