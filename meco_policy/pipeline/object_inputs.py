"""The cube features on the state anchor a0: role order, training noise, and where deployment gets them.

The features are in role order (the instructed stack from bottom to top; sort's cubes by size), so the a0
token means the same thing under every instruction, as for the privileged baseline. Training reads the
simulator's features with Gaussian position noise; deployment reads the localiser's (``pixels``) or, as a
diagnostic upper bound, the simulator's (``privileged``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch

from meco_envs.errors import MecoEnvError
from meco_envs.tasks import parse_stack_instruction
from meco_policy.model.configuration_meco import MecoConfig
from meco_policy.model.state_targets import CUBE_FEATURE_DIM, FEATURES_PER_CUBE, WORKSPACE_SCALE_M


def instruction_role_order(instruction: str) -> tuple[int, int, int]:
    """Cube indices in role order: a stack instruction's bottom, middle, top; otherwise (0, 1, 2) (sort)."""
    try:
        return parse_stack_instruction(instruction)
    except MecoEnvError:
        return (0, 1, 2)


def feature_order(instruction: str) -> torch.Tensor:
    """(15,) gather index that puts environment-order cube features into role order."""
    order = instruction_role_order(instruction)
    return torch.tensor([c * FEATURES_PER_CUBE + f for c in order for f in range(FEATURES_PER_CUBE)])


def role_ordered(features: torch.Tensor, instructions: Sequence[str]) -> torch.Tensor:
    """(B, 15) environment-order features -> role order of each row's instruction."""
    index = torch.stack([feature_order(t) for t in instructions]).to(features.device)
    return torch.gather(features, 1, index)


def position_noise_std(sigma_m: float) -> torch.Tensor:
    """(15,) per-feature noise std in feature units: `sigma_m` on x, y, z of each cube, 0 on the yaw terms."""
    per_cube = [sigma_m / s for s in WORKSPACE_SCALE_M] + [0.0] * (FEATURES_PER_CUBE - 3)
    return torch.tensor(per_cube * 3, dtype=torch.float32)


def training_features(targets: torch.Tensor, order: torch.Tensor, noise_std: torch.Tensor) -> torch.Tensor:
    """(B, 15) simulator features, (B, 15) gather index, (15,) std -> noisy role-ordered features."""
    if targets.shape[-1] != CUBE_FEATURE_DIM:
        raise ValueError(f"targets: expected (B, {CUBE_FEATURE_DIM}), got {tuple(targets.shape)}")
    feats = torch.gather(targets, 1, order)
    return feats + torch.randn_like(feats) * noise_std if bool(noise_std.any()) else feats


@dataclass(frozen=True)
class TrainingObjects:
    """What training windows need to put cube features on a0.

    Attributes:
        order: (E, 15) gather index into role order, per cached episode.
        noise_std: (15,) Gaussian noise std per feature (`position_noise_std`).
    """

    order: torch.Tensor
    noise_std: torch.Tensor

    @classmethod
    def for_episodes(cls, instructions: Sequence[str], sigma_m: float) -> "TrainingObjects":
        """From each cached episode's instruction and the position noise (m)."""
        return cls(torch.stack([feature_order(t) for t in instructions]), position_noise_std(sigma_m))


def training_objects(model_cfg: MecoConfig, instructions: Sequence[str], noisy: bool = True) -> TrainingObjects | None:
    """The `TrainingObjects` of a model config (None without the localiser); `noisy=False` for evaluation."""
    if not model_cfg.localiser.enabled:
        return None
    return TrainingObjects.for_episodes(instructions, model_cfg.localiser.position_noise_m if noisy else 0.0)
