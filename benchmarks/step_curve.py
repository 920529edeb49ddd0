"""Closed-loop success against training step, from one run's kept checkpoints: what a shorter budget gives up.

    python benchmarks/step_curve.py runs/s2-meco-stack --steps 3000 5000 7500 [--episodes 50] [--workers 2]
        [--out benchmarks/results/step_curve/s2-meco-stack]
    python benchmarks/step_curve.py runs/s2-meco-stack --plot-only --out benchmarks/results/step_curve/s2-meco-stack

The run must still hold those checkpoints (train with `--keep-checkpoints 40` to keep every one). Each is
evaluated as `python -m meco_policy.evaluate` evaluates a run, on the same held-out seeds. A run saves its
localiser into its checkpoints only once the localiser has finished training, so an earlier checkpoint is
evaluated with the run's final localiser (the point says which): the curve is the WAM's. An intermediate
checkpoint's learning rate has not annealed, so each point is what stopping there gave, not what a run
budgeted for that many steps would give. The run's own final evaluation is the last point. Writes
step_curve.json and step_curve.png into `--out`; a point already evaluated there is reused, and `--plot-only`
redraws the figure from a step_curve.json.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from meco_policy.model.localiser import WEIGHTS_FILE  # noqa: E402
from meco_policy.pipeline.atomic import atomic_write_json  # noqa: E402
from meco_policy.pipeline.checkpoint import CHECKPOINTS_DIR, MANIFEST_FILE, resolve_checkpoint  # noqa: E402
from meco_policy.pipeline.confidence import wilson_ci95  # noqa: E402
from meco_policy.pipeline.configuration_policy import EvalConfig  # noqa: E402
from meco_policy.pipeline.localiser_training import LOG_FILE  # noqa: E402

LOCALISER_FILES = (WEIGHTS_FILE, LOG_FILE)
"""What a checkpoint holds of its localiser (weights, training log)."""


def checkpoint_step(ckpt: Path) -> int:
    """The training step of a `step_NNNNNN` checkpoint folder."""
    name = ckpt.name
    if not name.startswith("step_") or not name[5:].isdigit():
        raise ValueError(f"{ckpt}: not a step_NNNNNN checkpoint folder")
    return int(name[5:])


def with_final_localiser(ckpt: Path, final: Path, dest: Path) -> Path:
    """A copy of `ckpt` (hard links) holding `final`'s localiser files, its manifest extended to list them."""
    manifest = json.loads((ckpt / MANIFEST_FILE).read_text())
    final_files = json.loads((final / MANIFEST_FILE).read_text())["files"]
    dest.mkdir(parents=True, exist_ok=True)
    for name in manifest["files"]:
        if not (dest / name).exists():
            os.link(ckpt / name, dest / name)
    for name in LOCALISER_FILES:
        if name in final_files:
            shutil.copyfile(final / name, dest / name)
            manifest["files"][name] = final_files[name]
    atomic_write_json(dest / MANIFEST_FILE, manifest)
    return dest


def point(results: dict, ckpt: Path, localiser_from: Path) -> dict:
    """One curve point: checkpoint `ckpt`'s step, SR / PR with the SR's interval, and the localiser it ran with
    (that of checkpoint `localiser_from`)."""
    wins = [bool(s) for s in results["success_rate"]["per_episode"]]
    low, high = wilson_ci95(sum(wins), len(wins))
    row = {"step": checkpoint_step(ckpt), "episodes": len(wins), "success_rate": results["success_rate"]["mean"],
           "sr_ci95": [round(low, 1), round(high, 1)], "progress_rate": results["progress_rate"]["mean"],
           "seed": results["config"]["seed"], "checkpoint": ckpt.name, "localiser_from": localiser_from.name}
    log = localiser_from / LOG_FILE
    if log.is_file():
        doc = json.loads(log.read_text())
        row["localiser_steps"] = doc.get("steps")
        row["localiser_mm"] = (doc.get("held_out_mm") or {}).get("mean")
    return row


