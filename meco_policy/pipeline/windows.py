"""Training windows from the precomputed frame cache, and a resumable, sharded sampler.

A window starting at step t of an episode of length L yields (see `window_tensors`):
    video_latents    frames t + o for the keyframe offsets o (default 0, 8, 16, 32)
    geometry_tokens  the teacher's tokens of the same frames (+ validity mask)
    state            agent_pos[t], normalised; with cube features (`object_inputs`), followed by the cube
                     features of step t in role order, with training noise
    actions          action[t .. t+H-1], normalised: the H actions executed from observation t on;
                     action k-1 leads to state k, so these are the paper's steps a_1..a_H
    instruction_ids  the episode's tokenised instruction
Indices past the episode end repeat its last step (the arm holds its final target).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from meco_policy.errors import ConfigError
from meco_policy.model.modeling_meco import TrainBatch
from meco_policy.pipeline.frame_cache import FrameCache
from meco_policy.pipeline.normalization import Normalizer
from meco_policy.pipeline.object_inputs import TrainingObjects, training_features


@dataclass(frozen=True)
class WindowIndex:
    """Window start positions of a subset of episodes.

    Attributes:
        episode: (W,) position of each window's episode in the cache.
        start: (W,) start step within the episode.
    """

    episode: np.ndarray
    start: np.ndarray

    def __len__(self) -> int:
        return int(self.episode.shape[0])


def split_episodes(num_episodes: int, holdout_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Split episode positions into (train, held-out) with a seeded shuffle.

    At least one episode is held out when `holdout_fraction` > 0 and there are two or more.
    """
    if num_episodes < 1:
        raise ValueError(f"num_episodes: expected >= 1, got {num_episodes}")
    order = np.random.default_rng(seed).permutation(num_episodes)
    n_hold = int(round(holdout_fraction * num_episodes))
    if holdout_fraction > 0 and num_episodes >= 2:
        n_hold = max(1, min(n_hold, num_episodes - 1))
    held = sorted(int(i) for i in order[:n_hold])
    train = sorted(int(i) for i in order[n_hold:])
    return train, held


def window_index(cache: FrameCache, episodes: Sequence[int]) -> WindowIndex:
    """One window per step of each listed episode (every step can serve as the current frame)."""
    eps, starts = [], []
    for e in episodes:
        n = int(cache.episode_length[e])
        eps.append(np.full(n, e, dtype=np.int64))
        starts.append(np.arange(n, dtype=np.int64))
    if not eps:
        raise ValueError("episodes: expected at least one episode")
    return WindowIndex(np.concatenate(eps), np.concatenate(starts))


def window_tensors(
    cache: FrameCache,
    index: WindowIndex,
    rows: np.ndarray,
    normalizer: Normalizer,
    keyframe_offsets: Sequence[int],
    horizon: int,
    objects: TrainingObjects | None = None,
) -> dict[str, torch.Tensor]:
    """Gather the `TrainBatch` fields of window rows of `index` (CPU tensors).

    Args:
        rows: (B,) positions into `index`.
        keyframe_offsets: frame offsets of the video/4D slots, e.g. (0, 8, 16, 32).
        horizon: action chunk length H.
        objects: put the cube features on the state (the localiser's model config); None: proprioception only.
    """
    ep = index.episode[rows]  # (B,)
    t = index.start[rows]  # (B,)
    first = cache.episode_start[ep]  # (B,) global frame of step 0
    last = first + cache.episode_length[ep] - 1  # (B,) global frame of the final step

    def frames(offsets: np.ndarray) -> torch.Tensor:
        # (B, K) global frame indices, clamped to the episode end.
        return torch.from_numpy(np.minimum((first + t)[:, None] + offsets[None, :], last[:, None]))

    key_idx = frames(np.asarray(keyframe_offsets, dtype=np.int64))  # (B, 4)
    act_idx = frames(np.arange(horizon, dtype=np.int64))  # (B, H)
    now = torch.from_numpy(first + t)  # (B,)
    extra = {"cube_targets": cache.cube_targets[now]} if cache.cube_targets.shape[1] else {}  # (B, 15)
    state = normalizer.normalize_state(cache.agent_pos[now])  # (B, 7)
    if objects is not None:
        feats = training_features(cache.cube_targets[now], objects.order[torch.from_numpy(ep)], objects.noise_std)
        state = torch.cat([state, feats], dim=1)  # (B, 22)
    return {
        **extra,
        "video_latents": cache.latents[key_idx],  # (B, 4, N_patch, D_lat)
        "geometry_tokens": cache.geometry[key_idx],  # (B, 4, N_patch, D_geo)
        "geometry_valid": cache.geometry_valid[key_idx],  # (B, 4, N_patch)
        "state": state,
        "actions": normalizer.normalize_action(cache.action[act_idx]),  # (B, H, 7)
        "instruction_ids": cache.instruction_ids[torch.from_numpy(ep)],  # (B, L)
    }


def as_train_batch(fields: dict[str, torch.Tensor], device: torch.device | str = "cpu") -> TrainBatch:
    """`window_tensors` fields packed into the model's `TrainBatch`, on `device`."""
    return TrainBatch(**{k: v.to(device) for k, v in fields.items()})


class ShardedSampler:
    """Epoch-wise shuffled window order, split across ranks, with a resumable position.

    Epoch e uses the permutation of `default_rng(seed + e)`; rank r takes every world-th entry
    starting at r (the DistributedSampler scheme, with the tail dropped so ranks stay equal).
    `state_dict()` is (epoch, cursor), so a resumed run draws exactly the batches it would have.
    """

    def __init__(self, num_items: int, batch_size: int, seed: int, rank: int = 0, world_size: int = 1) -> None:
        if num_items < world_size:
            raise ValueError(f"num_items: expected >= world_size {world_size}, got {num_items}")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank: expected in [0, {world_size}), got {rank}")
        self.num_items, self.batch_size, self.seed = num_items, batch_size, seed
        self.rank, self.world_size = rank, world_size
        self.epoch, self.cursor = 0, 0
        self._order = self._epoch_order()

    def _epoch_order(self) -> np.ndarray:
        perm = np.random.default_rng(self.seed + self.epoch).permutation(self.num_items)
        per_rank = self.num_items // self.world_size
        return perm[self.rank::self.world_size][:per_rank]

    def next_rows(self) -> np.ndarray:
        """The next `batch_size` rows for this rank, crossing epoch boundaries as needed."""
        out = []
        need = self.batch_size
        while need > 0:
            take = self._order[self.cursor:self.cursor + need]
            out.append(take)
            self.cursor += len(take)
            need -= len(take)
            if self.cursor >= len(self._order):
                self.epoch, self.cursor = self.epoch + 1, 0
                self._order = self._epoch_order()
        return np.concatenate(out)

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "cursor": self.cursor, "num_items": self.num_items, "world_size": self.world_size}

    def load_state_dict(self, state: dict) -> None:
        if state["num_items"] != self.num_items or state["world_size"] != self.world_size:
            raise ConfigError(
                f"sampler state: saved for {state['num_items']} windows x {state['world_size']} ranks, "
                f"now {self.num_items} x {self.world_size}; cannot continue the same data order")
        self.epoch, self.cursor = int(state["epoch"]), int(state["cursor"])
        self._order = self._epoch_order()
