"""Training the cube localiser on a dataset's frames against the simulator's cube poses.

Held out: a seeded tenth of the episodes; its position error (mm) is logged every 500 steps and saved
beside the weights (`localiser_log.json`), so a run shows how well its policy can see.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from tqdm import tqdm

from meco_envs.dataset import read_episode
from meco_policy.errors import ConfigError
from meco_policy.model.camera_frame import base_to_reference
from meco_policy.model.configuration_meco import LocaliserConfig
from meco_policy.model.localiser import CubeLocaliser, frames_to_input
from meco_policy.model.state_targets import FEATURES_PER_CUBE, WORKSPACE_SCALE_M, state_head_targets
from meco_policy.pipeline.windows import split_episodes

LOG_FILE = "localiser_log.json"
HELD_OUT_FRACTION = 0.1
EVAL_EVERY = 500


def load_localiser_frames(paths: Sequence[Path], camera: str, stride: int,
                          reference: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """uint8 frames (N, H, W, 3) and cube-feature targets (N, 15) of every `stride`-th step of `paths`.

    Args:
        reference: a (4, 4) reference camera pose: the targets are then in its frame (`camera_frame`), from each
            frame's recorded extrinsics; None keeps them in the base frame.
    """
    images, targets = [], []
    fields = ("pixels", "environment_state") + (() if reference is None else ("extrinsics",))
    for path in tqdm(paths, desc="localiser frames", unit="ep", mininterval=5):
        a = read_episode(Path(path), fields, camera, steps=slice(None, None, stride))
        images.append(a["pixels"])
        feats = state_head_targets(a["environment_state"])
        if reference is not None:
            feats = base_to_reference(feats, torch.from_numpy(a["extrinsics"]).double(), torch.from_numpy(reference))
        targets.append(feats.numpy())
    return np.concatenate(images), np.concatenate(targets)


def reference_pose(paths: Sequence[Path], camera: str) -> np.ndarray:
    """The (4, 4) reference camera pose of a ``camera``-frame localiser: the camera's pose at the first step of
    the first of `paths`."""
    return read_episode(Path(paths[0]), ("extrinsics",), camera, steps=slice(0, 1))["extrinsics"][0].astype(np.float64)


def position_error_vectors_mm(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(N, 15) predicted and target cube features -> (N, 3, 3) position errors (mm, x y z per cube)."""
    scale = np.array(WORKSPACE_SCALE_M) * 1000.0
    p = pred.reshape(-1, 3, FEATURES_PER_CUBE)[..., :3] * scale
    t = target.reshape(-1, 3, FEATURES_PER_CUBE)[..., :3] * scale
    return p - t


def position_error_mm(pred: np.ndarray, target: np.ndarray) -> dict[str, float]:
    """Per-cube Euclidean position error (mm): mean, median and 90th percentile, between (N, 15) features."""
    err = np.linalg.norm(position_error_vectors_mm(pred, target), axis=-1)
    return {"mean": float(err.mean()), "median": float(np.median(err)), "p90": float(np.percentile(err, 90))}


@torch.no_grad()
def evaluate_localiser(net: CubeLocaliser, frames: np.ndarray, targets: np.ndarray) -> dict[str, float]:
    """Position error (mm) of `net` on (frames, targets)."""
    was_training = net.training
    net.eval()
    pred = np.concatenate([net(frames_to_input(frames[i:i + 256])).numpy() for i in range(0, len(frames), 256)])
    net.train(was_training)
    return position_error_mm(pred, targets)


def train_localiser(train: tuple[np.ndarray, np.ndarray], held: tuple[np.ndarray, np.ndarray],
                    cfg: LocaliserConfig, seed: int, quiet: bool = False,
                    reference: np.ndarray | None = None) -> tuple[CubeLocaliser, dict]:
    """Fit a localiser for `cfg.train_minutes` of wall time (cosine LR over the budget, L1 loss).

    `reference` is the (4, 4) camera pose of a ``camera``-frame localiser's targets (`reference_pose`).

    Returns:
        The localiser (eval mode) and a log: steps, seconds, the held-out error curve and final error (mm).
    """
    images, targets = train
    if len(images) == 0:
        raise ConfigError("localiser: no training frames")
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    net = CubeLocaliser(cfg)
    if cfg.frame == "camera":
        if reference is None:
            raise ConfigError("localiser: a camera-frame localiser needs the reference camera pose of its targets")
        net.reference_extrinsics.copy_(torch.from_numpy(np.asarray(reference, dtype=np.float64)))
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=1e-4)
    budget_s = 60.0 * cfg.train_minutes
    t0, step, curve = time.perf_counter(), 0, []
    bar = tqdm(desc="localiser", unit="step", mininterval=5, disable=quiet)
    while (elapsed := time.perf_counter() - t0) < budget_s:
        for group in opt.param_groups:
            group["lr"] = cfg.lr * (0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * elapsed / budget_s)))
        idx = rng.integers(0, len(images), cfg.batch_size)
        loss = (net(frames_to_input(images[idx])) - torch.from_numpy(targets[idx])).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        bar.update()
        if step % EVAL_EVERY == 0 and len(held[0]):
            curve.append({"step": step, "s": elapsed, "held_out_mm": evaluate_localiser(net, *held)["mean"]})
            bar.set_postfix(loss=f"{loss.item():.4f}", held_mm=f"{curve[-1]['held_out_mm']:.1f}")
    bar.close()
    final = evaluate_localiser(net, *held) if len(held[0]) else {}
    return net.eval(), {"steps": step, "train_s": time.perf_counter() - t0, "frames": len(images),
                        "curve": curve, "held_out_mm": final}


def split_paths(paths: Sequence[Path], seed: int) -> tuple[list[Path], list[Path]]:
    """(train, held-out) episode files: a seeded tenth held out, as `windows.split_episodes` splits them."""
    train, held = split_episodes(len(paths), HELD_OUT_FRACTION, seed)
    return [paths[i] for i in train], [paths[i] for i in held]


def summary_line(log: dict) -> str:
    """One line for people: steps, minutes and held-out error of a `train_localiser` log."""
    err = log["held_out_mm"]
    return (f"localiser: {log['steps']} steps in {log['train_s'] / 60:.1f} min, held-out cube position error "
            f"{err['mean']:.1f} mm (p90 {err['p90']:.1f})")


def write_log(folder: Path, log: dict) -> None:
    """Write `log` as the folder's `LOG_FILE`."""
    (Path(folder) / LOG_FILE).write_text(json.dumps(log, indent=2))
