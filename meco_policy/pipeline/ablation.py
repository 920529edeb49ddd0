"""The paper's ablation: train every variant on the same data and budget over seeds, then measure.

    python -m meco_policy.ablate --variants fastwam,+4d,+read,+geo,+tem,full-uniform,meco --seeds 0,1,2 \
        --steps 3000 --time-budget-min 20 --episodes 20 --out runs/ablation

Per (variant, seed) run, on the same dataset and training budget:
    video PSNR / SSIM  of the predicted future keyframes f1, f2, fh, decoded by the frozen tokenizer,
                       against the recorded frames of held-out windows;
    action MSE (x10)   of the predicted 32-step chunk against the demonstrated one, in normalised
                       units, on held-out windows (the paper's "MSE (x10)" column);
    SR clean / random  closed-loop success on the clean env and its randomized twin.
The table reports mean ± 95% confidence half-width (Student t over seeds). Everything is written to
`<out>/ablation.json` (per-run values too) and `<out>/ablation.md`.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from meco_envs.dataset import episode_filename, read_episode
from meco_policy.checkpoint import atomic_write_json

# Two-sided 95% Student t critical values for 1..30 degrees of freedom.
_T95 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
        2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
        2.045, 2.042)


def mean_ci95(values: Sequence[float]) -> tuple[float, float]:
    """Mean and 95% confidence half-width (Student t; 0 for a single value)."""
    x = np.asarray([v for v in values if v is not None], dtype=np.float64)
    if x.size == 0:
        return float("nan"), float("nan")
    if x.size == 1:
        return float(x[0]), 0.0
    df = x.size - 1
    t = _T95[df - 1] if df <= len(_T95) else 1.960
    return float(x.mean()), float(t * x.std(ddof=1) / math.sqrt(x.size))


def psnr(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Peak signal-to-noise ratio in dB per image; images (N, 3, H, W) in [0, 1]."""
    mse = ((pred - target) ** 2).flatten(1).mean(1).clamp_min(1e-10)
    return 10.0 * torch.log10(1.0 / mse)


