"""Privileged-state baseline: an MLP from joint state + exact cube poses to an action chunk.

It bounds what the demonstrations allow. The gap between it and the pixel
policies is the model's; a gap below it is the data's (README "Learnable
tasks"). It reads what only the simulator knows, ``environment_state``, so it
is a benchmark tool, never a deployable policy.

Features (`privileged_features`), float32 (22,):

* ``agent_pos`` (7,): six joints (rad) and the gripper width (m);
* per cube, in role order, x, y, z (m) and sin / cos of 4 * yaw. A cube looks the
  same every quarter turn, so 4 * yaw has no wrap-around. Role order is
  bottom, middle, top of the instructed stack, or small to large for sort, so the
  instruction enters as a permutation and the network needs no text.

Output: `horizon` actions (7 each), trained with an L1 loss on normalised
targets; with `relative_actions` the six joint targets are predicted as offsets
from the current joint positions (the gripper width stays absolute). `PrivilegedPolicy.select_action` executes the first
`n_action_steps` of each chunk.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import asdict, dataclass
from typing import Any, Sequence

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from meco_envs.dataset import LowDimEpisode
from meco_envs.progress import refresh_interval
from meco_envs.tasks import parse_stack_instruction
from meco_policy.errors import ConfigError
from meco_policy.model.state_targets import CUBE_FEATURE_DIM, cube_features
from meco_policy.pipeline.temporal_ensemble import ensembled_action

STATE_DIM = 7
FEATURE_DIM = STATE_DIM + CUBE_FEATURE_DIM
ACTION_DIM = 7


@dataclass(frozen=True)
class PrivilegedConfig:
    """Baseline hyper-parameters (the budget is 16k steps at batch 256 on one core).

    Attributes:
        horizon: Actions predicted per chunk.
        n_action_steps: Actions executed from each chunk before predicting again.
        hidden: Width of the hidden layers.
        layers: Number of hidden layers.
        lr: Peak Adam learning rate (cosine decay to 5 % of it).
        batch_size: Samples per step.
        steps: Optimiser steps.
        time_budget_s: Wall-time cap (s) on training, a safety net: the budget is `steps`. On a machine
            shared with other jobs the same steps take longer, and a tight cap would change the result.
        seed: Torch and sampling seed.
        relative_actions: Predict joint targets relative to the current joints; False predicts absolute
            targets (measured on stack, 1000 demos, 30 held-out episodes: 67 % relative vs 70 % absolute).
        ensemble_decay: Temporal ensembling of the executed actions (see `PrivilegedPolicy`); None executes
            `n_action_steps` per chunk. Measured as above, absolute targets: 70 % without, 93 % at 0.02,
            83 % at 0.1, 53 % at 0.3.
    """

    horizon: int = 16
    n_action_steps: int = 8
    hidden: int = 256
    layers: int = 3
    lr: float = 1e-3
    batch_size: int = 256
    steps: int = 16_000
    time_budget_s: float = 1500.0
    seed: int = 0
    relative_actions: bool = False
    ensemble_decay: float | None = 0.02

    def __post_init__(self) -> None:
        for name in ("horizon", "n_action_steps", "hidden", "layers", "batch_size", "steps"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name}: expected >= 1, got {getattr(self, name)}")
        if self.n_action_steps > self.horizon:
            raise ConfigError(f"n_action_steps ({self.n_action_steps}) must be <= horizon ({self.horizon})")
        if not (np.isfinite(self.lr) and self.lr > 0) or not self.time_budget_s > 0:
            raise ConfigError(f"lr and time_budget_s must be finite and > 0, got {self.lr}, {self.time_budget_s}")


def role_order(task: str, instruction: str) -> tuple[int, int, int]:
    """Cube indices in role order: the instructed stack (bottom to top), or sizes for sort (0 < 1 < 2)."""
    if task == "stack":
        return parse_stack_instruction(instruction)
    return (0, 1, 2)


def privileged_features(agent_pos: np.ndarray, environment_state: np.ndarray, order: Sequence[int]) -> np.ndarray:
    """Feature vectors (..., 22) from agent_pos (..., 7) and environment_state (..., 24)."""
    return np.concatenate([np.asarray(agent_pos, dtype=np.float32), cube_features(environment_state, order)], axis=-1)


def _chunks(actions: np.ndarray, horizon: int) -> np.ndarray:
    """(T, horizon, 7): actions t .. t+horizon-1, the last action repeated past the end."""
    idx = np.minimum(np.arange(len(actions))[:, None] + np.arange(horizon)[None], len(actions) - 1)
    return actions[idx]


class PrivilegedMLP(nn.Module):
    """Normalised features -> normalised action chunk (horizon * 7)."""

    def __init__(self, cfg: PrivilegedConfig, stats: dict[str, np.ndarray]) -> None:
        super().__init__()
        dims = [FEATURE_DIM] + [cfg.hidden] * cfg.layers
        blocks: list[nn.Module] = []
        for a, b in zip(dims, dims[1:]):
            blocks += [nn.Linear(a, b), nn.LayerNorm(b), nn.GELU()]
        self.net = nn.Sequential(*blocks, nn.Linear(cfg.hidden, cfg.horizon * ACTION_DIM))
        self.horizon = cfg.horizon
        for name, value in stats.items():
            self.register_buffer(name, torch.as_tensor(value, dtype=torch.float32))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """(B, 22) raw features -> (B, horizon, 7) raw actions."""
        x = (features - self.feat_mean) / self.feat_std
        y = self.net(x).view(-1, self.horizon, ACTION_DIM)  # (B, H, 7) normalised
        return y * self.act_std + self.act_mean


def action_origin(agent_pos: np.ndarray, relative: bool) -> np.ndarray:
    """(..., 7) what the predicted chunk is relative to: the current joints (gripper 0), or zeros."""
    origin = np.zeros(np.shape(agent_pos), dtype=np.float32)
    if relative:
        origin[..., :6] = np.asarray(agent_pos, dtype=np.float32)[..., :6]
    return origin


def build_training_set(episodes: Sequence[LowDimEpisode], task: str, horizon: int,
                       relative: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Features (N, 22) and action chunks (N, horizon, 7) over every step of `episodes`."""
    feats, chunks = [], []
    for ep in episodes:
        feats.append(privileged_features(ep.agent_pos, ep.environment_state, role_order(task, ep.task)))
        chunks.append(_chunks(ep.action, horizon) - action_origin(ep.agent_pos, relative)[:, None])
    return np.concatenate(feats), np.concatenate(chunks)


