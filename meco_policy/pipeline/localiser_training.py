"""Training the cube localiser on a dataset's frames against the simulator's cube poses.

Held out: a seeded tenth of the episodes; its position error (mm) is logged every 500 steps and saved
beside the weights (`localiser_log.json`), so a run shows how well its policy can see.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np
import torch
from tqdm import tqdm

from meco_envs.dataset import episode_info, read_episode
from meco_envs.errors import DatasetError
from meco_envs.progress import refresh_interval
from meco_policy.errors import ConfigError
from meco_policy.model.camera_frame import base_to_reference
from meco_policy.model.configuration_meco import LocaliserConfig
from meco_policy.model.image_frame import cube_pixels, image_to_base
from meco_policy.model.localiser import CubeLocaliser, frames_to_input
from meco_policy.model.state_targets import FEATURES_PER_CUBE, WORKSPACE_SCALE_M, state_head_targets
from meco_policy.pipeline.windows import split_episodes

LOG_FILE = "localiser_log.json"
HELD_OUT_FRACTION = 0.1
EVAL_EVERY = 500
PEAK_WINDOW_WARMUP = 1 / 3
"""Fraction of the budget a `LocaliserConfig.peak_window` localiser trains with whole-map soft-argmax first."""
START_STEPS = 4
"""Recorded steps at the start of an episode that `LocaliserConfig.start_share` draws from (the arm at home)."""
MAP_SIGMA_CELLS = 0.6
"""Std (map cells, 4 pixels each) of the target Gaussian of `LocaliserConfig.map_loss` about a cube's pixel."""


class LocaliserFrames(NamedTuple):
    """Frames and targets for the localiser. An ``image``-frame set also keeps each frame's calibration, which
    lifts the predicted pixels and heights to the base frame, where the loss and the error compare them."""

    images: np.ndarray  # uint8 (N, H, W, 3)
    targets: np.ndarray  # (N, 15) cube features: the reference camera's frame for ``camera``, else the base frame
    intrinsics: np.ndarray | None = None  # (N, 3, 3), image frame only
    extrinsics: np.ndarray | None = None  # (N, 4, 4), image frame only
    steps: np.ndarray | None = None  # (N,) each frame's step in its episode


def load_localiser_frames(paths: Sequence[Path], camera: str, stride: int, reference: np.ndarray | None = None,
                          frame: str = "world") -> LocaliserFrames:
    """Frames and cube-feature targets of every `stride`-th step of `paths`, for a localiser in `frame`.

    Args:
        reference: the (4, 4) reference camera pose of the ``camera`` frame: the targets are then in its frame
            (`camera_frame`), from each frame's recorded extrinsics.
        frame: ``world``, ``camera`` (needs `reference`) or ``image`` (base-frame targets plus each frame's
            recorded intrinsics and extrinsics, which lift its readings: `image_frame`).
    """
    if (frame == "camera") != (reference is not None):
        raise ConfigError(f"localiser: a reference camera pose goes with camera-frame targets only (frame {frame!r})")
    images, targets, intrinsics, extrinsics, steps = [], [], [], [], []
    fields = ("pixels", "environment_state") + {"world": (), "camera": ("extrinsics",),
                                                "image": ("extrinsics", "intrinsics")}[frame]
    for path in tqdm(paths, desc="localiser frames", unit="ep", mininterval=refresh_interval()):
        a = read_episode(Path(path), fields, camera, steps=slice(None, None, stride))
        images.append(a["pixels"])
        steps.append(np.arange(len(a["pixels"])) * stride)
        feats = state_head_targets(a["environment_state"])
        if frame == "camera":
            feats = base_to_reference(feats, torch.from_numpy(a["extrinsics"]).double(), torch.from_numpy(reference))
        elif frame == "image":
            extrinsics.append(np.asarray(a["extrinsics"], dtype=np.float64))
            intrinsics.append(np.broadcast_to(np.asarray(a["intrinsics"], dtype=np.float64), (len(a["pixels"]), 3, 3)))
        targets.append(feats.numpy())
    calibration = (np.concatenate(intrinsics), np.concatenate(extrinsics)) if frame == "image" else (None, None)
    return LocaliserFrames(np.concatenate(images), np.concatenate(targets), *calibration, np.concatenate(steps))


