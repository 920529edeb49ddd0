"""The deployed action sampler as one traced TorchScript graph.

At the tiny preset a chunk is about a thousand small tensor ops (prefill, then N Euler steps through every
layer), and on a CPU most of the eager time is Python dispatch between them, not arithmetic. Tracing the
whole chunk (`DeployedMecoWAM.prefill` plus the cached Euler solve) into one frozen TorchScript graph runs
the same ops without the interpreter in between.

A trace fixes the input shapes (batch size), the number of Euler steps, dtype and device, so one graph is
built per combination, on first use (a few seconds at the tiny preset). The initial noise is an input, so sampling
stays controlled by the caller's generator. Frozen graphs copy the weights: build the sampler after the
weights are loaded.

TorchScript is deprecated in favour of `torch.compile`. Here `torch.compile` did not lower the latency (it
took 96 s to compile and left the per-op dispatch in place), while the trace is built in seconds.
"""
from __future__ import annotations

import warnings

import torch
from torch import nn

from meco_policy.model.deployed import DeployedMecoWAM
from meco_policy.model.flow_matching import noise_like


class _ChunkGraph(nn.Module):
    """(frame tokens, state, instruction ids, noise) -> normalised action chunk, for fixed Euler times."""

    def __init__(self, deployed: DeployedMecoWAM, sigmas: list[float]) -> None:
        super().__init__()
        self.deployed, self.sigmas = deployed, sigmas

    def forward(self, frame_tokens: torch.Tensor, state: torch.Tensor, instruction_ids: torch.Tensor,
                noise: torch.Tensor) -> torch.Tensor:
        cache = self.deployed.prefill(frame_tokens, state, instruction_ids)
        return self.deployed.cached_action_solve(cache, noise, self.sigmas)


class TracedActionSampler:
    """Same result as ``deployed.predict_actions(..., use_cache=True)``, from a traced graph.

    Args:
        deployed: The inference graph from `MecoWAM.deploy()`, with its final weights.
    """

    def __init__(self, deployed: DeployedMecoWAM) -> None:
        self.deployed = deployed.eval()
        self._graphs: dict[tuple, torch.jit.ScriptModule] = {}

    def graph(self, frame_tokens: torch.Tensor, state: torch.Tensor, instruction_ids: torch.Tensor,
              noise: torch.Tensor, num_steps: int) -> torch.jit.ScriptModule:
        """The frozen graph for these inputs' shapes, dtypes and device and `num_steps`, traced on first request."""
        inputs = (frame_tokens, state, instruction_ids, noise)
        key = (num_steps, *((tuple(x.shape), x.dtype, str(x.device)) for x in inputs))
        if key not in self._graphs:
            sigmas = self.deployed.action_flow.inference_sigmas(num_steps).tolist()
            with torch.no_grad(), warnings.catch_warnings():
                # The tracer warns that the Euler times and shapes become constants: that is the intent.
                warnings.simplefilter("ignore", torch.jit.TracerWarning)
                # TorchScript is deprecated in favour of torch.compile, which did not lower this latency.
                warnings.simplefilter("ignore", DeprecationWarning)
                traced = torch.jit.trace(_ChunkGraph(self.deployed, sigmas).eval(), inputs, check_trace=False)
                self._graphs[key] = torch.jit.freeze(traced)
        return self._graphs[key]

    @torch.no_grad()
    def __call__(self, frame_latents_or_tokens: torch.Tensor, state: torch.Tensor, instruction_ids: torch.Tensor,
                 num_steps: int | None = None, generator: torch.Generator | None = None,
                 noise_scale: float = 1.0) -> torch.Tensor:
        """Sample a normalised action chunk (B, H, action_dim); arguments as `DeployedMecoWAM.predict_actions`."""
        frame = self.deployed.frame_tokens(frame_latents_or_tokens)
        n = self.deployed.config.flow.num_inference_steps if num_steps is None else num_steps
        slots = self.deployed.config.slots
        noise = noise_like(frame.new_empty((frame.shape[0], slots.horizon, slots.action_dim)), generator) * noise_scale
        return self.graph(frame, state, instruction_ids, noise, n)(frame, state, instruction_ids, noise)
