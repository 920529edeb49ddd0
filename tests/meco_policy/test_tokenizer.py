"""Video tokenizer: patch round trip, encode/decode shapes, training reduces reconstruction error, save/load."""

import numpy as np
import pytest
import torch

from meco_policy.errors import CheckpointError, ShapeError
from meco_policy.model.configuration_meco import TokenizerConfig
from meco_policy.model.tokenizer import ConvAutoencoderTokenizer, patchify, train_tokenizer, unpatchify

SMALL = TokenizerConfig(image_hw=(32, 32), latent_channels=4, hidden_channels=(8, 16))


def _frames(n=24, seed=0):
    rng = np.random.default_rng(seed)
    frames = np.zeros((n, 32, 32, 3), dtype=np.uint8)
    for i in range(n):  # coloured squares on a grey background
        frames[i] = 90
        y, x = rng.integers(0, 20, 2)
        frames[i, y:y + 12, x:x + 12] = rng.integers(0, 255, 3)
    return frames


def test_patchify_is_row_major_and_inverts():
    latents = torch.arange(2 * 3 * 4 * 6, dtype=torch.float32).view(2, 3, 4, 6)
    tokens = patchify(latents, 2)
    assert tokens.shape == (2, 6, 12)
    # token 1 is grid row 0, column 1: latent columns 2..3 of rows 0..1, channel-major
    torch.testing.assert_close(tokens[0, 1, :4], latents[0, 0, 0:2, 2:4].reshape(-1))
    torch.testing.assert_close(unpatchify(tokens, 2, (3, 4, 6)), latents)
    with pytest.raises(ShapeError, match="not divisible"):
        patchify(latents, 4)


def test_encode_decode_shapes_and_input_checks():
    tok = ConvAutoencoderTokenizer(SMALL).freeze()
    frames = _frames(3)
    z = tok.encode(frames)
    assert z.shape == (3, 4, 8, 8) and tok.latent_shape == (4, 8, 8)
    out = tok.decode(z)
    assert out.shape == (3, 32, 32, 3) and float(out.min()) >= 0 and float(out.max()) <= 1
    torch.testing.assert_close(tok.encode(torch.from_numpy(frames).float() / 255.0), z)
    assert tok.encode_tokens(frames, 2).shape == (3, 16, 16)
    with pytest.raises(ShapeError, match=r"frames: expected \(B, 32, 32, 3\)"):
        tok.encode(np.zeros((1, 16, 32, 3), np.uint8))


@pytest.fixture
def one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def test_training_lowers_error_standardises_latents_and_freezes(tmp_path, one_thread):
    frames = _frames()
    target = torch.from_numpy(frames).float() / 255.0
    mean_image_mse = float(((target.mean(0, keepdim=True) - target) ** 2).mean())  # the trivial reconstruction
    tok = train_tokenizer(frames, SMALL, steps=200, batch_size=16, lr=3e-3, seed=0)
    with torch.no_grad():
        z = tok.encode(frames)
        after = float(((tok.decode(z) - target) ** 2).mean())
    assert after < 0.75 * mean_image_mse, (mean_image_mse, after)
    torch.testing.assert_close(z.mean((0, 2, 3)), torch.zeros(4), atol=1e-4, rtol=0)
    torch.testing.assert_close(z.std((0, 2, 3), unbiased=False), torch.ones(4), atol=1e-3, rtol=0)
    assert not any(p.requires_grad for p in tok.parameters()) and not tok.training
    tok.save(tmp_path)
    loaded = ConvAutoencoderTokenizer.load(tmp_path)
    torch.testing.assert_close(loaded.encode(frames), z)
    with pytest.raises(CheckpointError, match="expected tokenizer.safetensors"):
        ConvAutoencoderTokenizer.load(tmp_path / "missing")


def test_foreground_mask_marks_what_moves_against_the_median_frame():
    from meco_policy.model.tokenizer import _median_frame, foreground_mask, frames_to_tensor

    frames = _frames(24)
    background = _median_frame(torch.as_tensor(frames))
    assert (background == 90).all()  # each square covers a pixel in few frames: the median is the grey
    target = frames_to_tensor(frames[:4], (32, 32))
    mask = foreground_mask(target, frames_to_tensor(background, (32, 32)))
    expected = torch.as_tensor((frames[:4] != 90).any(-1)).float()[:, None]
    torch.testing.assert_close(mask, expected)


def test_pixels_tokenizer_is_a_lossless_latent_of_the_pooled_frame(tmp_path):
    from meco_policy.model.tokenizer import load_tokenizer

    cfg = TokenizerConfig(kind="pixels", image_hw=(32, 32), latent_channels=12, hidden_channels=(8, 16),
                          pixel_factor=2)  # downsample 4: pool 2, then 2x2 blocks -> (12, 8, 8)
    frames = _frames(8)
    tok = train_tokenizer(frames, cfg, steps=5, batch_size=4)
    z = tok.encode(frames)
    assert z.shape == (8, 12, 8, 8)
    torch.testing.assert_close(z.mean((0, 2, 3)), torch.zeros(12), atol=1e-4, rtol=0)
    pooled = torch.nn.functional.avg_pool2d(torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0, 2)
    expect = torch.nn.functional.interpolate(pooled, scale_factor=2, mode="nearest").permute(0, 2, 3, 1)
    torch.testing.assert_close(tok.decode(z), expect, atol=1e-5, rtol=0)
    # one pixel changed moves exactly one latent cell
    moved = frames.copy()
    moved[0, 5, 9] = 255 - moved[0, 5, 9]
    diff = (tok.encode(moved[:1]) - z[:1]).abs().sum(1)[0]
    assert diff[5 // 4, 9 // 4] > 0 and int((diff > 0).sum()) == 1
    tok.save(tmp_path / "tok")
    again = load_tokenizer(tmp_path / "tok")
    assert type(again).__name__ == "PixelPatchTokenizer"
    torch.testing.assert_close(again.encode(frames), z)
