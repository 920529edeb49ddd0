"""The training-only state head: what it reads, what it trains, and that deployment drops it."""

import numpy as np
import pytest
import torch

from meco_policy.errors import ShapeError
from meco_policy.model.modeling_meco import TrainBatch, build_model
from meco_policy.model.state_targets import CUBE_FEATURE_DIM, cube_features, state_head_targets

SMALL = {"transformer.num_layers": 2, "transformer.num_heads": 2, "transformer.head_dim": 8,
         "transformer.video_width": 32, "transformer.action_width": 32, "transformer.geo_width": 16,
         "transformer.cond_dim": 32, "transformer.time_freq_dim": 32, "distill.align_dim": 16,
         "distill.relevance_dim": 16}


def _batch(config, seed: int = 0, video: torch.Tensor | None = None) -> TrainBatch:
    g = torch.Generator().manual_seed(seed)
    f, n, b = 1 + len(config.slots.keyframes), config.tokens_per_frame, 2
    return TrainBatch(
        video_latents=torch.randn(b, f, n, config.latent_token_dim, generator=g) if video is None else video,
        geometry_tokens=torch.randn(b, f, n, config.teacher.geometry_dim, generator=g),
        geometry_valid=torch.ones(b, f, n, dtype=torch.bool), state=torch.randn(b, config.anchor_dim, generator=g),
        actions=torch.randn(b, config.slots.horizon, 7, generator=g),
        instruction_ids=torch.randint(2, 100, (b, 8), generator=g),
        cube_targets=torch.randn(b, CUBE_FEATURE_DIM, generator=g))


@pytest.mark.parametrize("variant", ["fastwam", "meco"])
def test_state_head_is_pruned_at_deployment(variant: str) -> None:
    with_head = build_model("tiny", variant, **{"loss.state": 1.0, **SMALL})
    without = build_model("tiny", variant, **SMALL)
    assert with_head.state_head is not None and without.state_head is None
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert count(with_head) > count(without)
    assert count(with_head.deploy()) == count(without.deploy()) == count(build_model("tiny", "fastwam", **SMALL).deploy())
    assert not any("state_head" in k for k in with_head.deploy().state_dict())


def test_state_head_reads_only_the_current_frame() -> None:
    """Perturbation proof: the head's output depends on f0's latents and on no future frame."""
    torch.manual_seed(0)
    model = build_model("tiny", "meco", **{"loss.state": 1.0, **SMALL})
    n = model.config.tokens_per_frame
    video = _batch(model.config).video_latents.clone().requires_grad_(True)
    for read_edge in (False, True):
        tokens = model.network.denoise(_inputs_from(model, video), read_edge).tokens["video"]
        grad, = torch.autograd.grad(model.state_head(tokens[:, :n]).sum(), video)
        assert grad[:, 0].abs().sum() > 0
        assert torch.all(grad[:, 1:] == 0)


def _inputs_from(model, video: torch.Tensor):
    from meco_policy.model.network import NetworkInputs

    b, config = video.shape[0], model.config
    g = torch.Generator().manual_seed(3)
    return NetworkInputs(video=video, state=torch.randn(b, config.anchor_dim, generator=g),
                         actions=torch.randn(b, config.slots.horizon, 7, generator=g),
                         instruction_ids=torch.randint(2, 100, (b, 8), generator=g), r=torch.full((b,), 0.5),
                         geometry=torch.randn(b, video.shape[1], config.tokens_per_frame,
                                              config.teacher.geometry_dim, generator=g))


def test_state_loss_falls_when_trained() -> None:
    torch.manual_seed(0)
    model = build_model("tiny", "fastwam", **{"loss.state": 1.0, **SMALL})
    batch = _batch(model.config)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for step in range(40):
        out = model(batch, step, generator=torch.Generator().manual_seed(step))
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        losses.append(float(out.components["loss_state"]))
    assert losses[-1] < 0.5 * losses[0]


def test_missing_targets_are_a_shape_error() -> None:
    model = build_model("tiny", "fastwam", **{"loss.state": 1.0, **SMALL})
    batch = _batch(model.config)
    batch.cube_targets = None
    with pytest.raises(ShapeError, match="cube_targets"):
        model(batch)


def test_cube_features_have_no_yaw_wrap() -> None:
    """A quarter turn of a cube gives the same features; positions are scaled around the workspace."""
    def state(yaw: float) -> np.ndarray:
        quat = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        return np.tile(np.r_[0.3, 0.1, 0.022, quat, 0.044], 3)

    np.testing.assert_allclose(cube_features(state(0.2)), cube_features(state(0.2 + np.pi / 2)), atol=1e-6)
    assert not np.allclose(cube_features(state(0.2)), cube_features(state(0.3)))
    targets = state_head_targets(state(0.0)[None])
    assert targets.shape == (1, CUBE_FEATURE_DIM)
    np.testing.assert_allclose(targets[0, :3].numpy(), [0.2, 1.0, -0.56], atol=1e-5)
