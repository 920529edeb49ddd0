"""The frozen encoders of a run: video tokenizer, geometry teacher and instruction tokenizer.

The same `RunEncoders.encode` serves the training frame cache and the deployed policy, so both see identical
tokens. A checkpoint folder carries the tokenizer files (`TOKENIZER_FILE`, `TOKENIZER_CONFIG_FILE`) next to its
weights.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from meco_policy.model.configuration_meco import MecoConfig
from meco_policy.model.geometry_teacher import TeacherFrames, build_teacher
from meco_policy.model.language import WordHashTokenizer
from meco_policy.model.tokenizer import CONFIG_FILE as TOKENIZER_CONFIG_FILE
from meco_policy.model.tokenizer import WEIGHTS_FILE as TOKENIZER_FILE
from meco_policy.model.tokenizer import load_tokenizer

__all__ = ["TOKENIZER_CONFIG_FILE", "TOKENIZER_FILE", "RunEncoders", "make_encoders"]


@dataclass
class RunEncoders:
    """The frozen tokenizer, geometry teacher and instruction tokenizer of a model config."""

    tokenizer: "torch.nn.Module"
    teacher: "object | None"
    words: "object"
    patch_size: int

    def encode(self, frames: np.ndarray) -> torch.Tensor:
        """uint8 (N, H, W, 3) -> (N, N_patch, D_lat) video tokens."""
        with torch.no_grad():
            return self.tokenizer.encode_tokens(frames, self.patch_size).float().cpu()

    def geometry(self, pixels: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray):
        """N frames (uint8 (N, H, W, 3), depth (N, H, W) m, intrinsics (3, 3), camera-to-world (N, 4, 4))
        -> teacher tokens (N, N_patch, D_geo), valid (N, N_patch); each frame is its own sequence."""
        n = depth.shape[0]
        frames = TeacherFrames(
            pixels=torch.as_tensor(pixels)[:, None], depth=torch.as_tensor(depth, dtype=torch.float32)[:, None],
            intrinsics=torch.as_tensor(intrinsics).expand(n, 3, 3), extrinsics=torch.as_tensor(extrinsics)[:, None])
        with torch.no_grad():
            out = self.teacher.encode(frames)
        return out.tokens[:, 0].float().cpu(), out.valid[:, 0].bool().cpu()

    def tokenize(self, text: str) -> torch.Tensor:
        return self.words.encode(text)


def make_encoders(model_cfg: MecoConfig, tokenizer_folder: Path, with_teacher: bool = True) -> RunEncoders:
    """Load the frozen encoders of a model config (teacher only when requested)."""
    tok = load_tokenizer(tokenizer_folder)
    teacher = None
    if with_teacher:
        teacher = build_teacher(model_cfg)
    return RunEncoders(tok, teacher, WordHashTokenizer(model_cfg.language), model_cfg.slots.patch_size)
