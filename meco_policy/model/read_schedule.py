"""Decayed 4D read edge: gamma_s ~ Bernoulli(p_4d(s)) with a linear decay of p_4d (paper eq. readsample/readprob).

    p_4d(s) = p_start + (p_end - p_start) * s / S_decay   for s < S_decay
    p_4d(s) = p_end                                        for s >= S_decay
"""

from __future__ import annotations

import torch

from meco_policy.errors import ConfigError
from meco_policy.model.configuration_meco import ReadScheduleConfig


def read_prob(step: int, config: ReadScheduleConfig) -> float:
    """Read-edge probability p_4d(s) at optimisation step ``step`` (>= 0)."""
    if step < 0:
        raise ConfigError(f"step: expected >= 0, got {step}")
    if step >= config.decay_steps:
        return config.p_end
    return config.p_start + (config.p_end - config.p_start) * step / config.decay_steps


def sample_read_edge(step: int, config: ReadScheduleConfig, generator: torch.Generator | None = None) -> bool:
    """Draw gamma_s ~ Bernoulli(p_4d(s)) (one draw per optimisation step).

    Probabilities of exactly 0 or 1 are returned without consuming randomness, so a run with the edge always
    off (or on) has the same random stream as one without the 4D expert. Under data parallelism give every
    rank a generator with the same seed so all ranks use the same mask in a step.
    """
    p = read_prob(step, config)
    if p <= 0.0:
        return False
    if p >= 1.0:
        return True
    device = generator.device if generator is not None else None
    return bool(torch.rand((), generator=generator, device=device).item() < p)