def relit_localiser_frames(paths: Sequence[Path], camera: str, stride: int, copies: int, seed: int,
                           quiet: bool = False) -> LocaliserFrames:
    """Image-frame localiser frames of every `stride`-th recorded state of `paths`, each rendered `copies` times
    under fresh randomizations of its task's scene (`meco_envs.relight`); base-frame targets.

    Raises:
        DatasetError: an episode without ``obs/environment_state``, or from an env that is not a randomized id.
    """
    from meco_envs.relight import Relighter  # here: MuJoCo's renderer loads only where frames are relit

    if not paths:
        raise ConfigError("localiser: no training episodes to relight")
    import gymnasium as gym

    import meco_envs  # noqa: F401  # here: registers the ids, which only relit frames look up

    env_id = episode_info(paths[0]).attrs.get("env_id")
    spec = gym.registry.get(env_id) if isinstance(env_id, str) else None
    if spec is None or not spec.kwargs.get("randomized"):
        raise DatasetError(f"{paths[0]}: relit frames re-draw a randomized scene; the episode comes from {env_id!r}, "
                           "not a registered randomized id")
    task = spec.kwargs["task"]
    size = read_episode(Path(paths[0]), ("pixels",), camera, steps=slice(0, 1))["pixels"].shape[1:3]
    relighter, rng = Relighter(task, camera, size), np.random.default_rng([seed, 1])
    parts: list = []
    try:
        for path in tqdm(paths, desc="relit localiser frames", unit="ep", mininterval=refresh_interval(),
                         disable=quiet):
            a = read_episode(Path(path), ("agent_pos", "environment_state"), camera, steps=slice(None, None, stride))
            for _ in range(copies):
                lit = relighter.render(a["agent_pos"], a["environment_state"], rng)
                parts.append((lit, state_head_targets(a["environment_state"]).numpy(),
                              np.arange(len(a["agent_pos"])) * stride))
    finally:
        relighter.close()
    frames, targets, steps = [p[0] for p in parts], [p[1] for p in parts], [p[2] for p in parts]
    return LocaliserFrames(np.concatenate([f.images for f in frames]), np.concatenate(targets),
                           np.concatenate([f.intrinsics for f in frames]), np.concatenate([f.extrinsics for f in frames]),
                           np.concatenate(steps))


def joined(a: LocaliserFrames, b: LocaliserFrames) -> LocaliserFrames:
    """The frames of `a` then `b` (same frame and image size)."""
    if a.images.shape[1:] != b.images.shape[1:] or (a.intrinsics is None) != (b.intrinsics is None):
        raise ConfigError(f"localiser frames: cannot join {a.images.shape[1:]} images with {b.images.shape[1:]}, "
                          "or frames with and without calibration")
    calib = (None, None) if a.intrinsics is None else (np.concatenate([a.intrinsics, b.intrinsics]),
                                                       np.concatenate([a.extrinsics, b.extrinsics]))
    steps = None if a.steps is None or b.steps is None else np.concatenate([a.steps, b.steps])
    return LocaliserFrames(np.concatenate([a.images, b.images]), np.concatenate([a.targets, b.targets]), *calib, steps)


def reference_pose(paths: Sequence[Path], camera: str) -> np.ndarray:
    """The (4, 4) reference camera pose of a ``camera``-frame localiser: the camera's pose at the first step of
    the first of `paths`."""
    return read_episode(Path(paths[0]), ("extrinsics",), camera, steps=slice(0, 1))["extrinsics"][0].astype(np.float64)


def positions_mm(features: np.ndarray) -> np.ndarray:
    """(N, 15) cube features -> (N, 3, 3) cube positions (mm from the workspace centre, x y z per cube)."""
    return features.reshape(-1, 3, FEATURES_PER_CUBE)[..., :3] * (np.array(WORKSPACE_SCALE_M) * 1000.0)


