"""Mean/std normalisation of robot state and actions, stored with every checkpoint.

The flow-matching heads denoise from unit Gaussian noise, so actions and state are mapped to roughly
zero mean and unit variance per dimension. Dimensions that barely move in the demonstrations (a
gripper that is never opened, say) get a floor on their std so they are not blown up to noise.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np
import torch

from meco_policy.errors import CheckpointError

ArrayLike = np.ndarray | torch.Tensor

# Std floor per unit: 1e-3 rad (0.06 deg) for joints and 1e-4 m for the gripper width would both be
# below sensor noise; one floor of 1e-3 in raw units keeps near-constant dims harmless.
STD_FLOOR = 1e-3


@dataclass(frozen=True)
class FeatureStats:
    """Per-dimension statistics of one feature.

    Attributes:
        mean: (D,) mean in raw units (rad for joints, m for the gripper width).
        std: (D,) standard deviation in raw units, already floored at `STD_FLOOR`.
    """

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, values: np.ndarray) -> "FeatureStats":
        """Fit statistics to samples.

        Args:
            values: (N, D) raw samples, N >= 1.
        """
        values = np.asarray(values, dtype=np.float64)
        if values.ndim != 2 or values.shape[0] < 1:
            raise ValueError(f"values: expected shape (N>=1, D), got {values.shape}")
        if not np.all(np.isfinite(values)):
            raise ValueError("values: contains non-finite entries")
        std = np.maximum(values.std(axis=0), STD_FLOOR)
        return cls(mean=values.mean(axis=0).astype(np.float32), std=std.astype(np.float32))

    def to_dict(self) -> dict:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, data: Mapping) -> "FeatureStats":
        mean = np.asarray(data["mean"], dtype=np.float32)
        std = np.asarray(data["std"], dtype=np.float32)
        if mean.shape != std.shape or mean.ndim != 1:
            raise CheckpointError(f"normalisation stats: mean {mean.shape} and std {std.shape} must be equal 1-D")
        if not (np.all(np.isfinite(mean)) and np.all(std > 0)):
            raise CheckpointError("normalisation stats: non-finite mean or non-positive std")
        return cls(mean=mean, std=std)


def _as_like(stat: np.ndarray, x: ArrayLike) -> ArrayLike:
    if isinstance(x, torch.Tensor):
        return torch.as_tensor(stat, dtype=x.dtype, device=x.device)
    return stat.astype(np.asarray(x).dtype if np.asarray(x).dtype.kind == "f" else np.float32)


class Normalizer:
    """Maps state and action between raw units and normalised units.

    Works on numpy arrays and torch tensors of shape (..., D); the last axis is the feature axis.
    """

    def __init__(self, state: FeatureStats, action: FeatureStats) -> None:
        if state.mean.shape != action.mean.shape:
            raise ValueError(f"state dims {state.mean.shape} and action dims {action.mean.shape} must match")
        self.state = state
        self.action = action

    @classmethod
    def fit(cls, states: np.ndarray, actions: np.ndarray) -> "Normalizer":
        """Fit from raw (N, D) state and (M, D) action samples."""
        return cls(FeatureStats.fit(states), FeatureStats.fit(actions))

    @staticmethod
    def _check(x: ArrayLike, stats: FeatureStats, name: str) -> None:
        if x.shape[-1] != stats.mean.shape[0]:
            raise ValueError(f"{name}: expected last dim {stats.mean.shape[0]}, got shape {tuple(x.shape)}")

    def normalize_state(self, x: ArrayLike) -> ArrayLike:
        self._check(x, self.state, "state")
        return (x - _as_like(self.state.mean, x)) / _as_like(self.state.std, x)

    def normalize_action(self, x: ArrayLike) -> ArrayLike:
        self._check(x, self.action, "action")
        return (x - _as_like(self.action.mean, x)) / _as_like(self.action.std, x)

    def unnormalize_action(self, x: ArrayLike) -> ArrayLike:
        self._check(x, self.action, "action")
        return x * _as_like(self.action.std, x) + _as_like(self.action.mean, x)

    def to_dict(self) -> dict:
        return {"kind": "mean_std", "state": self.state.to_dict(), "action": self.action.to_dict()}

    @classmethod
    def from_dict(cls, data: Mapping) -> "Normalizer":
        if data.get("kind") != "mean_std" or "state" not in data or "action" not in data:
            raise CheckpointError(f"normalisation stats: expected kind 'mean_std' with state/action, got keys {sorted(data)}")
        return cls(FeatureStats.from_dict(data["state"]), FeatureStats.from_dict(data["action"]))
