"""Representation probing (the paper's depth probe): does 4D co-training put depth into the deployed tokens?

For each run the deployed video-action model is frozen. Its hidden states of the current-frame
video tokens f0 from the last (up to) four layers are concatenated per patch, and a small head
(LayerNorm -> MLP) is trained to predict the patch's depth map at 1/4 image resolution from them.
Train frames come from the run's training episodes, test frames from its held-out episodes, so the
head is scored on scenes it never saw. Reported: AbsRel and RMSE (m) on pixels with valid depth,
for every run, plus a constant-depth baseline (the train-set mean) for scale. The command line is
`python -m meco_policy.depth_probe`.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from meco_envs.dataset import episode_filename, episode_info, list_episodes, read_episode
from meco_policy.errors import ConfigError
from meco_policy.model.configuration_meco import MecoConfig
from meco_policy.pipeline.checkpoint import load_checkpoint
from meco_policy.pipeline.configuration_policy import TrainConfig
from meco_policy.pipeline.restore import load_run_encoders, rebuild_model

DEPTH_DOWNSAMPLE = 4  # target depth resolution is image / 4 (24 x 24 for 96 x 96 frames)


@dataclass(frozen=True)
class ProbeData:
    """Frames and depth targets for the probe.

    Attributes:
        frames: (N, H, W, 3) uint8 current frames.
        state: (N, 7) raw agent_pos.
        depth: (N, H / 4, W / 4) float32 depth in m (area-averaged over valid pixels).
        valid: (N, H / 4, W / 4) bool, True where the depth is finite and below max_depth_m.
        tasks: instruction per frame.
    """

    frames: np.ndarray
    state: np.ndarray
    depth: np.ndarray
    valid: np.ndarray
    tasks: list[str]


def load_probe_data(files: Sequence[Path], camera: str, every: int, max_depth_m: float) -> ProbeData:
    """Read every `every`-th frame of the given episode files."""
    frames, states, depths, tasks = [], [], [], []
    for path in files:
        arrays = read_episode(path, ("pixels", "agent_pos", "depth"), camera, steps=slice(None, None, every))
        frames.append(arrays["pixels"])
        states.append(arrays["agent_pos"])
        depths.append(arrays["depth"])
        tasks += [str(episode_info(path).attrs["task"])] * len(frames[-1])
    depth = torch.from_numpy(np.concatenate(depths)).float()[:, None]  # (N, 1, H, W)
    ok = (torch.isfinite(depth) & (depth > 0) & (depth < max_depth_m)).float()
    num = F.avg_pool2d(torch.where(ok > 0, depth, torch.zeros_like(depth)), DEPTH_DOWNSAMPLE)
    den = F.avg_pool2d(ok, DEPTH_DOWNSAMPLE)
    valid = den > 0.5
    target = torch.where(valid, num / den.clamp_min(1e-6), torch.zeros_like(num))
    return ProbeData(np.concatenate(frames), np.concatenate(states).astype(np.float32),
                     target[:, 0].numpy(), valid[:, 0].numpy(), tasks)


class DepthHead(nn.Module):
    """Per-patch MLP: token features (B, N, F) -> depth map (B, H/4, W/4) in m.

    Each of the rows x cols patches predicts its own cell block of the depth map; a softplus keeps
    depth positive.
    """

    def __init__(self, feature_dim: int, grid: tuple[int, int], cells: tuple[int, int], hidden: int = 128) -> None:
        super().__init__()
        self.grid, self.cells = grid, cells
        self.net = nn.Sequential(nn.LayerNorm(feature_dim), nn.Linear(feature_dim, hidden), nn.GELU(),
                                 nn.Linear(hidden, cells[0] * cells[1]))

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        b = tokens.shape[0]
        (gr, gc), (cr, cc) = self.grid, self.cells
        out = F.softplus(self.net(tokens))  # (B, N, cr*cc)
        out = out.reshape(b, gr, gc, cr, cc).permute(0, 1, 3, 2, 4)  # (B, gr, cr, gc, cc)
        return out.reshape(b, gr * cr, gc * cc)


def depth_metrics(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> dict[str, float]:
    """AbsRel = mean |pred - gt| / gt and RMSE (m) over valid pixels."""
    p, t = pred[valid], target[valid]
    return {"abs_rel": float(((p - t).abs() / t).mean()), "rmse_m": float(((p - t) ** 2).mean().sqrt())}


def fit_probe(features: torch.Tensor, data: ProbeData, grid: tuple[int, int], steps: int, seed: int,
              batch_size: int = 64, lr: float = 1e-3) -> DepthHead:
    """Train a `DepthHead` on frozen features (N, N_patch, F) with an L1 loss on valid pixels."""
    torch.manual_seed(seed)
    h, w = data.depth.shape[1:]
    head = DepthHead(features.shape[-1], grid, (h // grid[0], w // grid[1]))
    opt = torch.optim.AdamW(head.parameters(), lr=lr, weight_decay=1e-4)
    target, valid = torch.from_numpy(data.depth), torch.from_numpy(data.valid)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = torch.randint(0, features.shape[0], (min(batch_size, features.shape[0]),), generator=gen)
        pred = head(features[idx])
        loss = (pred - target[idx]).abs()[valid[idx]].mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return head


@torch.no_grad()
def probe_features(run_dir: Path, data: ProbeData, last_layers: int = 4, batch_size: int = 64) -> tuple[torch.Tensor, MecoConfig]:
    """Frozen deployed f0 hidden states of the last `last_layers` layers, concatenated: (N, N_patch, L d_v)."""
    ckpt = load_checkpoint(run_dir)
    model, model_cfg = rebuild_model(ckpt)
    deployed = model.deploy().requires_grad_(False)
    enc = load_run_encoders(ckpt, model_cfg)
    feats = []
    for s in range(0, len(data.frames), batch_size):
        tokens = enc.encode(data.frames[s:s + batch_size])
        ids = torch.stack([enc.tokenize(t) for t in data.tasks[s:s + batch_size]])
        layers = deployed.video_hidden_states(tokens, ids)  # f0 never reads a0, so no state is needed
        feats.append(torch.cat(layers[-last_layers:], dim=-1))
    return torch.cat(feats), model_cfg


def _split_files(run_dir: Path, dataset_dir: Path) -> tuple[list[Path], list[Path]]:
    held = set(load_checkpoint(run_dir).config["held_out_episode_index"])
    if not held:
        raise ConfigError(f"{run_dir}: no held-out episodes to score the probe on (train with --holdout-episodes > 0)")
    files = list_episodes(dataset_dir)
    held_files = [Path(dataset_dir) / episode_filename(i) for i in sorted(held)]
    return [f for f in files if f not in held_files], held_files


def probe_run(run_dir: Path, dataset_dir: Path, steps: int, every: int, seed: int) -> dict:
    """Train and score the depth head of one run; returns its metrics and the constant baseline's."""
    cfg = load_checkpoint(run_dir).config
    camera, max_depth = cfg["policy"]["camera"], cfg["model"]["teacher"]["max_depth_m"]
    train_files, test_files = _split_files(run_dir, dataset_dir)
    train_data = load_probe_data(train_files, camera, every, max_depth)
    test_data = load_probe_data(test_files, camera, every, max_depth)
    f_train, model_cfg = probe_features(run_dir, train_data)
    f_test, _ = probe_features(run_dir, test_data)
    head = fit_probe(f_train, train_data, model_cfg.patch_grid, steps, seed)
    with torch.no_grad():
        pred = head(f_test)
    target, valid = torch.from_numpy(test_data.depth), torch.from_numpy(test_data.valid)
    mean_depth = float(torch.from_numpy(train_data.depth)[torch.from_numpy(train_data.valid)].mean())
    return {"run": str(run_dir), "variant": cfg["variant"], "train_frames": len(train_data.frames),
            "test_frames": len(test_data.frames), **depth_metrics(pred, target, valid),
            "baseline": depth_metrics(torch.full_like(target, mean_depth), target, valid)}


def probe_table(rows: Sequence[dict]) -> str:
    """Markdown: AbsRel and RMSE of every run's probe next to the constant-depth baseline."""
    lines = ["### Depth probe (frozen deployed model, last-4-layer f0 tokens -> depth)", "",
             "| Run | Variant | Test frames | AbsRel ↓ | RMSE (m) ↓ | Const. AbsRel | Const. RMSE (m) |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {Path(r['run']).name} | {r['variant']} | {r['test_frames']} | {r['abs_rel']:.4f} | "
                     f"{r['rmse_m']:.4f} | {r['baseline']['abs_rel']:.4f} | {r['baseline']['rmse_m']:.4f} |")
    return "\n".join(lines)


def probe_runs(run_dirs: Sequence[Path], dataset_dir: Path | None, steps: int, every: int, seed: int) -> dict:
    """Probe every run (on `dataset_dir`, default the dataset each run trained on): per-run rows and their table."""
    rows = []
    for run in run_dirs:
        train_cfg = TrainConfig(**load_checkpoint(run).config["train"])
        rows.append(probe_run(Path(run), Path(dataset_dir or train_cfg.dataset_dir()), steps, every, seed))
    return {"runs": rows, "table_markdown": probe_table(rows)}
