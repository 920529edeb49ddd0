"""Offline metrics of a trained run on its held-out windows (the ablation's video and action columns).

    video PSNR / SSIM  of the predicted future keyframes f1, f2, fh, decoded by the frozen tokenizer,
                       against the recorded frames;
    action MSE (x10)   of the predicted chunk against the demonstrated one, in normalised units.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from meco_envs.dataset import episode_filename, read_episode
from meco_policy.errors import ConfigError
from meco_policy.pipeline.checkpoint import load_checkpoint
from meco_policy.pipeline.image_metrics import psnr, ssim
from meco_policy.pipeline.normalization import Normalizer
from meco_policy.pipeline.object_inputs import training_objects
from meco_policy.pipeline.restore import load_run_encoders, rebuild_model
from meco_policy.pipeline.run_assets import dataset_cache
from meco_policy.pipeline.windows import window_index, window_tensors


def _episode_frames(dataset_dir: Path, episode_index: Sequence[int], camera: str) -> dict[int, np.ndarray]:
    """Recorded frames of the listed dataset episodes: episode index -> uint8 (T, H, W, 3)."""
    return {int(idx): read_episode(Path(dataset_dir) / episode_filename(int(idx)), ("pixels",), camera)["pixels"]
            for idx in episode_index}


@torch.no_grad()
def offline_metrics(run_dir: Path, dataset_dir: Path, windows: int, seed: int, tokenizer_steps: int,
                    batch_size: int = 16) -> dict[str, float]:
    """Video PSNR/SSIM of predicted keyframes and action MSE (x10, normalised) on held-out windows."""
    ckpt = load_checkpoint(run_dir)
    model, model_cfg = rebuild_model(ckpt)
    deployed = model.deploy()
    enc = load_run_encoders(ckpt, model_cfg)
    camera = ckpt.config["policy"]["camera"]
    cache = dataset_cache(Path(dataset_dir), model_cfg, camera, tokenizer_steps)
    held = set(ckpt.config["held_out_episode_index"])
    positions = [i for i, e in enumerate(cache.episode_index) if e in held]
    if not positions:
        raise ConfigError(f"{run_dir}: the run holds out no episodes; train with --holdout-episodes > 0")
    index = window_index(cache, positions)
    rows = np.random.default_rng(seed).choice(len(index), size=min(windows, len(index)), replace=False)
    frames = _episode_frames(Path(dataset_dir), [cache.episode_index[p] for p in positions], camera)
    norm = Normalizer.from_dict(ckpt.normalization)
    offsets = (0, *model_cfg.slots.keyframes)
    gen = torch.Generator().manual_seed(seed)
    objects = training_objects(model_cfg, cache.tasks, noisy=False)
    mse, psnrs, ssims = [], [], []
    for s in range(0, len(rows), batch_size):
        part = rows[s:s + batch_size]
        w = window_tensors(cache, index, part, norm, offsets, model_cfg.slots.horizon, objects)
        f0 = w["video_latents"][:, 0]
        pred_a = deployed.predict_actions(f0, w["state"], w["instruction_ids"], generator=gen)
        mse.append(((pred_a - w["actions"]) ** 2).mean((1, 2)))
        pred_v = deployed.predict_video(f0, w["instruction_ids"], generator=gen, state=w["state"])  # (B, K, N, D)
        b, k = pred_v.shape[:2]
        images = enc.tokenizer.decode_tokens(pred_v.flatten(0, 1), model_cfg.slots.patch_size)  # (B K, H, W, 3)
        truth = []
        for ep_pos, t in zip(index.episode[part], index.start[part]):
            ep_frames = frames[cache.episode_index[ep_pos]]
            truth += [ep_frames[min(t + o, len(ep_frames) - 1)] for o in offsets[1:]]
        target = torch.from_numpy(np.stack(truth)).float().div(255.0).permute(0, 3, 1, 2)
        pred_img = images.permute(0, 3, 1, 2).float()
        psnrs.append(psnr(pred_img, target))
        ssims.append(ssim(pred_img, target))
    return {"video_psnr": float(torch.cat(psnrs).mean()), "video_ssim": float(torch.cat(ssims).mean()),
            "action_mse_x10": 10.0 * float(torch.cat(mse).mean()), "windows": int(len(rows))}
