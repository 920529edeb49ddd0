"""Frozen video tokenizer standing in for the Wan2.2 VAE at CPU scale.

:class:`VideoTokenizer` is the interface the model relies on (frames <-> latent maps of a fixed shape); a larger
pretrained VAE can implement it. :class:`ConvAutoencoderTokenizer` is trained once on dataset frames with
:func:`train_tokenizer`; :class:`PixelPatchTokenizer` has no weights (pooled pixel blocks). Both standardise
their latents per channel with statistics from the dataset frames and are then frozen. :func:`patchify` turns a
latent map into the tokens of one video slot.
"""

from __future__ import annotations

import abc
import json
import math
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn

from meco_policy.errors import CheckpointError, ShapeError
from meco_policy.model.configuration_meco import TokenizerConfig

WEIGHTS_FILE, CONFIG_FILE = "tokenizer.safetensors", "tokenizer.json"


# ------------------------------------------------------------------------------------------ patch tokens
def patchify(latents: torch.Tensor, patch_size: int) -> torch.Tensor:
    """Latent map -> tokens, row-major over the patch grid.

    Args:
        latents: (B, C, h, w), h and w divisible by ``patch_size``.
        patch_size: p.

    Returns:
        (B, (h / p) * (w / p), C * p * p).
    """
    b, c, h, w = latents.shape
    p = patch_size
    if h % p or w % p:
        raise ShapeError(f"latents: spatial size {h}x{w} is not divisible by patch_size {p}")
    x = latents.reshape(b, c, h // p, p, w // p, p)  # (B, C, gh, p, gw, p)
    x = x.permute(0, 2, 4, 1, 3, 5)  # (B, gh, gw, C, p, p)
    return x.reshape(b, (h // p) * (w // p), c * p * p)


def unpatchify(tokens: torch.Tensor, patch_size: int, latent_shape: tuple[int, int, int]) -> torch.Tensor:
    """Inverse of :func:`patchify`: (B, N, C p p) -> (B, C, h, w) for ``latent_shape`` (C, h, w)."""
    c, h, w = latent_shape
    p = patch_size
    b, n, d = tokens.shape
    if n != (h // p) * (w // p) or d != c * p * p:
        raise ShapeError(f"tokens: expected (B, {(h // p) * (w // p)}, {c * p * p}), got {tuple(tokens.shape)}")
    x = tokens.reshape(b, h // p, w // p, c, p, p).permute(0, 3, 1, 4, 2, 5)  # (B, C, gh, p, gw, p)
    return x.reshape(b, c, h, w)


def frames_to_tensor(frames: np.ndarray | torch.Tensor, image_hw: tuple[int, int]) -> torch.Tensor:
    """uint8 (B, H, W, 3) in [0, 255] or float (B, H, W, 3) in [0, 1] -> float (B, 3, H, W) in [-1, 1]."""
    x = torch.as_tensor(frames)
    if x.dim() != 4 or x.shape[-1] != 3 or tuple(x.shape[1:3]) != tuple(image_hw):
        raise ShapeError(f"frames: expected (B, {image_hw[0]}, {image_hw[1]}, 3), got {tuple(x.shape)}")
    x = x.to(torch.float32) / 255.0 if x.dtype == torch.uint8 else x.to(torch.float32)
    return x.permute(0, 3, 1, 2) * 2.0 - 1.0


# ----------------------------------------------------------------------------------------------- interface
class VideoTokenizer(abc.ABC):
    """Frames <-> standardised latent maps of shape ``latent_shape`` (C, h, w)."""

    latent_shape: tuple[int, int, int]

    @abc.abstractmethod
    def encode(self, frames: np.ndarray | torch.Tensor) -> torch.Tensor:
        """uint8 (B, H, W, 3) or float [0, 1] frames -> (B, C, h, w) float latents."""

    @abc.abstractmethod
    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """(B, C, h, w) latents -> (B, H, W, 3) float frames in [0, 1]."""

    def encode_tokens(self, frames: np.ndarray | torch.Tensor, patch_size: int) -> torch.Tensor:
        """Frames -> (B, N_patch, C p p) video tokens."""
        return patchify(self.encode(frames), patch_size)

    def decode_tokens(self, tokens: torch.Tensor, patch_size: int) -> torch.Tensor:
        """(B, N_patch, C p p) video tokens -> (B, H, W, 3) frames in [0, 1]."""
        return self.decode(unpatchify(tokens, patch_size, self.latent_shape))


# ------------------------------------------------------------------------------------------ autoencoder
def _stage(c_in: int, c_out: int, down: bool) -> nn.Sequential:
    resample = (nn.Conv2d(c_in, c_out, 4, stride=2, padding=1) if down
                else nn.ConvTranspose2d(c_in, c_out, 4, stride=2, padding=1))
    return nn.Sequential(resample, nn.GELU(), nn.Conv2d(c_out, c_out, 3, padding=1), nn.GELU())


class _StandardisedTokenizer(nn.Module, VideoTokenizer):
    """Shared by both tokenizers: raw latents standardised per channel, freeze, save and load."""

    def __init__(self, config: TokenizerConfig) -> None:
        super().__init__()
        self.config = config
        self.latent_shape = (config.latent_channels, *config.latent_hw)
        self.register_buffer("latent_mean", torch.zeros(config.latent_channels))
        self.register_buffer("latent_std", torch.ones(config.latent_channels))

    def _raw_encode(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) in [-1, 1] -> raw latents (B, C, h, w)."""
        raise NotImplementedError

    def _raw_decode(self, z: torch.Tensor) -> torch.Tensor:
        """Raw latents (B, C, h, w) -> (B, 3, H, W) in [-1, 1]."""
        raise NotImplementedError

    def encode(self, frames: np.ndarray | torch.Tensor) -> torch.Tensor:
        """uint8/float frames (B, H, W, 3) -> standardised latents (B, C, h, w)."""
        device = self.latent_mean.device
        z = self._raw_encode(frames_to_tensor(frames, self.config.image_hw).to(device))
        return (z - self.latent_mean.view(1, -1, 1, 1)) / self.latent_std.view(1, -1, 1, 1)

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """Standardised latents (B, C, h, w) -> frames (B, H, W, 3) in [0, 1]."""
        if tuple(latents.shape[1:]) != self.latent_shape:
            raise ShapeError(f"latents: expected (B, {self.latent_shape}), got {tuple(latents.shape)}")
        z = latents * self.latent_std.view(1, -1, 1, 1) + self.latent_mean.view(1, -1, 1, 1)
        return ((self._raw_decode(z).permute(0, 2, 3, 1) + 1.0) / 2.0).clamp(0.0, 1.0)

    def freeze(self) -> "_StandardisedTokenizer":
        """Stop gradients and switch to eval mode; returns self."""
        self.requires_grad_(False)
        return self.eval()

    def save(self, directory: str | Path) -> None:
        """Write ``tokenizer.safetensors`` and ``tokenizer.json`` (config) into ``directory``."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        save_file({k: v.detach().contiguous().cpu() for k, v in self.state_dict().items()},
                  str(directory / WEIGHTS_FILE))
        cfg = {"kind": self.config.kind, "image_hw": list(self.config.image_hw),
               "latent_channels": self.config.latent_channels, "hidden_channels": list(self.config.hidden_channels),
               "pixel_factor": self.config.pixel_factor}
        (directory / CONFIG_FILE).write_text(json.dumps(cfg, indent=2))

    @classmethod
    def load(cls, directory: str | Path, device: torch.device | str = "cpu") -> "_StandardisedTokenizer":
        """Load a tokenizer written by :meth:`save` (of the kind its config names), frozen."""
        return load_tokenizer(directory, device)


class ConvAutoencoderTokenizer(_StandardisedTokenizer):
    """Conv autoencoder with ``len(hidden_channels)`` stride-2 stages; latents standardised per channel.

    Args:
        config: Image size, latent channels and stage widths.
    """

    def __init__(self, config: TokenizerConfig) -> None:
        super().__init__(config)
        widths = list(config.hidden_channels)
        down = [_stage(c_in, c_out, True) for c_in, c_out in zip([3] + widths[:-1], widths)]
        self.encoder = nn.Sequential(*down, nn.Conv2d(widths[-1], config.latent_channels, 1))
        rev = widths[::-1]
        up = [_stage(c_in, c_out, False) for c_in, c_out in zip(rev, rev[1:] + [rev[-1]])]
        self.decoder = nn.Sequential(nn.Conv2d(config.latent_channels, rev[0], 3, padding=1), nn.GELU(), *up,
                                     nn.Conv2d(rev[-1], 3, 3, padding=1))

    def _raw_encode(self, x: torch.Tensor) -> torch.Tensor:
        return self.encoder(x)

    def _raw_decode(self, z: torch.Tensor) -> torch.Tensor:
        return self.decoder(z)


class PixelPatchTokenizer(_StandardisedTokenizer):
    """No weights: the average-pooled frame, each ``pixel_factor``-square block stacked into one latent cell.

    Args:
        config: A ``kind="pixels"`` tokenizer config.
    """

    def __init__(self, config: TokenizerConfig) -> None:
        if config.kind != "pixels":
            raise CheckpointError(f"PixelPatchTokenizer needs tokenizer.kind 'pixels', got {config.kind!r}")
        super().__init__(config)
        self.pool = config.downsample // config.pixel_factor

    def _raw_encode(self, x: torch.Tensor) -> torch.Tensor:
        return F.pixel_unshuffle(F.avg_pool2d(x, self.pool), self.config.pixel_factor)

    def _raw_decode(self, z: torch.Tensor) -> torch.Tensor:
        return F.interpolate(F.pixel_shuffle(z, self.config.pixel_factor), scale_factor=self.pool, mode="nearest")


_KINDS: dict[str, type[_StandardisedTokenizer]] = {"conv": ConvAutoencoderTokenizer, "pixels": PixelPatchTokenizer}


def build_tokenizer(config: TokenizerConfig) -> _StandardisedTokenizer:
    """An untrained tokenizer of the kind ``config.kind`` names."""
    return _KINDS[config.kind](config)


def load_tokenizer(directory: str | Path, device: torch.device | str = "cpu") -> _StandardisedTokenizer:
    """Load a tokenizer folder written by ``save``, frozen."""
    directory = Path(directory)
    weights, cfg_path = directory / WEIGHTS_FILE, directory / CONFIG_FILE
    if not weights.is_file() or not cfg_path.is_file():
        raise CheckpointError(f"tokenizer: expected {WEIGHTS_FILE} and {CONFIG_FILE} in {directory}")
    raw = json.loads(cfg_path.read_text())
    try:
        config = TokenizerConfig(kind=raw.get("kind", "conv"), image_hw=tuple(raw["image_hw"]),
                                 latent_channels=raw["latent_channels"], hidden_channels=tuple(raw["hidden_channels"]),
                                 pixel_factor=raw.get("pixel_factor", TokenizerConfig.pixel_factor))
    except (KeyError, TypeError) as exc:
        raise CheckpointError(f"tokenizer: {cfg_path} is not a tokenizer config: {exc!r}") from exc
    model = build_tokenizer(config)
    try:
        model.load_state_dict(load_file(str(weights)))
    except RuntimeError as exc:
        raise CheckpointError(f"tokenizer: {weights} does not match {cfg_path}: {exc}") from exc
    return model.to(device).freeze()


@torch.no_grad()
def _latent_statistics(model: _StandardisedTokenizer, frames: torch.Tensor, batch_size: int) -> None:
    device = model.latent_mean.device
    total, total_sq, count = 0.0, 0.0, 0
    for start in range(0, frames.shape[0], batch_size):
        z = model._raw_encode(frames_to_tensor(frames[start:start + batch_size], model.config.image_hw).to(device))
        total = total + z.sum((0, 2, 3))
        total_sq = total_sq + (z * z).sum((0, 2, 3))
        count += z.shape[0] * z.shape[2] * z.shape[3]
    mean = total / count
    model.latent_mean.copy_(mean)
    model.latent_std.copy_((total_sq / count - mean**2).clamp_min(1e-8).sqrt())


FOREGROUND_THRESHOLD = 0.1
"""Largest channel difference from the median frame ([-1, 1] units, about 13 of 255) that is still background."""


def _median_frame(frames: torch.Tensor, max_frames: int = 2000) -> torch.Tensor:
    """Per-pixel median (1, H, W, 3) of up to `max_frames` evenly spaced frames: the static scene."""
    step = max(1, frames.shape[0] // max_frames)
    return frames[::step].median(dim=0, keepdim=True).values


def foreground_mask(target: torch.Tensor, background: torch.Tensor) -> torch.Tensor:
    """1 where a (B, 3, H, W) frame differs from the (1, 3, H, W) background by more than the threshold."""
    return ((target - background).abs().amax(dim=1, keepdim=True) > FOREGROUND_THRESHOLD).float()


def train_tokenizer(
    frames: np.ndarray | torch.Tensor,
    config: TokenizerConfig,
    steps: int = 2000,
    batch_size: int = 32,
    lr: float = 1e-3,
    seed: int = 0,
    device: torch.device | str = "cpu",
    log: Callable[[int, float], None] | None = None,
) -> _StandardisedTokenizer:
    """Train the autoencoder on dataset frames, then freeze it.

    The loss is a squared error on [-1, 1] pixels, weighted ``1 + config.foreground_weight`` where a pixel
    differs from the frames' per-pixel median (`foreground_mask`); AdamW, cosine LR.

    Args:
        frames: uint8 (N, H, W, 3) training frames.
        config: Tokenizer configuration (its ``image_hw`` must match the frames).
        steps: Optimisation steps.
        batch_size: Frames per step.
        lr: Peak learning rate.
        seed: Seeds the initialisation and the batch order.
        device: Training device.
        log: Optional callback ``log(step, loss)`` called every 100 steps and at the end.

    Returns:
        The frozen tokenizer with latent statistics computed on ``frames``.
    """
    frames = torch.as_tensor(frames)
    frames_to_tensor(frames[:1], config.image_hw)  # validates the shape once
    generator = torch.Generator().manual_seed(seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = build_tokenizer(config).to(device)
    if not any(True for _ in model.parameters()):  # the pixels tokenizer: only its statistics to compute
        model.eval()
        _latent_statistics(model, frames, batch_size)
        return model.freeze()
    optimizer = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: 0.5 * (1 + math.cos(math.pi * s / steps)))
    # The median frame and the mask only matter when the foreground is weighted.
    background = (frames_to_tensor(_median_frame(frames), config.image_hw).to(device)
                  if config.foreground_weight > 0 else None)
    model.train()
    for step in range(steps):
        index = torch.randint(0, frames.shape[0], (batch_size,), generator=generator)
        target = frames_to_tensor(frames[index], config.image_hw).to(device)
        sq_error = (model._raw_decode(model._raw_encode(target)) - target) ** 2
        if background is not None:
            sq_error = (1.0 + config.foreground_weight * foreground_mask(target, background)) * sq_error
        loss = sq_error.mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        schedule.step()
        if log is not None and (step % 100 == 0 or step == steps - 1):
            log(step, float(loss.detach()))
    model.eval()
    _latent_statistics(model, frames, batch_size)
    return model.freeze()
