"""Frame cache and training windows: offsets, clamping at the episode end, sharded resumable order."""
import numpy as np
import pytest
import torch

from _policy_fixtures import TASK, write_synthetic_dataset
from meco_policy.pipeline.frame_cache import get_or_build_cache
from meco_policy.pipeline.normalization import Normalizer
from meco_policy.pipeline.windows import ShardedSampler, split_episodes, window_index, window_tensors


def _encode(frames):
    # (N, H, W, 3) -> (N, 2, 3): mean colour of the left and right image halves, a stand-in tokenizer.
    f = torch.from_numpy(frames).float()
    return torch.stack([f[:, :, :48].mean((1, 2)), f[:, :, 48:].mean((1, 2))], dim=1)


def _teacher(pixels, depth, intr, extr):
    d = torch.from_numpy(depth)
    tokens = torch.stack([d[:, :, :48].mean((1, 2)), d[:, :, 48:].mean((1, 2))], dim=1)[..., None]
    return tokens, torch.ones(tokens.shape[:2], dtype=torch.bool)


def _tokenize(text):
    return torch.tensor([len(w) for w in text.split()][:8] + [0] * max(0, 8 - len(text.split())))


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    root = write_synthetic_dataset(tmp_path_factory.mktemp("ds"), episodes=3, length=40)
    return get_or_build_cache(root, "front", _encode, _teacher, _tokenize, {"tok": "stand-in"}), root


def test_cache_is_built_once_and_reloaded(cache):
    c, root = cache
    assert c.latents.shape == (120, 2, 3) and c.geometry.shape == (120, 2, 1)
    assert list(c.episode_length) == [40, 40, 40] and c.tasks == (TASK,) * 3
    def unused(*args):
        raise AssertionError("a cached dataset must not be re-encoded")

    again = get_or_build_cache(root, "front", unused, unused, unused, {"tok": "stand-in"})
    assert again.key == c.key and torch.equal(again.latents, c.latents)


def test_windows_follow_offsets_and_clamp_at_episode_end(cache):
    c, _ = cache
    norm = Normalizer.fit(c.agent_pos.numpy(), c.action.numpy())
    idx = window_index(c, [1])
    rows = np.array([0, 30])  # episode 1, steps 0 and 30 (30 + 16 > 39 -> clamped)
    w = window_tensors(c, idx, rows, norm, (0, 8, 16, 32), horizon=32)
    base = int(c.episode_start[1])
    assert torch.equal(w["video_latents"][0], c.latents[[base, base + 8, base + 16, base + 32]])
    assert torch.equal(w["video_latents"][1], c.latents[[base + 30, base + 38, base + 39, base + 39]])
    raw = norm.unnormalize_action(w["actions"][1])
    assert torch.allclose(raw[:9], c.action[base + 30: base + 39], atol=1e-5)
    assert torch.allclose(raw[9:], c.action[base + 39].expand(23, 7), atol=1e-5)  # held final target
    assert torch.allclose(norm.unnormalize_action(w["actions"][0][:1]), c.action[base:base + 1], atol=1e-5)
    assert w["instruction_ids"].shape == (2, 8) and w["geometry_valid"].dtype == torch.bool


def test_split_is_disjoint_and_holds_out_at_least_one():
    train, held = split_episodes(5, 0.1, seed=3)
    assert len(held) == 1 and sorted(train + held) == list(range(5))
    assert split_episodes(5, 0.0, seed=3) == (list(range(5)), [])


def test_sampler_shards_cover_each_epoch_once_and_resume_exactly():
    ranks = [ShardedSampler(20, 5, seed=1, rank=r, world_size=2) for r in range(2)]
    epoch0 = np.concatenate([np.concatenate([s.next_rows() for _ in range(2)]) for s in ranks])
    assert sorted(epoch0.tolist()) == list(range(20))
    straight = ShardedSampler(20, 3, seed=1)
    seq = [straight.next_rows() for _ in range(9)]
    resumed = ShardedSampler(20, 3, seed=1)
    for _ in range(4):
        resumed.next_rows()
    state = resumed.state_dict()
    fresh = ShardedSampler(20, 3, seed=1)
    fresh.load_state_dict(state)
    assert all(np.array_equal(a, fresh.next_rows()) for a in seq[4:])
    with pytest.raises(ValueError, match="cannot continue"):
        ShardedSampler(21, 3, seed=1).load_state_dict(state)
