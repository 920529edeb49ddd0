"""Train MECo-WAM: `python -m meco_policy.train` (single process) or under `torchrun` (DDP).

With no arguments this is the embedded default: it collects demonstrations for MecoStackCubes-v0
if the dataset is missing, trains the video tokenizer if that is missing, encodes every frame once
(frozen tokenizer latents + geometry-teacher tokens, cached next to the dataset), trains the `tiny`
preset of the `meco` variant on the CPU and writes a run folder:

    RUN/train_config.json    the TrainConfig of the run
    RUN/metrics.jsonl        one JSON line per `log_every` steps: losses, read probability, lr, speed
    RUN/loss_curve.png       loss components against step
    RUN/checkpoints/step_XXXXXX/  see pipeline/checkpoint.py;  RUN/checkpoints/latest names the newest

The loop, its optimiser (the paper's AdamW + warm-up + cosine schedule) and what `--resume` restores are
`meco_policy.pipeline.training`; this module is the command line over `training.train`.

Multi-GPU / multi-node: `torchrun --nproc_per_node N -m meco_policy.train ...` (NCCL on GPU, gloo on
CPU). `--batch-size` is per process; only rank 0 logs and writes checkpoints.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Sequence

import torch.distributed as dist

from meco_envs.dataset import list_episodes
from meco_policy.cli import add_dataclass_args, exit_with_error, parse_config, run_cli
from meco_policy.pipeline.configuration_policy import EvalConfig, TrainConfig
from meco_policy.pipeline.evaluation import evaluate
from meco_policy.pipeline.run_assets import top_up_command
from meco_policy.pipeline.training import TrainResult, train


def _check_cli_paths(parser: argparse.ArgumentParser, cfg: TrainConfig, episodes_given: bool) -> None:
    """Refuse (one error line, exit 2) an explicit --episodes the existing dataset cannot serve, and an --out
    that cannot be created or written, before any collection, caching or training starts."""
    dataset = Path(cfg.dataset_dir())
    if episodes_given and dataset.is_dir():
        present = len(list_episodes(dataset))
        if 0 < present < cfg.episodes:
            exit_with_error(parser, f"--episodes {cfg.episodes}: {dataset} holds only {present} episodes; top it "
                            f"up with {top_up_command(cfg.env, dataset, cfg.episodes)} or pass --episodes {present}")
    out = Path(cfg.out_dir())
    existing = next(p for p in (out, *out.absolute().parents) if p.exists())  # nothing is created here
    if not existing.is_dir():
        exit_with_error(parser, f"--out {out}: cannot create it, {existing} is not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        exit_with_error(parser, f"--out {out}: {existing} is not writable")


def main(argv: Sequence[str] | None = None) -> TrainResult:
    parser = argparse.ArgumentParser(prog="python -m meco_policy.train", description=__doc__.split("\n")[0])
    add_dataclass_args(parser, TrainConfig)
    cfg = parse_config(parser, TrainConfig, argv)  # a bad value: one `prog: error:` line, exit 2
    episodes_given = parser.parse_args(argv, namespace=argparse.Namespace(episodes=None)).episodes is not None
    _check_cli_paths(parser, cfg, episodes_given)
    try:
        result = train(cfg)
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    if cfg.eval_episodes > 0 and not result.interrupted and int(os.environ.get("RANK", "0")) == 0:
        evaluate(EvalConfig(ckpt=str(result.run_dir), env=cfg.env, episodes=cfg.eval_episodes,
                            workers=max(1, min(2, os.cpu_count() or 1))))
    return result


if __name__ == "__main__":
    run_cli("python -m meco_policy.train", main)