def position_error_vectors_mm(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(N, 15) predicted and target cube features -> (N, 3, 3) position errors (mm, x y z per cube)."""
    return positions_mm(pred) - positions_mm(target)


def position_error_mm(pred: np.ndarray, target: np.ndarray) -> dict[str, float]:
    """Per-cube Euclidean position error (mm): mean, median and 90th percentile, between (N, 15) features."""
    err = np.linalg.norm(position_error_vectors_mm(pred, target), axis=-1)
    return {"mean": float(err.mean()), "median": float(np.median(err)), "p90": float(np.percentile(err, 90))}


@torch.no_grad()
def evaluate_localiser(net: CubeLocaliser, held: LocaliserFrames) -> dict[str, float]:
    """Position error (mm) of `net` on `held` (an ``image``-frame net's pixels and heights lifted to the base
    frame, both predicted and target)."""
    was_training = net.training
    net.eval()
    pred = np.concatenate([readout(net, held, np.arange(i, min(i + 256, len(held.images)))).numpy()
                           for i in range(0, len(held.images), 256)])
    net.train(was_training)
    return position_error_mm(pred, held.targets)


def photometric_jitter(images: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """(B, 3, H, W) frames in [0, 1] -> the same frames under a random light: per frame a brightness gain in
    [0.75, 1.25], a contrast gain in [0.8, 1.2] about its mean, per-channel gains in [0.92, 1.08] (small, since
    instructions name cubes by colour), and pixel noise of std 0.02; clipped to [0, 1]."""
    b = images.shape[0]

    def uniform(lo: float, hi: float, *shape: int) -> torch.Tensor:
        return lo + (hi - lo) * torch.rand(b, *shape, 1, 1, generator=generator, dtype=images.dtype)

    mean = images.mean(dim=(1, 2, 3), keepdim=True)
    out = (images - mean) * uniform(0.8, 1.2, 1) + mean
    out = out * uniform(0.75, 1.25, 1) * uniform(0.92, 1.08, 3)
    out = out + 0.02 * torch.randn(images.shape, generator=generator, dtype=images.dtype)
    return out.clamp(0.0, 1.0)


def readout(net: CubeLocaliser, frames: LocaliserFrames, idx: np.ndarray,
            generator: torch.Generator | None = None) -> torch.Tensor:
    """`net`'s (len(idx), 15) features for `frames[idx]` in its targets' frame (an ``image``-frame net's pixels and
    heights lifted through each frame's calibration; differentiable). A `generator` jitters the frames first
    (`photometric_jitter`)."""
    return readout_with_maps(net, frames, idx, generator)[0]


def readout_with_maps(net: CubeLocaliser, frames: LocaliserFrames, idx: np.ndarray,
                      generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """`readout`, and the keypoint maps' log-softmax it read them from (`CubeLocaliser.read`)."""
    images = frames_to_input(frames.images[idx])
    out, log_maps = net.read(images if generator is None else photometric_jitter(images, generator))
    if net.frame != "image":
        return out, log_maps
    calib = (torch.from_numpy(frames.intrinsics[idx]), torch.from_numpy(frames.extrinsics[idx]))
    return image_to_base(out, *calib, frames.images.shape[1:3]), log_maps


def cube_map_loss(log_maps: torch.Tensor, frames: LocaliserFrames, idx: np.ndarray) -> torch.Tensor:
    """(len(idx),) cross-entropy of keypoint maps 0-2 ((B, K, gh, gw) log-softmax over cells, `CubeLocaliser.read`)
    against a Gaussian of `MAP_SIGMA_CELLS` cells around cube 0-2's true pixel (`image_frame.cube_pixels`), less
    that Gaussian's own entropy (0 for a map that is the Gaussian), averaged over the cubes."""
    calib = (torch.from_numpy(frames.intrinsics[idx]), torch.from_numpy(frames.extrinsics[idx]))
    pixels = cube_pixels(torch.from_numpy(frames.targets[idx]), *calib, frames.images.shape[1:3])
    pixels = torch.nan_to_num(pixels).float()  # a centre at depth 0 has no pixel: the middle, or clamped below
    gh, gw = log_maps.shape[2:]
    # in cells: the soft-argmax's grid puts cell 0 at -1 and the last at +1; far off the image, at its border
    col = (pixels[..., 0].clamp(-1.5, 1.5) + 1) / 2 * (gw - 1)
    row = (pixels[..., 1].clamp(-1.5, 1.5) + 1) / 2 * (gh - 1)
    dist2 = ((torch.arange(gw).view(1, 1, 1, gw) - col[..., None, None]) ** 2
             + (torch.arange(gh).view(1, 1, gh, 1) - row[..., None, None]) ** 2)
    target = torch.softmax(-dist2.flatten(2) / (2 * MAP_SIGMA_CELLS ** 2), dim=-1)  # (B, 3, gh * gw)
    logs = log_maps[:, :3].flatten(2).clamp(min=-1e4)  # a peak window's -inf cells hold no target mass
    cross = -(target * logs).sum(-1)
    own = -(target * target.clamp(min=1e-30).log()).sum(-1)
    return (cross - own).mean(-1)


class BatchSampler:
    """Training-frame indices for each step: uniform draws, plus a `start_share` of each batch from episode
    starts (`START_STEPS`) and a `hard_share` drawn in proportion to each frame's last L1 loss (frames not yet
    drawn count as hard), the rest uniform."""

    def __init__(self, frames: LocaliserFrames, cfg: LocaliserConfig, rng: np.random.Generator) -> None:
        self.rng, self.batch, self.size = rng, cfg.batch_size, len(frames.images)
        self.n_start = round(cfg.start_share * cfg.batch_size)
        self.n_hard = round(cfg.hard_share * cfg.batch_size)
        self.starts = None
        if self.n_start:
            if frames.steps is None:
                raise ConfigError("localiser.start_share: the training frames do not record their episode steps")
            self.starts = np.flatnonzero(frames.steps < START_STEPS)
            if not len(self.starts):
                raise ConfigError(f"localiser.start_share: no training frame within the first {START_STEPS} steps")
        self.loss = np.full(self.size, np.inf) if self.n_hard else None

    def draw(self) -> np.ndarray:
        """Indices of one batch."""
        parts = [self.rng.integers(0, self.size, self.batch - self.n_start - self.n_hard)]
        if self.n_start:
            parts.append(self.rng.choice(self.starts, self.n_start))
        if self.n_hard:
            unseen = np.isinf(self.loss)
            weight = np.where(unseen, self.loss[~unseen].max(initial=1.0), self.loss)
            parts.append(self.rng.choice(self.size, self.n_hard, p=weight / weight.sum()))
        return np.concatenate(parts)

    def update(self, idx: np.ndarray, per_frame_loss: torch.Tensor) -> None:
        """Record the batch's per-frame losses (what `hard_share` draws by)."""
        if self.loss is not None:
            self.loss[idx] = per_frame_loss.detach().double().numpy()


def train_localiser(train: LocaliserFrames, held: LocaliserFrames,
                    cfg: LocaliserConfig, seed: int, quiet: bool = False,
                    reference: np.ndarray | None = None, end_by: float | None = None) -> tuple[CubeLocaliser, dict]:
    """Fit a localiser for `cfg.train_minutes` of wall time (cosine LR over the budget, L1 loss; jittered frames
    with `cfg.augment`; the weights' moving average with `cfg.ema_decay`).

    `reference` is the (4, 4) camera pose of a ``camera``-frame localiser's targets (`reference_pose`). `end_by`
    (a `time.time()` instant) shortens the budget, fixed as training starts, so that it ends by then.

    Returns:
        The localiser (eval mode) and a log: steps, seconds, the held-out error curve and final error (mm).
    """
    images, targets = train.images, train.targets
    if len(images) == 0:
        raise ConfigError("localiser: no training frames")
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    jitter = torch.Generator().manual_seed(seed) if cfg.augment else None
    net = CubeLocaliser(cfg)
    sampler = BatchSampler(train, cfg, rng)
    if cfg.frame == "camera":
        if reference is None:
            raise ConfigError("localiser: a camera-frame localiser needs the reference camera pose of its targets")
        net.reference_extrinsics.copy_(torch.from_numpy(np.asarray(reference, dtype=np.float64)))
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=1e-4)
    ema = None
    if cfg.ema_decay > 0:
        ema = torch.optim.swa_utils.AveragedModel(
            net, multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(cfg.ema_decay), use_buffers=True)
    kept = net if ema is None else ema.module  # what the held-out error measures and the run keeps
    budget_s = 60.0 * cfg.train_minutes
    if end_by is not None:
        budget_s = max(1.0, min(budget_s, end_by - time.time()))  # past it already: a second, then the weights
    t0, step, curve = time.perf_counter(), 0, []
    bar = tqdm(desc="localiser", unit="step", mininterval=refresh_interval(), disable=quiet)
    while (elapsed := time.perf_counter() - t0) < budget_s:
        for group in opt.param_groups:
            group["lr"] = cfg.lr * (0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * elapsed / budget_s)))
        net.peak_window_on = kept.peak_window_on = elapsed >= PEAK_WINDOW_WARMUP * budget_s
        idx = sampler.draw()
        read, log_maps = readout_with_maps(net, train, idx, jitter)
        per_frame = (read - torch.from_numpy(targets[idx])).abs().mean(-1)
        sampler.update(idx, per_frame)
        loss = per_frame.mean()
        if cfg.map_loss:
            loss = loss + cfg.map_loss * cube_map_loss(log_maps, train, idx).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if ema is not None:
            ema.update_parameters(net)
        step += 1
        bar.update()
        if step % EVAL_EVERY == 0 and len(held.images):
            curve.append({"step": step, "s": elapsed, "held_out_mm": evaluate_localiser(kept, held)["mean"]})
            bar.set_postfix(loss=f"{loss.item():.4f}", held_mm=f"{curve[-1]['held_out_mm']:.1f}")
    bar.close()
    kept.peak_window_on = True
    final = evaluate_localiser(kept, held) if len(held.images) else {}
    return kept.eval(), {"steps": step, "train_s": time.perf_counter() - t0, "frames": len(images),
                        "curve": curve, "held_out_mm": final, "budget_s": budget_s,
                        "budget_cut": budget_s < 60.0 * cfg.train_minutes}


