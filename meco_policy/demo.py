"""`make demo`: the whole pipeline on a short CPU budget, end to end.

    python -m meco_policy.demo [--out outputs/demo] [--episodes 1000] [--train-minutes 15] [--eval-episodes 10]

1. collect a MecoStackCubes-v0 demonstration set, 1000 episodes by default (skipped when it exists),
2. cache the frames (the pixels tokenizer of `CPU_RECIPE` has nothing to train), then train MECo-WAM tiny
   and its cube localiser side by side (one core each) for a short wall-clock budget,
3. evaluate the policy in closed loop (SR/PR/CR/CT, mp4 rollouts),
4. write a report folder: report.md with the tables, the loss curve and the videos,
5. drive the simulated arm through the CAN driver stack with `drivers.run_arm --can sim` on a few held-out
   layouts (seeds after the evaluation's), when that module exists (skipped with a message otherwise).

The demo's budget is far below the results runs of the README, so its success rate is not the
method's: it shows that every stage runs and connects.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Sequence

from meco_policy.cli import run_cli
from meco_policy.pipeline.configuration_policy import CPU_RECIPE, EvalConfig, TrainConfig
from meco_policy.pipeline.evaluation import evaluate
from meco_policy.pipeline.report_tables import build_report
from meco_policy.pipeline.training import train


def _run_arm(run_dir: Path, out: Path, timeout_s: float, episodes: int, seed: int) -> str:
    """Run `python -m drivers.run_arm --can sim --policy RUN` for `episodes` held-out layouts; a one-line outcome."""
    if importlib.util.find_spec("drivers.run_arm") is None:
        return "skipped: drivers.run_arm does not exist yet"
    results = out / "run_arm.json"
    results.unlink(missing_ok=True)
    cmd = [sys.executable, "-m", "drivers.run_arm", "--can", "sim", "--policy", str(run_dir), "--task", "stack",
           "--max-seconds", "20", "--episodes", str(episodes), "--seed", str(seed), "--results-json", str(results)]
    log = out / "run_arm.log"
    try:
        with open(log, "w") as f:
            proc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return f"stopped after {timeout_s:.0f} s (log: {log})"
    return arm_outcome(proc.returncode, results, log, seed)


def arm_outcome(code: int, results: Path, log: Path, seed: int) -> str:
    """One line on a `run_arm` stage: episodes that succeeded, on which seeds, and how each ended."""
    if not results.is_file():
        return f"exit code {code}, no results written (log: {log})"
    eps = json.loads(results.read_text())["episodes"]
    won = [seed + i for i, e in enumerate(eps) if e.get("success")]
    ends = ", ".join(sorted({str(e.get("end", "?")) for e in eps}))
    head = f"{len(won)} of {len(eps)} episodes succeeded (held-out seeds {seed}..{seed + len(eps) - 1}"
    head += f"; success on {', '.join(map(str, won))})" if won else ")"
    return f"{head}, exit code {code}, episodes ended by: {ends} (log: {log})"


def run_demo(out: Path, episodes: int, train_minutes: float, eval_episodes: int, steps: int,
             arm_timeout_s: float, arm_episodes: int = 3) -> Path:
    """Run the demo pipeline; returns the report file."""
    out.mkdir(parents=True, exist_ok=True)
    run_dir = out / "run"
    # The localiser trains beside the WAM for the same minutes, so neither waits for the other.
    cfg = TrainConfig(env="MecoStackCubes-v0", dataset=str(out / "data" / "stack"), episodes=episodes,
                      steps=steps, time_budget_min=train_minutes, out=str(run_dir),
                      resume=(run_dir / "checkpoints" / "latest").is_file(), ckpt_every=500,
                      model_overrides=json.dumps({**CPU_RECIPE, "localiser.train_minutes": train_minutes}))
    result = train(cfg)
    results = evaluate(EvalConfig(ckpt=str(run_dir), env=cfg.env, episodes=eval_episodes, workers=2,
                                  videos=2, label="MECo-WAM tiny (demo)", ensemble_decay=ENSEMBLE_DECAY))
    # The arm's layouts follow the evaluation's, so both are held out from the data and from each other.
    arm = _run_arm(run_dir, out, arm_timeout_s, arm_episodes, EvalConfig.seed + eval_episodes)
    report = build_report([run_dir])
    media = sorted((run_dir / "eval" / cfg.env).glob("*.mp4"))
    shutil.copyfile(run_dir / "loss_curve.png", out / "loss_curve.png")
    lines = [
        "# MECo-WAM demo", "",
        f"Trained {result.steps_done} steps in {result.elapsed_s / 60:.1f} min "
        f"(budget {train_minutes} min) on {episodes} demonstrations; evaluated on {eval_episodes} episodes.", "",
        report, "", "![loss curve](loss_curve.png)", "",
        "Rollouts: " + ", ".join(str(p.relative_to(out)) for p in media), "",
        f"drivers.run_arm --can sim: {arm}", "",
        verdict(results["success_rate"]["mean"], eval_episodes),
    ]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    print(f"demo report: {out / 'report.md'}  |  drivers.run_arm: {arm}")
    print(lines[-1])
    return out / "report.md"


DEMO_EPISODES = 1000
"""Demonstrations the demo collects: the training command's count. With 300 the demo measured 20 % SR over 10
episodes; with 1000 (2.2 min more of collection and caching) 62 % and 60 % over 50 in two runs, at about the
same 5000 steps."""
ENSEMBLE_DECAY = 0.02
"""Temporal ensembling of the evaluation (the recipe table's best setting)."""
DEMO_TARGET_SR = 50.0
"""The success rate the demo is meant to show on MecoStackCubes-v0 (percent of its evaluation episodes)."""


def verdict(success_rate: float, episodes: int) -> str:
    """The demo's last line: the measured SR, and whether the demo budget reached the target."""
    head = f"measured SR {success_rate:.1f}% over {episodes} episodes on MecoStackCubes-v0"
    if success_rate >= DEMO_TARGET_SR:
        return f"{head}: at or above the demo's {DEMO_TARGET_SR:.0f}% target."
    return (f"{head}: below the demo's {DEMO_TARGET_SR:.0f}% target. The same demo measured 62% and 60% over 50 "
            "episodes in two runs on an idle 2-core machine (about 5000 steps each); fewer steps (a slower or "
            "busier machine) or the spread of a short run can leave it short. The closest command is "
            "`python -m meco_policy.train` with its defaults (1000 demonstrations, 45 min of MECo-WAM training "
            "beside a 30-min localiser, 48-50 min from nothing on 2 cores): 94, 86 and 94% SR over 50 held-out "
            "episodes for meco training seeds 0, 1 and 2. "
            "What each lever did is in the README's pixel-policy recipe table.")


def main(argv: Sequence[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(prog="python -m meco_policy.demo", description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="outputs/demo", help="demo folder (data, run, report)")
    parser.add_argument("--episodes", type=int, default=DEMO_EPISODES, help="demonstrations to collect")
    parser.add_argument("--train-minutes", type=float, default=15.0, help="wall-clock training budget")
    parser.add_argument("--steps", type=int, default=TrainConfig.steps,
                        help="step cap; the LR anneals over the training budget when that ends first")
    parser.add_argument("--eval-episodes", type=int, default=10, help="closed-loop evaluation episodes")
    parser.add_argument("--arm-episodes", type=int, default=3,
                        help="drivers.run_arm --can sim episodes (20 s each) on held-out layouts")
    parser.add_argument("--arm-timeout-s", type=float, default=300.0, help="cap on the drivers.run_arm stage")
    args = parser.parse_args(argv)
    if args.arm_episodes < 1:
        parser.error(f"argument --arm-episodes: expected >= 1, got {args.arm_episodes}")
    return run_demo(Path(args.out), args.episodes, args.train_minutes, args.eval_episodes, args.steps,
                    args.arm_timeout_s, args.arm_episodes)


if __name__ == "__main__":
    run_cli("python -m meco_policy.demo", main)
