"""Run a scripted expert through one episode, optionally recording it."""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import gymnasium as gym
import numpy as np

StepCallback = Callable[[dict[str, Any], np.ndarray, dict[str, Any], np.ndarray], None]
"""on_step(obs, label, info, executed): the clean expert action and the one executed."""


class RolloutResult(NamedTuple):
    """Outcome of `rollout_expert`.

    Attributes:
        success: Whether the episode ended in success.
        steps: Control steps taken.
        final_info: The env's info after the last step.
        truncated: Whether the episode was truncated (time limit or instability).
    """

    success: bool
    steps: int
    final_info: dict[str, Any]
    truncated: bool


def rollout_expert(
    env: gym.Env, expert: Any, seed: int, on_step: StepCallback | None = None,
    max_steps: int | None = None,
) -> RolloutResult:
    """Reset `env` with `seed` and let `expert` act until the episode ends.

    `on_step(obs, label, info, executed)` is called for every observation with
    the expert's clean action (the label), the info that came with it and the
    action executed from it (``expert.perturb(label)`` when the expert has
    one: DART noise). On success the final observation is reported too, with
    the expert's next (holding) action, so a recorded episode ends on an
    ``is_success`` step.

    Args:
        env: A Meco env (with its TimeLimit wrapper, or pass `max_steps`).
        expert: Object with ``reset()`` and ``act(obs)``.
        seed: Reset seed.
        on_step: Optional recorder.
        max_steps: Optional step cap on top of the env's own time limit.
    """
    obs, info = env.reset(seed=seed)
    expert.reset()
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        label = expert.act(obs)
        executed = expert.perturb(label) if hasattr(expert, "perturb") else label
        if on_step is not None:
            on_step(obs, label, info, executed)
        obs, _, terminated, truncated, info = env.step(executed)
        steps += 1
        if max_steps is not None and steps >= max_steps:
            truncated = True
    if terminated and on_step is not None:
        label = expert.act(obs)
        on_step(obs, label, info, label)
    return RolloutResult(bool(info["is_success"]), steps, dict(info), bool(truncated))
