"""The cube localiser: one RGB frame -> the cube features of `state_targets` (positions in workspace units).

Conv features at a quarter of the resolution, a spatial soft-argmax per keypoint map (its expected image
position, with a peak strength saying how present it is), then an MLP to 3 x (x, y, z, sin 4yaw, cos 4yaw).
The soft-argmax keeps sub-cell position, which pooling and patch tokens lose. Pixel-coordinate channels are
appended to the input so the convs know where they are. Optionally the soft-argmax looks only near each
map's peak (`LocaliserConfig.peak_window`), the whole image's mean features may scale and shift the last
features (`LocaliserConfig.global_context`), and in the image frame keypoints 0-2 give the cubes' pixels directly
(`LocaliserConfig.cube_keypoints`). A ``camera``-frame localiser (`LocaliserConfig.frame`)
keeps its reference camera pose as a buffer and maps its output to the base frame with each frame's extrinsics
(`camera_frame`); an ``image``-frame one reads pixels and heights and lifts them with each frame's intrinsics and
extrinsics (`image_frame`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from torch import nn

from meco_policy.errors import ConfigError, ShapeError
from meco_policy.model.camera_frame import reference_to_base
from meco_policy.model.configuration_meco import LocaliserConfig
from meco_policy.model.image_frame import image_to_base
from meco_policy.model.state_targets import CUBE_FEATURE_DIM, FEATURES_PER_CUBE

WEIGHTS_FILE = "localiser.safetensors"


class CubeLocaliser(nn.Module):
    """(B, 3, H, W) float frames in [0, 1] -> (B, 15) cube features, in the environment's cube order, in its
    config's frame (`locate` gives them in the base frame)."""

    def __init__(self, config: LocaliserConfig | None = None) -> None:
        super().__init__()
        cfg = config or LocaliserConfig()
        if cfg.frame not in ("world", "camera", "image"):
            raise ConfigError(f"localiser.frame: a localiser is built in the world, camera or image frame, got {cfg.frame!r} "
                              "(training resolves 'auto' from its dataset)")
        if cfg.cube_keypoints and cfg.frame != "image":
            raise ConfigError(f"localiser.cube_keypoints: keypoints are cube pixels in the image frame only, got frame {cfg.frame!r}")
        self.frame = cfg.frame
        self.peak_window, self.cube_keypoints = cfg.peak_window, cfg.cube_keypoints
        self.peak_window_on = True  # training turns it off for its warm-up
        if cfg.frame == "camera":  # set by training; saved and loaded with the weights
            self.register_buffer("reference_extrinsics", torch.eye(4, dtype=torch.float64))
        c, k = cfg.channels, cfg.keypoints
        self.conv = nn.Sequential(  # no norm layers: they cost about 30 % more on CPU
            nn.Conv2d(5, c // 2, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(c // 2, c, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(c, c, 3, stride=1, padding=1), nn.ReLU(),
            nn.Conv2d(c, k, 3, stride=1, padding=1),
        )
        self.head = nn.Sequential(nn.Linear(3 * k, 256), nn.GELU(), nn.Linear(256, CUBE_FEATURE_DIM))
        self.context = None
        if cfg.global_context:  # per-channel scale and shift from the whole image's mean features
            self.context = nn.Linear(c, 2 * c)
            nn.init.zeros_(self.context.weight)  # starts as the plain localiser
            nn.init.zeros_(self.context.bias)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] -> (B, 15)."""
        return self.read(images)[0]

    def read(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 3, H, W) in [0, 1] -> (B, 15) features and (B, K, H / 4, W / 4) log-softmax of each keypoint map
        over its cells (the soft-argmax's weights)."""
        if images.ndim != 4 or images.shape[1] != 3:
            raise ShapeError(f"images: expected (B, 3, H, W), got {tuple(images.shape)}")
        b = images.shape[0]
        maps = self.keypoint_maps(images)
        k, gh, gw = maps.shape[1:]
        logits = maps.flatten(2)
        if self.peak_window and self.peak_window_on:
            logits = around_peak(logits, gh, gw, self.peak_window)
        log_attn = torch.log_softmax(logits, dim=-1).view(b, k, gh, gw)
        attn = log_attn.exp()
        gy = torch.linspace(-1, 1, gh, device=images.device).view(1, 1, gh, 1)
        gx = torch.linspace(-1, 1, gw, device=images.device).view(1, 1, 1, gw)
        kx, ky = (attn * gx).sum((2, 3)), (attn * gy).sum((2, 3))
        peak = maps.flatten(2).max(-1).values
        out = self.head(torch.cat([kx, ky, torch.tanh(peak / 10)], dim=1))
        if not self.cube_keypoints:
            return out, log_attn
        pixels = torch.stack([kx[:, :3], ky[:, :3]], dim=-1)  # (B, 3, 2): cube i's (u, v) is keypoint i's
        rest = torch.zeros(b, 3, FEATURES_PER_CUBE - 2, dtype=out.dtype, device=out.device)
        return out + torch.cat([pixels, rest], dim=-1).reshape(b, CUBE_FEATURE_DIM), log_attn

    def keypoint_maps(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] -> (B, K, H / 4, W / 4) keypoint map logits."""
        b, _, h, w = images.shape
        ys = torch.linspace(-1, 1, h, device=images.device).view(1, 1, h, 1).expand(b, 1, h, w)
        xs = torch.linspace(-1, 1, w, device=images.device).view(1, 1, 1, w).expand(b, 1, h, w)
        feats = self.conv[:-1](torch.cat([images, xs, ys], dim=1))
        if self.context is not None:
            scale, shift = self.context(feats.mean((2, 3))).chunk(2, dim=-1)
            feats = feats * (1 + scale[..., None, None]) + shift[..., None, None]
        return self.conv[-1](feats)

    @torch.no_grad()
    def locate(self, frames: np.ndarray, extrinsics: np.ndarray | None = None,
               intrinsics: np.ndarray | None = None) -> torch.Tensor:
        """uint8 (B, H, W, 3) frames -> (B, 15) cube features in the base frame (eval mode, no gradients).

        Args:
            frames: The camera's images.
            extrinsics: (B, 4, 4) camera-to-base poses of those images; needed in the ``camera`` and ``image``
                frames.
            intrinsics: (B, 3, 3) pinhole matrices at the frames' size; needed in the ``image`` frame.

        Raises:
            ShapeError: malformed frames, or a missing or non-finite calibration this localiser's frame needs.
        """
        features = self.eval()(frames_to_input(frames))
        if self.frame == "world":
            return features
        if extrinsics is None or (self.frame == "image" and intrinsics is None):
            needs = "pose" if self.frame == "camera" else "pose and intrinsics"
            raise ShapeError(f"calibration: this {self.frame}-frame localiser needs the camera {needs} of each frame "
                             "(obs['camera'][cam])")
        ext = _batched(extrinsics, (4, 4), len(frames))
        if self.frame == "camera":
            return reference_to_base(features, ext, self.reference_extrinsics)
        lifted = image_to_base(features, _batched(intrinsics, (3, 3), len(frames)), ext, frames.shape[1:3])
        return lifted.to(features.dtype)


def around_peak(logits: torch.Tensor, height: int, width: int, radius: int) -> torch.Tensor:
    """(B, K, height * width) map logits -> the same with every cell farther than `radius` cells (in either
    axis) from its map's largest one set to -inf."""
    peak = logits.argmax(dim=-1, keepdim=True)  # (B, K, 1)
    rows = torch.arange(height, device=logits.device).repeat_interleave(width)
    cols = torch.arange(width, device=logits.device).repeat(height)
    near = ((rows - peak // width).abs() <= radius) & ((cols - peak % width).abs() <= radius)
    return logits.masked_fill(~near, float("-inf"))


def _batched(matrix: np.ndarray, shape: tuple[int, int], batch: int) -> torch.Tensor:
    """`matrix` as float64 (batch, *shape): one matrix serves the whole batch."""
    t = torch.as_tensor(np.asarray(matrix, dtype=np.float64))
    return t.expand(batch, *shape) if t.shape == shape else t


def frames_to_input(frames: np.ndarray) -> torch.Tensor:
    """uint8 (B, H, W, 3) -> float (B, 3, H, W) in [0, 1]."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ShapeError(f"frames: expected uint8 (B, H, W, 3), got {frames.dtype} {frames.shape}")
    return torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float() / 255.0


def save_localiser(net: CubeLocaliser, path: Path) -> None:
    """Write the weights to `path` (safetensors, its frame and readout options in the metadata), through a
    temporary file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    meta = {"frame": net.frame, "peak_window": str(net.peak_window), "cube_keypoints": str(net.cube_keypoints).lower()}
    save_file({k: v.detach().contiguous() for k, v in net.state_dict().items()}, str(tmp), metadata=meta)
    tmp.replace(path)


def stored_frame(path: Path) -> str:
    """The frame of the localiser weights at `path`: their metadata's, or for files written before it was stored,
    ``camera`` when they hold a reference pose and ``world`` otherwise (an ``image`` one needs its config)."""
    with safe_open(str(path), "pt") as f:
        meta = f.metadata() or {}
        return meta.get("frame") or ("camera" if "reference_extrinsics" in f.keys() else "world")


def stored_config(path: Path) -> LocaliserConfig:
    """The localiser config that rebuilds the weights at `path`: widths from their shapes, frame and readout
    options from their metadata (`stored_frame`; files from before the options were stored read at defaults)."""
    with safe_open(str(path), "pt") as f:
        meta = f.metadata() or {}
        channels, keypoints = f.get_slice("conv.2.weight").get_shape()[0], f.get_slice("conv.6.weight").get_shape()[0]
        context = "context.weight" in f.keys()
    return LocaliserConfig(channels=channels, keypoints=keypoints, frame=stored_frame(path),
                           peak_window=int(meta.get("peak_window", 0)),
                           cube_keypoints=meta.get("cube_keypoints", "false") == "true", global_context=context)


def load_localiser(path: Path, config: LocaliserConfig) -> CubeLocaliser:
    """A localiser of `config` with the weights at `path`, in eval mode (strict key and shape check)."""
    net = CubeLocaliser(config)
    net.load_state_dict(load_file(str(path)))
    return net.eval()
