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
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from meco_envs.dataset import episode_info, list_episodes, read_episode
from meco_policy.checkpoint import atomic_write_json
from meco_policy.errors import MecoPolicyError
from meco_policy.state_targets import state_head_targets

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
           for p in tqdm(episode_files, desc="encode frames", unit="ep", mininterval=5)]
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


# ------------------------------------------------------------------------------------------ run assets
# The frozen encoders of a run and how the dataset, tokenizer and cache are found or built. The same
# `RunEncoders.encode` serves the training cache and the deployed policy, so both see identical tokens.
from meco_policy.tokenizer import CONFIG_FILE as TOKENIZER_CONFIG_FILE  # noqa: E402
from meco_policy.tokenizer import WEIGHTS_FILE as TOKENIZER_FILE  # noqa: E402

TOKENIZER_MAX_FRAMES = 8000  # frames sampled for tokenizer training (bounds memory: 8000 x 96 x 96 x 3 B = 221 MB)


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
        from meco_policy.geometry_teacher import TeacherFrames

        n = depth.shape[0]
        frames = TeacherFrames(
            pixels=torch.as_tensor(pixels)[:, None], depth=torch.as_tensor(depth, dtype=torch.float32)[:, None],
            intrinsics=torch.as_tensor(intrinsics).expand(n, 3, 3), extrinsics=torch.as_tensor(extrinsics)[:, None])
        with torch.no_grad():
            out = self.teacher.encode(frames)
        return out.tokens[:, 0].float().cpu(), out.valid[:, 0].bool().cpu()

    def tokenize(self, text: str) -> torch.Tensor:
        return self.words.encode(text)


def tokenizer_dir(dataset_dir: Path, model_cfg, steps: int) -> Path:
    """Where the dataset's tokenizer for this tokenizer config and training length lives."""
    ident = json.dumps({"tokenizer": model_cfg.to_dict()["tokenizer"], "steps": steps}, sort_keys=True)
    return Path(dataset_dir) / CACHE_DIR / f"tokenizer-{hashlib.sha256(ident.encode()).hexdigest()[:12]}"


def episode_dir(dataset_dir: Path) -> Path:
    """The episode folder training reads: `dataset_dir`, or for a LeRobot v3 dataset its converted copy."""
    from meco_envs.export_lerobot import converted_folder, is_lerobot_dataset

    return converted_folder(dataset_dir) if is_lerobot_dataset(dataset_dir) else Path(dataset_dir)


def ensure_dataset(dataset_dir: Path, env_id: str, episodes: int, seed: int, quiet: bool = False) -> Path:
    """Collect `episodes` expert demonstrations of `env_id` into `dataset_dir` unless it has episodes.

    A LeRobot v3 dataset (``meta/info.json``) is converted once into `episode_dir` instead.
    Returns the episode folder.
    """
    from meco_envs.export_lerobot import ensure_converted, is_lerobot_dataset

    if is_lerobot_dataset(dataset_dir):
        return ensure_converted(dataset_dir, quiet=quiet)
    if Path(dataset_dir).is_dir() and list_episodes(dataset_dir):
        return Path(dataset_dir)
    from meco_envs.collect import CollectConfig, collect

    if not quiet:
        print(f"collecting {episodes} demonstrations of {env_id} into {dataset_dir}")
    workers = max(1, min(2, os.cpu_count() or 1))
    collect(CollectConfig(env_id=env_id, episodes=episodes, out=str(dataset_dir), seed=seed, workers=workers))
    return Path(dataset_dir)


def _sample_frames(dataset_dir: Path, camera: str, max_frames: int, seed: int) -> np.ndarray:
    files = list_episodes(dataset_dir)
    lengths = [episode_info(p).length for p in files]
    stride = max(1, int(np.ceil(sum(lengths) / max_frames)))
    offset = int(np.random.default_rng(seed).integers(stride))
    frames = [read_episode(p, ("pixels",), camera, steps=slice(offset, None, stride))["pixels"] for p in files]
    return np.concatenate(frames)