def train_privileged(
    episodes: Sequence[LowDimEpisode], task: str, cfg: PrivilegedConfig = PrivilegedConfig(), quiet: bool = False,
) -> tuple["PrivilegedPolicy", dict[str, Any]]:
    """Fit the baseline on `episodes`; returns the policy and a log (steps, seconds, final loss)."""
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    x, y = build_training_set(episodes, task, cfg.horizon, cfg.relative_actions)
    stats = {"feat_mean": x.mean(0), "feat_std": x.std(0) + 1e-3,
             "act_mean": y.reshape(-1, ACTION_DIM).mean(0), "act_std": y.reshape(-1, ACTION_DIM).std(0) + 1e-3}
    model = PrivilegedMLP(cfg, stats)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * min(s / cfg.steps, 1.0))))
    xt, yt = torch.from_numpy(x), torch.from_numpy(y)
    scale = torch.as_tensor(stats["act_std"])
    t0, loss_value, step = time.perf_counter(), float("nan"), 0
    bar = tqdm(range(cfg.steps), desc=f"privileged {task}", unit="step", disable=quiet,
               mininterval=refresh_interval())
    for step in bar:
        idx = torch.from_numpy(rng.integers(0, len(x), cfg.batch_size))
        loss = ((model(xt[idx]) - yt[idx]).abs() / scale).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if step % 200 == 0:
            loss_value = loss.item()
            if not np.isfinite(loss_value):
                raise FloatingPointError(f"privileged baseline diverged at step {step}: loss {loss_value}")
            bar.set_postfix(loss=f"{loss_value:.4f}")
            if time.perf_counter() - t0 > cfg.time_budget_s:
                break
    model.eval()
    log = {"steps": step + 1, "train_s": time.perf_counter() - t0, "loss": loss_value,
           "samples": int(len(x)), "episodes": len(episodes), "config": asdict(cfg)}
    return PrivilegedPolicy(model, task, cfg.n_action_steps, cfg.relative_actions, cfg.ensemble_decay), log


class PrivilegedPolicy:
    """Batched policy over observations with ``agent_pos``, ``environment_state`` and ``task``.

    Args:
        model: A trained `PrivilegedMLP`.
        task: ``"stack"`` or ``"sort"`` (selects the role order).
        n_action_steps: Actions executed per predicted chunk (ignored with `ensemble_decay`).
        relative_actions: The model predicts joint offsets from the current joints.
        ensemble_decay: ACT-style temporal ensembling: predict a chunk at every step and execute the
            average of every chunk's action for this step, weighted exp(-decay * age_rank) with the
            oldest prediction first; None executes `n_action_steps` of each chunk instead.
    """

    def __init__(self, model: PrivilegedMLP, task: str, n_action_steps: int, relative_actions: bool = False,
                 ensemble_decay: float | None = None) -> None:
        self.model, self.task, self.n_action_steps = model, task, n_action_steps
        self.relative_actions = relative_actions
        self.ensemble_decay = ensemble_decay
        self._queue: deque[np.ndarray] = deque()
        self._chunks: deque[np.ndarray] = deque(maxlen=model.horizon)

    def reset(self) -> None:
        """Drop queued actions and past chunks (call at every episode start)."""
        self._queue.clear()
        self._chunks.clear()

    @torch.no_grad()
    def predict_action_chunk(self, obs: dict[str, Any]) -> np.ndarray:
        """(B, horizon, 7) actions for a batch of observations (a single one gets B = 1)."""
        pos = np.atleast_2d(np.asarray(obs["agent_pos"], dtype=np.float32))
        state = np.atleast_2d(np.asarray(obs["environment_state"], dtype=np.float32))
        tasks = obs["task"]
        tasks = [tasks] * len(pos) if isinstance(tasks, str) else list(tasks)
        feats = np.stack([privileged_features(p, s, role_order(self.task, t)) for p, s, t in zip(pos, state, tasks)])
        return self.model(torch.from_numpy(feats)).numpy() + action_origin(pos, self.relative_actions)[:, None]

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        """Next action (B, 7): from the queue, refilled from a new chunk when empty, or the ensemble."""
        if self.ensemble_decay is not None:
            self._chunks.append(self.predict_action_chunk(obs))  # (B, H, 7), newest last
            return ensembled_action(self._chunks, self.ensemble_decay)
        if not self._queue:
            chunk = self.predict_action_chunk(obs)  # (B, H, 7)
            self._queue.extend(chunk[:, t] for t in range(self.n_action_steps))
        return self._queue.popleft()
