"""Frozen-encoder cache: tokenizer latents and teacher geometry tokens of every dataset frame.

The tokenizer and the geometry teacher are frozen during policy training, so each frame is encoded
once and the training loop only gathers rows. The cache lives next to the dataset:

    <dataset>/.cache/frames-<key>.safetensors   tensors (see `FrameCache`)
    <dataset>/.cache/frames-<key>.json          metadata (episode list, tasks, key parts)

and the key hashes the tokenizer weights, the teacher name, the camera, the instruction vocabulary
and the episode files' names and sizes, so retraining the tokenizer or adding episodes
invalidates it automatically.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from meco_envs.dataset import episode_info, list_episodes, read_episode
from meco_envs.progress import refresh_interval
from meco_policy.errors import MecoPolicyError
from meco_policy.model.state_targets import state_head_targets
from meco_policy.pipeline.atomic import atomic_write_json

CACHE_DIR = ".cache"
ENCODE_CHUNK = 64  # frames per encoder call; bounds peak memory on CPU

EncodeFn = Callable[[np.ndarray], torch.Tensor]
"""uint8 (N, H, W, 3) frames -> float (N, N_patch, D_lat) latent tokens."""
TeacherFn = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], tuple[torch.Tensor, torch.Tensor]]
"""(pixels (N, H, W, 3) uint8, depth (N, H, W) m, intrinsics (3, 3), extrinsics (N, 4, 4))
-> tokens (N, N_patch, D_geo), valid (N, N_patch)."""


class CacheError(MecoPolicyError):
    """The dataset cannot be encoded into a frame cache."""


@dataclass(frozen=True)
class FrameCache:
    """Per-frame encoded dataset. F = total frames over all E episodes.

    Attributes:
        latents: (F, N_patch, D_lat) float32 tokenizer latent tokens.
        geometry: (F, N_patch, D_geo) float32 teacher tokens.
        geometry_valid: (F, N_patch) bool, False where the teacher has no valid geometry.
        agent_pos: (F, 7) float32 raw state (rad, m).
        action: (F, 7) float32 raw action (rad, m).
        cube_targets: (F, 15) float32 privileged cube features (`state_targets.state_head_targets`), or
            (F, 0) when an episode was recorded without ``obs/environment_state``.
        instruction_ids: (E, L) int64 tokenised instruction per episode.
        episode_start: (E,) int64 global frame index of each episode's step 0.
        episode_length: (E,) int64 steps per episode.
        tasks: instruction string per episode.
        episode_index: dataset episode index per episode.
        key: cache key (hex).
    """

    latents: torch.Tensor
    geometry: torch.Tensor
    geometry_valid: torch.Tensor
    agent_pos: torch.Tensor
    action: torch.Tensor
    cube_targets: torch.Tensor
    instruction_ids: torch.Tensor
    episode_start: np.ndarray
    episode_length: np.ndarray
    tasks: tuple[str, ...]
    episode_index: tuple[int, ...]
    key: str

    @property
    def num_episodes(self) -> int:
        return len(self.tasks)


def cache_key(episode_files: Sequence[Path], parts: dict) -> str:
    """Hash of the episode files (names and sizes) and the encoder identity in `parts`."""
    h = hashlib.sha256(json.dumps(parts, sort_keys=True).encode())
    for p in episode_files:
        h.update(f"{p.name}:{p.stat().st_size}".encode())
    return h.hexdigest()[:16]


def file_hash(path: Path) -> str:
    """sha256 of a file (e.g. tokenizer weights), first 16 hex digits."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def _encode_in_chunks(fn: Callable, *arrays: np.ndarray):
    outs = []
    for s in range(0, arrays[0].shape[0], ENCODE_CHUNK):
        with torch.no_grad():
            outs.append(fn(*(a[s:s + ENCODE_CHUNK] for a in arrays)))
    if isinstance(outs[0], tuple):
        return tuple(torch.cat([o[i] for o in outs]) for i in range(len(outs[0])))
    return torch.cat(outs)


def _encode_episode(path: Path, camera: str, encode: EncodeFn, teacher: TeacherFn | None) -> dict:
    info = episode_info(path)
    if camera not in info.cameras:
        raise CacheError(f"{path.name}: no camera {camera!r} (has {list(info.cameras)})")
    if teacher is not None and camera not in info.depth_cameras:
        raise CacheError(f"{path.name}: the geometry teacher needs /obs/depth/{camera}, which is missing")
    geometry_fields = ("depth", "intrinsics", "extrinsics") if teacher is not None else ()
    arrays = read_episode(path, ("pixels", "agent_pos", "action", *geometry_fields), camera,
                          optional=("environment_state",))
    pixels = arrays["pixels"]
    out = {
        "agent_pos": torch.from_numpy(arrays["agent_pos"].astype(np.float32)),
        "action": torch.from_numpy(arrays["action"].astype(np.float32)),
        "task": str(info.attrs["task"]),
        "episode_index": int(info.attrs["episode_index"]),
        "cube_targets": (state_head_targets(arrays["environment_state"])
                         if "environment_state" in arrays else None),
    }
    if teacher is not None:
        depth, intr, extr = arrays["depth"], arrays["intrinsics"], arrays["extrinsics"]
    out["latents"] = _encode_in_chunks(encode, pixels).float()
    n = out["latents"].shape[0]
    if teacher is not None:
        geo, valid = _encode_in_chunks(lambda px, d, e: teacher(px, d, intr, e), pixels, depth, extr)
        out["geometry"], out["geometry_valid"] = geo.float(), valid.bool()
    else:
        # Variants without a 4D expert never read geometry; keep zero-width placeholders.
        out["geometry"] = torch.zeros(n, out["latents"].shape[1], 0)
        out["geometry_valid"] = torch.zeros(n, out["latents"].shape[1], dtype=torch.bool)
    return out


