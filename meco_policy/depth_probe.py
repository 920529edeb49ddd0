"""Representation probing (the paper's depth probe): does 4D co-training put depth into the deployed tokens?

    python -m meco_policy.depth_probe --runs runs/fastwam runs/meco [--dataset DIR] [--steps 600] [--out FILE]

For each run the deployed video-action model is frozen. Its hidden states of the current-frame
video tokens f0 from the last (up to) four layers are concatenated per patch, and a small head
(LayerNorm -> MLP) is trained to predict the patch's depth map at 1/4 image resolution from them.
Train frames come from the run's training episodes, test frames from its held-out episodes, so the
head is scored on scenes it never saw. Reported: AbsRel and RMSE (m) on pixels with valid depth,
for every run, plus a constant-depth baseline (the train-set mean) for scale.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

from meco_policy.cli import run_cli
from meco_policy.pipeline.atomic import atomic_write_json
from meco_policy.pipeline.probe import probe_runs


def main(argv: Sequence[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m meco_policy.depth_probe", description=__doc__.split("\n")[0])
    parser.add_argument("--runs", nargs="+", required=True, help="run folders (e.g. a fastwam and a meco run)")
    parser.add_argument("--dataset", default=None, help="dataset folder; default: the one each run trained on")
    parser.add_argument("--steps", type=int, default=600, help="probe-head optimisation steps")
    parser.add_argument("--every", type=int, default=4, help="use every n-th frame")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="runs/depth_probe.json")
    args = parser.parse_args(argv)
    dataset = Path(args.dataset) if args.dataset else None
    result = probe_runs([Path(r) for r in args.runs], dataset, args.steps, args.every, args.seed)
    atomic_write_json(Path(args.out), result)
    print(result["table_markdown"])
    return result


if __name__ == "__main__":
    run_cli("python -m meco_policy.depth_probe", main)
