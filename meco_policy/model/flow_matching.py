"""Continuous flow matching of the base WAM (paper eq. interpolation/fm).

    y_r = (1 - r) y + r eps,      target velocity u* = eps - y,      L_FM = E || u_theta(y_r, r, ...) - (eps - y) ||^2

r = 0 is clean data, r = 1 pure noise. Training times come from a grid of ``num_train_timesteps`` values pushed
towards high noise by the shift sigma(t) = shift t / (1 + (shift - 1) t); the network sees the timestep
r * num_train_timesteps. Inference integrates dy/dr = u from r = 1 to 0 with N Euler steps on the same shift.
"""

from __future__ import annotations

import torch

from meco_policy.model.configuration_meco import FlowMatchingConfig


def shift_time(t: torch.Tensor, shift: float) -> torch.Tensor:
    """Shifted flow time sigma(t) = shift t / (1 + (shift - 1) t); maps [0, 1] onto [0, 1]."""
    return shift * t / (1.0 + (shift - 1.0) * t)


class FlowMatching:
    """Noise schedule, training targets and Euler sampler.

    Args:
        config: Number of train timesteps, shift and default inference steps.
        shift: Time shift to use instead of ``config.shift`` (the action flow's ``action_shift``).
    """

    def __init__(self, config: FlowMatchingConfig, shift: float | None = None) -> None:
        self.config = config
        self.shift = config.shift if shift is None else float(shift)
        grid = torch.arange(1, config.num_train_timesteps + 1, dtype=torch.float64) / config.num_train_timesteps
        self.train_sigmas = shift_time(grid, self.shift).to(torch.float32)  # (num_train_timesteps,) in (0, 1]

    def sample_times(self, batch: int, device: torch.device, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw one flow time r per sample from the shifted training grid.

        Returns:
            (B,) float32 r in (0, 1].
        """
        source = generator.device if generator is not None else torch.device("cpu")
        index = torch.randint(0, self.config.num_train_timesteps, (batch,), generator=generator, device=source)
        return self.train_sigmas.to(source)[index].to(device)

    def timesteps(self, r: torch.Tensor) -> torch.Tensor:
        """Network time input r * num_train_timesteps."""
        return r * self.config.num_train_timesteps

    @staticmethod
    def interpolate(clean: torch.Tensor, noise: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        """y_r = (1 - r) y + r eps, with r (B,) broadcast over the trailing axes."""
        r = r.view(-1, *([1] * (clean.dim() - 1)))
        return (1.0 - r) * clean + r * noise

    @staticmethod
    def target(clean: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Velocity target eps - y."""
        return noise - clean

    def inference_sigmas(self, num_steps: int | None = None, device: torch.device | None = None) -> torch.Tensor:
        """Times r_0 = 1 > r_1 > ... > r_N = 0 of an N-step Euler solve (shifted like training).

        Returns:
            (N + 1,) float32.
        """
        n = self.config.num_inference_steps if num_steps is None else num_steps
        grid = torch.linspace(1.0, 0.0, n + 1, dtype=torch.float64)
        return shift_time(grid, self.shift).to(dtype=torch.float32, device=device)

    @staticmethod
    def euler_step(y: torch.Tensor, velocity: torch.Tensor, r: float, r_next: float) -> torch.Tensor:
        """y_{r_next} = y_r + (r_next - r) u."""
        return y + (r_next - r) * velocity


def flow_matching_loss(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error over every element (batch, tokens, features) of the future slots."""
    return torch.mean((prediction - target) ** 2)


def noise_like(x: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """Standard normal noise shaped like `x`, on its device and dtype, drawn from `generator` (any device)."""
    if generator is None or generator.device == x.device:
        return torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
    return torch.randn(x.shape, generator=generator, device=generator.device, dtype=x.dtype).to(x.device)