def build_cache(
    episode_files: Sequence[Path],
    camera: str,
    encode: EncodeFn,
    teacher: TeacherFn | None,
    tokenize: Callable[[str], torch.Tensor],
    key: str,
) -> FrameCache:
    """Encode every frame of the given episode files."""
    if not episode_files:
        raise CacheError("episode_files: expected at least one episode file")
    from tqdm import tqdm

    eps = [_encode_episode(Path(p), camera, encode, teacher)
           for p in tqdm(episode_files, desc="encode frames", unit="ep", mininterval=refresh_interval())]
    lengths = np.array([e["latents"].shape[0] for e in eps], dtype=np.int64)
    ids = [torch.as_tensor(tokenize(e["task"]), dtype=torch.long).reshape(-1) for e in eps]
    width = max(len(i) for i in ids)
    if any(len(i) != width for i in ids):
        raise CacheError("tokenize: instructions must tokenise to one fixed length (pad inside the tokenizer)")
    return FrameCache(
        latents=torch.cat([e["latents"] for e in eps]),
        geometry=torch.cat([e["geometry"] for e in eps]),
        geometry_valid=torch.cat([e["geometry_valid"] for e in eps]),
        agent_pos=torch.cat([e["agent_pos"] for e in eps]),
        action=torch.cat([e["action"] for e in eps]),
        cube_targets=(torch.zeros(int(lengths.sum()), 0) if any(e["cube_targets"] is None for e in eps)
                      else torch.cat([e["cube_targets"] for e in eps])),
        instruction_ids=torch.stack(ids),
        episode_start=np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64),
        episode_length=lengths,
        tasks=tuple(e["task"] for e in eps),
        episode_index=tuple(e["episode_index"] for e in eps),
        key=key,
    )


_TENSORS = ("latents", "geometry", "geometry_valid", "agent_pos", "action", "cube_targets", "instruction_ids")


def save_cache(cache: FrameCache, folder: Path) -> Path:
    """Write the cache to `folder/frames-<key>.{safetensors,json}`; returns the tensor file."""
    folder.mkdir(parents=True, exist_ok=True)
    stem = folder / f"frames-{cache.key}"
    tmp = stem.with_name(stem.name + ".tmp.safetensors")
    save_file({k: getattr(cache, k).contiguous() for k in _TENSORS}, str(tmp))
    tmp.replace(stem.with_suffix(".safetensors"))
    atomic_write_json(stem.with_suffix(".json"), {
        "key": cache.key, "tasks": list(cache.tasks), "episode_index": list(cache.episode_index),
        "episode_length": cache.episode_length.tolist(),
    })
    return stem.with_suffix(".safetensors")


def load_cache(folder: Path, key: str) -> FrameCache | None:
    """Load the cache with `key` from `folder`, or None if it is not there."""
    stem = folder / f"frames-{key}"
    if not (stem.with_suffix(".safetensors").is_file() and stem.with_suffix(".json").is_file()):
        return None
    meta = json.loads(stem.with_suffix(".json").read_text())
    t = load_file(str(stem.with_suffix(".safetensors")))
    lengths = np.asarray(meta["episode_length"], dtype=np.int64)
    return FrameCache(
        **{k: t[k] for k in _TENSORS},
        episode_start=np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64),
        episode_length=lengths, tasks=tuple(meta["tasks"]), episode_index=tuple(meta["episode_index"]), key=key,
    )


def get_or_build_cache(
    dataset_dir: Path,
    camera: str,
    encode: EncodeFn,
    teacher: TeacherFn | None,
    tokenize: Callable[[str], torch.Tensor],
    key_parts: dict,
) -> FrameCache:
    """Load the dataset's frame cache for these encoders, building and saving it if missing."""
    files = list_episodes(dataset_dir)
    if not files:
        raise CacheError(f"{dataset_dir}: no episode_*.h5 files")
    key = cache_key(files, {**key_parts, "camera": camera, "teacher_on": teacher is not None, "cube_targets": 1})
    folder = Path(dataset_dir) / CACHE_DIR
    cache = load_cache(folder, key)
    if cache is None:
        cache = build_cache(files, camera, encode, teacher, tokenize, key)
        save_cache(cache, folder)
    return cache
