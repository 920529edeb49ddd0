"""Mixture of transformers: joint attention respects the mask, cached prefix K/V equals the full pass."""

import pytest
import torch

from meco_policy.errors import ShapeError
from meco_policy.model.configuration_meco import TransformerConfig
from meco_policy.model.mot import MixtureOfTransformers, sinusoidal_embedding

CFG = TransformerConfig(num_layers=2, num_heads=2, head_dim=8, video_width=16, action_width=12, geo_width=8,
                        cond_dim=10, time_freq_dim=8)


def _model():
    torch.manual_seed(0)
    return MixtureOfTransformers(CFG, {"video": 16, "action": 12}).eval()


def _inputs(batch=2, n_video=5, n_action=3):
    tokens = {"video": torch.randn(batch, n_video, 16), "action": torch.randn(batch, n_action, 12)}
    cond = torch.randn(batch, 1, CFG.cond_dim)
    return tokens, cond


def test_experts_keep_their_widths_and_share_depth():
    model = _model()
    tokens, cond = _inputs()
    mods = {e: model.modulation(e, cond, None) for e in tokens}
    out = model(tokens, mods, None, return_hidden=True, return_kv=True)
    assert out.tokens["video"].shape == (2, 5, 16) and out.tokens["action"].shape == (2, 3, 12)
    assert len(out.hidden) == len(out.kv) == 2
    assert out.kv[0][0].shape == (2, 2, 8, 8)  # (B, heads, T_video + T_action, head_dim)


def test_masked_keys_do_not_influence_queries():
    model = _model()
    tokens, cond = _inputs()
    mods = {e: model.modulation(e, cond, None) for e in tokens}
    mask = torch.ones(8, 8, dtype=torch.bool)
    mask[:5, 5:] = False  # video never reads action
    base = model(tokens, mods, mask).tokens
    tokens["action"] = tokens["action"] + 3.0
    moved = model(tokens, mods, mask).tokens
    torch.testing.assert_close(moved["video"], base["video"])
    assert not torch.allclose(moved["action"], base["action"])


def test_prefix_kv_of_a_self_only_block_reproduces_the_full_pass():
    model = _model()
    tokens, cond = _inputs()
    mods = {e: model.modulation(e, cond, None) for e in tokens}
    mask = torch.ones(8, 8, dtype=torch.bool)
    mask[:5, 5:] = False  # the video prefix is self-only
    full = model(tokens, mods, mask).tokens
    prefix = model({"video": tokens["video"]}, {"video": mods["video"]}, mask[:5, :5], return_kv=True)
    cached = model({"action": tokens["action"]}, {"action": mods["action"]}, mask[5:], prefix_kv=prefix.kv)
    torch.testing.assert_close(cached.tokens["action"], full["action"], rtol=1e-5, atol=1e-5)


def test_modulation_is_per_time_group():
    model = _model()
    cond = torch.randn(2, 2, CFG.cond_dim)
    groups = torch.tensor([0, 0, 1, 1, 1])
    mod = model.modulation("video", cond, groups)
    assert mod.shape == (2, 5, 6, 16)
    torch.testing.assert_close(mod[:, 0], mod[:, 1])
    assert not torch.allclose(mod[:, 1], mod[:, 2])
    with pytest.raises(ShapeError, match="expected 1 group"):
        model.modulation("video", cond, None)


def test_run_modulation_matches_the_per_token_gather():
    model = _model()
    tokens, _ = _inputs(n_video=5, n_action=3)
    cond = torch.randn(2, 2, CFG.cond_dim)
    sizes = {"video": (2, 3), "action": (1, 2)}
    groups = {e: torch.repeat_interleave(torch.arange(2), torch.tensor(n)) for e, n in sizes.items()}
    gathered = model(tokens, {e: model.modulation(e, cond, groups[e]) for e in tokens}, None).tokens
    runs = model(tokens, {e: model.run_modulation(e, cond, sizes[e]) for e in tokens}, None).tokens
    for e in tokens:
        torch.testing.assert_close(runs[e], gathered[e], rtol=1e-5, atol=1e-6)
    with pytest.raises(ShapeError, match="2 groups for 3 runs"):
        model.run_modulation("video", cond, (1, 2, 2))
    with pytest.raises(ShapeError, match="do not cover"):
        model(tokens, {e: model.run_modulation(e, cond, (1, 1)) for e in tokens}, None)


def test_sinusoidal_embedding_distinguishes_times():
    emb = sinusoidal_embedding(torch.tensor([0.0, 500.0, 1000.0]), 16)
    assert emb.shape == (3, 16)
    torch.testing.assert_close(emb[0, :8], torch.ones(8))
    assert (emb[1] - emb[2]).abs().max() > 0.1