def split_paths(paths: Sequence[Path], seed: int) -> tuple[list[Path], list[Path]]:
    """(train, held-out) episode files: a seeded tenth held out, as `windows.split_episodes` splits them."""
    train, held = split_episodes(len(paths), HELD_OUT_FRACTION, seed)
    return [paths[i] for i in train], [paths[i] for i in held]


def summary_line(log: dict) -> str:
    """One line for people: steps, minutes and held-out error of a `train_localiser` log."""
    err = log["held_out_mm"]
    cut = ", its budget cut to fit the command's deadline" if log.get("budget_cut") else ""
    before = ""
    if "load_s" in log:  # written by `run_assets.ensure_localiser`
        relit = f", relit in {log['relight_s'] / 60:.1f}" if log.get("relight_s", 0) >= 1 else ""
        before = f" (after its frames: read in {log['load_s'] / 60:.1f} min{relit})"
    return (f"localiser: {log['steps']} steps in {log['train_s'] / 60:.1f} min{cut}{before}, held-out cube position "
            f"error {err['mean']:.1f} mm (p90 {err['p90']:.1f})")


def write_log(folder: Path, log: dict) -> None:
    """Write `log` as the folder's `LOG_FILE`."""
    (Path(folder) / LOG_FILE).write_text(json.dumps(log, indent=2))