def evaluate_step(run: Path, step: int, out: Path, env: str, episodes: int, workers: int, seed: int) -> dict:
    """Evaluate RUN's checkpoint at `step` (reusing an earlier evaluation in `out`); its curve point."""
    ckpt = run / CHECKPOINTS_DIR / f"step_{step:06d}"
    if not ckpt.is_dir():
        kept = sorted(p.name for p in (run / CHECKPOINTS_DIR).glob("step_*"))
        raise FileNotFoundError(f"{ckpt} is not kept (the run has {', '.join(kept) or 'none'}); "
                                "train with --keep-checkpoints 40 to keep them all")
    target = out / f"step_{step:06d}"
    done = target / "results.json"
    final = resolve_checkpoint(run)
    localiser_from = ckpt if (ckpt / LOCALISER_FILES[0]).is_file() else final
    if not done.is_file():
        from meco_policy.pipeline.evaluation import evaluate  # here: imports MuJoCo and torch, not needed to plot
        evaluated = ckpt
        if localiser_from is not ckpt:
            evaluated = with_final_localiser(ckpt, final, run / "step_curve_checkpoints" / ckpt.name)
        evaluate(EvalConfig(ckpt=str(evaluated), env=env, episodes=episodes, workers=workers, seed=seed, videos=0,
                            out=str(target)))
    return point(json.loads(done.read_text()), ckpt, localiser_from)


def final_point(run: Path, env: str) -> dict | None:
    """The run's own evaluation (its last checkpoint) as a curve point, when it has one."""
    res = run / "eval" / env / "results.json"
    if not res.is_file():
        return None
    final = resolve_checkpoint(run)
    return point(json.loads(res.read_text()), final, final)


def plot(rows: list[dict], title: str, png: Path) -> Path:
    """SR (with its 95 % interval) and PR against training step."""
    import matplotlib  # here: slow to import, only for the figure

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [r["step"] for r in rows]
    sr = [r["success_rate"] for r in rows]
    err = [[s - r["sr_ci95"][0] for s, r in zip(sr, rows)], [r["sr_ci95"][1] - s for s, r in zip(sr, rows)]]
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    ax.errorbar(steps, sr, yerr=err, marker="o", capsize=3, label="SR % (95 % Wilson interval)")
    ax.plot(steps, [r["progress_rate"] for r in rows], marker="s", ls="--", label="PR %")
    ax.set_xlabel("training step")
    ax.set_ylabel("% of held-out episodes")
    ax.set_ylim(0, 100)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png


def table(rows: list[dict]) -> str:
    """Markdown table of the curve."""
    lines = ["| WAM step | SR % | 95 % interval | PR % | localiser from | localiser steps | localiser mm (held out) |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        mm = r.get("localiser_mm")
        lines.append(f"| {r['step']} | {r['success_rate']:.0f} | {r['sr_ci95'][0]:.0f}-{r['sr_ci95'][1]:.0f} | "
                     f"{r['progress_rate']:.0f} | {r.get('localiser_from', '--')} | {r.get('localiser_steps', '--')} | "
                     f"{'--' if mm is None else f'{mm:.1f}'} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run", type=Path, help="training run folder")
    parser.add_argument("--steps", type=int, nargs="*", default=[], help="checkpoint steps to evaluate")
    parser.add_argument("--env", default=None, help="env id; default: the run's training env")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=EvalConfig.seed, help="first held-out seed")
    parser.add_argument("--out", type=Path, default=None, help="default: RUN/step_curve")
    parser.add_argument("--plot-only", action="store_true", help="reuse the evaluations already in --out")
    args = parser.parse_args(argv)
    cfg_file = args.run / "train_config.json"
    if not cfg_file.is_file():
        parser.error(f"{args.run}: not a training run (no train_config.json)")
    env = args.env or json.loads(cfg_file.read_text())["env"]
    out = args.out or args.run / "step_curve"
    if args.plot_only:  # the saved points: the run's checkpoints may be gone by now
        saved = out / "step_curve.json"
        if not saved.is_file():
            parser.error(f"--plot-only: {saved} does not exist yet")
        rows = json.loads(saved.read_text())["rows"]
    else:
        rows = [evaluate_step(args.run, s, out, env, args.episodes, args.workers, args.seed) for s in sorted(args.steps)]
        last = final_point(args.run, env)
        if last is not None and last["seed"] == args.seed and all(r["step"] != last["step"] for r in rows):
            rows.append(last)
    if not rows:
        parser.error("no curve points: pass --steps, or evaluate some first")
    rows.sort(key=lambda r: r["step"])
    doc = {"run": args.run.name, "env": env, "rows": rows}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "step_curve.json", doc)
    png = plot(rows, f"{args.run.name} on {env}: SR against training step", out / "step_curve.png")
    print(table(rows))
    print(f"wrote {out / 'step_curve.json'} and {png}")


if __name__ == "__main__":
    main()