def ensure_tokenizer(dataset_dir: Path, model_cfg, camera: str, steps: int, seed: int, batch_size: int = 16,
                     quiet: bool = False) -> Path:
    """Train and save the dataset's video tokenizer unless it exists; returns its folder."""
    from meco_policy.tokenizer import train_tokenizer

    folder = tokenizer_dir(dataset_dir, model_cfg, steps)
    if (folder / TOKENIZER_FILE).is_file() and (folder / TOKENIZER_CONFIG_FILE).is_file():
        return folder
    frames = _sample_frames(Path(dataset_dir), camera, TOKENIZER_MAX_FRAMES, seed)
    if tuple(frames.shape[1:3]) != tuple(model_cfg.tokenizer.image_hw):
        raise CacheError(f"dataset frames are {frames.shape[1:3]}, the tokenizer expects "
                         f"{tuple(model_cfg.tokenizer.image_hw)} (set tokenizer.image_hw or re-collect)")
    log = None if quiet else (lambda s, loss: print(f"tokenizer step {s}: mse {loss:.4f}"))
    tok = train_tokenizer(frames, model_cfg.tokenizer, steps=steps, batch_size=batch_size, seed=seed, log=log)
    tmp = folder.with_name(folder.name + ".tmp")
    tok.save(tmp)
    tmp.replace(folder)
    return folder


def make_encoders(model_cfg, tokenizer_folder: Path, with_teacher: bool = True) -> RunEncoders:
    """Load the frozen encoders of a model config (teacher only when requested)."""
    from meco_policy.language import WordHashTokenizer
    from meco_policy.tokenizer import load_tokenizer

    tok = load_tokenizer(tokenizer_folder)
    teacher = None
    if with_teacher:
        from meco_policy.geometry_teacher import build_teacher

        teacher = build_teacher(model_cfg)
    return RunEncoders(tok, teacher, WordHashTokenizer(model_cfg.language), model_cfg.slots.patch_size)


def dataset_cache(dataset_dir: Path, model_cfg, camera: str, tokenizer_steps: int) -> FrameCache:
    """The frame cache of a dataset for this model config's tokenizer and teacher (built if missing)."""
    folder = tokenizer_dir(dataset_dir, model_cfg, tokenizer_steps)
    has_depth = check_teacher_input(Path(dataset_dir), model_cfg, camera)
    enc = make_encoders(model_cfg, folder, with_teacher=has_depth)
    parts = {"tokenizer": file_hash(folder / TOKENIZER_FILE), "patch": model_cfg.slots.patch_size,
             "teacher": model_cfg.to_dict()["teacher"], "language": model_cfg.to_dict()["language"]}
    return get_or_build_cache(Path(dataset_dir), camera, enc.encode, enc.geometry if has_depth else None,
                              enc.tokenize, parts)


def check_teacher_input(dataset_dir: Path, model_cfg, camera: str) -> bool:
    """Whether the dataset has depth for `camera` (its first episode); the teacher runs exactly then.

    Datasets with depth always get teacher tokens (one cache for every variant). One without depth (converted
    from LeRobot) serves only variants without the 4D expert.

    Raises:
        CacheError: The variant has the 4D expert and the dataset has no depth.
    """
    files = list_episodes(dataset_dir)
    if not files:
        return True  # no episodes: the cache builder reports it
    has_depth = camera in episode_info(files[0]).depth_cameras
    if model_cfg.variant.geo_expert and not has_depth:
        raise CacheError(f"{dataset_dir}: variant {model_cfg.variant.name!r} needs depth (/obs/depth/{camera}) for "
                         "its geometry teacher and this dataset has none (a LeRobot dataset has no depth); "
                         "train it with --variant fastwam")
    return has_depth


def rebuild_model(ckpt) -> tuple["torch.nn.Module", object]:
    """The training model of a loaded checkpoint, with its weights (strictly checked)."""
    from meco_policy.checkpoint import CheckpointMismatch, load_weights_strict
    from meco_policy.configuration_meco import MecoConfig
    from meco_policy.errors import ConfigError
    from meco_policy.modeling_meco import MecoWAM

    try:
        model_cfg = MecoConfig.from_dict(ckpt.config["model"])
    except (ConfigError, KeyError, TypeError) as exc:
        raise CheckpointMismatch(f"{ckpt.path}: config.json does not describe a model this code builds: {exc}") from exc
    model = MecoWAM(model_cfg)
    load_weights_strict(model, ckpt.state_dict, str(ckpt.path))
    return model.eval(), model_cfg


def load_run_encoders(ckpt, model_cfg, with_teacher: bool = False) -> RunEncoders:
    """The encoders stored inside a checkpoint folder (the tokenizer travels with the weights)."""
    return make_encoders(model_cfg, ckpt.path, with_teacher=with_teacher)