def _gaussian_window(size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    g = torch.exp(-(x ** 2) / (2 * sigma ** 2))
    g = (g / g.sum()).float()
    return torch.outer(g, g)


def ssim(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Structural similarity per image (Wang et al. 2004: 11x11 Gaussian, sigma 1.5, K1 0.01, K2 0.03).

    Args:
        pred, target: (N, C, H, W) in [0, 1].

    Returns:
        (N,) SSIM, averaged over channels and valid window positions.
    """
    c = pred.shape[1]
    w = _gaussian_window().to(pred)[None, None].expand(c, 1, 11, 11)

    def filt(x: torch.Tensor) -> torch.Tensor:
        return F.conv2d(x, w, groups=c)

    mu_x, mu_y = filt(pred), filt(target)
    var_x = filt(pred * pred) - mu_x ** 2
    var_y = filt(target * target) - mu_y ** 2
    cov = filt(pred * target) - mu_x * mu_y
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    s = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)) / ((mu_x ** 2 + mu_y ** 2 + c1) * (var_x + var_y + c2))
    return s.flatten(1).mean(1)


# ------------------------------------------------------------------------------------------ offline metrics
def _episode_frames(dataset_dir: Path, episode_index: Sequence[int], camera: str) -> dict[int, np.ndarray]:
    """Recorded frames of the listed dataset episodes: episode index -> uint8 (T, H, W, 3)."""
    return {int(idx): read_episode(Path(dataset_dir) / episode_filename(int(idx)), ("pixels",), camera)["pixels"]
            for idx in episode_index}


@torch.no_grad()
def offline_metrics(run_dir: Path, dataset_dir: Path, windows: int, seed: int, tokenizer_steps: int,
                    batch_size: int = 16) -> dict[str, float]:
    """Video PSNR/SSIM of predicted keyframes and action MSE (x10, normalised) on held-out windows."""
    from meco_policy import precompute
    from meco_policy.checkpoint import load_checkpoint
    from meco_policy.data import window_index, window_tensors
    from meco_policy.normalization import Normalizer

    ckpt = load_checkpoint(run_dir)
    model, model_cfg = precompute.rebuild_model(ckpt)
    deployed = model.deploy()
    enc = precompute.load_run_encoders(ckpt, model_cfg)
    camera = ckpt.config["policy"]["camera"]
    cache = precompute.dataset_cache(Path(dataset_dir), model_cfg, camera, tokenizer_steps)
    held = set(ckpt.config["held_out_episode_index"])
    positions = [i for i, e in enumerate(cache.episode_index) if e in held]
    if not positions:
        raise ValueError(f"{run_dir}: the run holds out no episodes; train with --holdout-episodes > 0")
    index = window_index(cache, positions)
    rows = np.random.default_rng(seed).choice(len(index), size=min(windows, len(index)), replace=False)
    frames = _episode_frames(Path(dataset_dir), [cache.episode_index[p] for p in positions], camera)
    norm = Normalizer.from_dict(ckpt.normalization)
    offsets = (0, *model_cfg.slots.keyframes)
    gen = torch.Generator().manual_seed(seed)
    mse, psnrs, ssims = [], [], []
    for s in range(0, len(rows), batch_size):
        part = rows[s:s + batch_size]
        w = window_tensors(cache, index, part, norm, offsets, model_cfg.slots.horizon)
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


# ------------------------------------------------------------------------------------------ the sweep
@dataclass
class AblateConfig:
    """One ablation sweep (defaults are a small CPU sweep; the paper's budget is far larger).

    Attributes:
        variants: comma-separated variant names.
        seeds: comma-separated training seeds.
        env: clean env id (training data and the "Clean" column).
        random_env: randomized env id for the "Random" column; "" derives `<env minus -v0>Randomized-v0`.
        dataset: dataset folder (collected when missing); default `data/<env>`.
        steps, batch_size, time_budget_min, lr, model_overrides, tokenizer_steps: training budget,
            identical for every run (see TrainConfig).
        eval_episodes: closed-loop episodes per env per run.
        eval_workers: parallel envs during evaluation.
        eval_max_steps: per-episode step cap; None = the env's limit.
        windows: held-out windows for the video/action metrics.
        num_threads: torch CPU threads of the training runs; 0 means all cores.
        out: sweep folder; runs go to `<out>/<variant>/s<seed>`.
    """

    variants: str = "fastwam,+4d,+read,+geo,+tem,full-uniform,meco"
    seeds: str = "0,1,2"
    env: str = "MecoStackCubes-v0"
    random_env: str = ""
    dataset: str | None = None
    steps: int = 3000
    batch_size: int = 32
    time_budget_min: float | None = None
    lr: float | None = None
    model_overrides: str = "{}"
    tokenizer_steps: int | None = None
    eval_episodes: int = 20
    eval_workers: int = 2
    eval_max_steps: int | None = None
    windows: int = 64
    num_threads: int = 0
    out: str = "runs/ablation"

    def variant_list(self) -> list[str]:
        return [v.strip() for v in self.variants.split(",") if v.strip()]

    def seed_list(self) -> list[int]:
        return [int(s) for s in self.seeds.split(",") if s.strip()]

    def random_env_id(self) -> str:
        return self.random_env or self.env.replace("-v0", "Randomized-v0")


def _train_config(cfg: AblateConfig, variant: str, seed: int):
    from meco_policy.configuration_policy import TrainConfig

    extra = {k: v for k, v in (("lr", cfg.lr), ("tokenizer_steps", cfg.tokenizer_steps)) if v is not None}
    run = Path(cfg.out) / variant.replace("+", "plus") / f"s{seed}"
    return TrainConfig(env=cfg.env, dataset=cfg.dataset, variant=variant, seed=seed, steps=cfg.steps,
                       batch_size=cfg.batch_size, time_budget_min=cfg.time_budget_min, out=str(run),
                       model_overrides=cfg.model_overrides, ckpt_every=max(1, cfg.steps // 4),
                       resume=(run / "checkpoints" / "latest").is_file(), num_threads=cfg.num_threads, **extra)


def run_one(cfg: AblateConfig, variant: str, seed: int, quiet: bool = True) -> dict:
    """Train (or finish) one run, then measure it; returns its metrics."""
    from meco_policy.configuration_policy import EvalConfig
    from meco_policy.evaluate import evaluate
    from meco_policy.train import train

    tcfg = _train_config(cfg, variant, seed)
    result = train(tcfg, quiet=quiet)
    metrics = offline_metrics(result.run_dir, Path(tcfg.dataset_dir()), cfg.windows, seed, tcfg.tokenizer_steps)
    for column, env in (("sr_clean", cfg.env), ("sr_random", cfg.random_env_id())):
        res = evaluate(EvalConfig(ckpt=str(result.run_dir), env=env, episodes=cfg.eval_episodes,
                                  workers=cfg.eval_workers, max_steps=cfg.eval_max_steps, videos=1,
                                  label=variant), quiet=quiet)
        metrics[column] = res["success_rate"]["mean"]
    metrics["sr_avg"] = 0.5 * (metrics["sr_clean"] + metrics["sr_random"])
    metrics.update(variant=variant, seed=seed, steps=result.steps_done, train_minutes=result.elapsed_s / 60)
    return metrics


COLUMNS = (("video_psnr", "PSNR ↑", 2), ("video_ssim", "SSIM ↑", 3), ("action_mse_x10", "MSE (x10) ↓", 3),
           ("sr_clean", "SR clean (%) ↑", 1), ("sr_random", "SR random (%) ↑", 1), ("sr_avg", "SR avg (%) ↑", 1))


def ablation_table(runs: Sequence[dict], variants: Sequence[str]) -> str:
    """Markdown table: one row per variant, mean ± 95% CI over its seeds for every column."""
    lines = ["| Variant | Seeds | " + " | ".join(c[1] for c in COLUMNS) + " |", "|---|---|" + "---|" * len(COLUMNS)]
    for v in variants:
        mine = [r for r in runs if r["variant"] == v]
        if not mine:
            continue
        cells = []
        for key, _, digits in COLUMNS:
            m, h = mean_ci95([r[key] for r in mine])
            # One seed has no interval: show the value alone rather than a misleading "± 0".
            cells.append(f"{m:.{digits}f}" if len(mine) == 1 else f"{m:.{digits}f} ± {h:.{digits}f}")
        lines.append(f"| {v} | {len(mine)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def ablation_markdown(cfg: AblateConfig, runs: Sequence[dict]) -> str:
    """The ablation section: the budget behind the runs, then the table."""
    budget = (f"Budget per run: {cfg.steps} steps x batch {cfg.batch_size}"
              + (f", at most {cfg.time_budget_min} min" if cfg.time_budget_min else "")
              + f"; SR over {cfg.eval_episodes} episodes on {cfg.env} / {cfg.random_env_id()}; "
              f"video/action metrics on {cfg.windows} held-out windows; ± is the 95% CI over seeds"
              + (" (one seed: no interval)." if len(cfg.seed_list()) == 1 else "."))
    return "### Ablation\n\n" + budget + "\n\n" + ablation_table(runs, cfg.variant_list())


def ablate(cfg: AblateConfig, quiet: bool = True) -> dict:
    """Run the sweep; writes `<out>/ablation.json` and `<out>/ablation.md`; returns the JSON dict."""
    runs = [run_one(cfg, v, s, quiet) for v in cfg.variant_list() for s in cfg.seed_list()]
    out = {"config": dataclasses.asdict(cfg), "runs": runs, "table_markdown": ablation_markdown(cfg, runs)}
    Path(cfg.out).mkdir(parents=True, exist_ok=True)
    atomic_write_json(Path(cfg.out) / "ablation.json", out)
    (Path(cfg.out) / "ablation.md").write_text(out["table_markdown"] + "\n")
    print(out["table_markdown"])
    return out


def main(argv: Sequence[str] | None = None) -> dict:
    from meco_policy.configuration_policy import add_dataclass_args, from_namespace

    parser = argparse.ArgumentParser(prog="python -m meco_policy.ablate", description=__doc__.split("\n")[0])
    add_dataclass_args(parser, AblateConfig)
    return ablate(from_namespace(AblateConfig, parser.parse_args(argv)), quiet=False)


if __name__ == "__main__":
    from meco_policy.cli import run_cli

    run_cli("python -m meco_policy.ablate", main)
