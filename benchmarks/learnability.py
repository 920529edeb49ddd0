"""Learnability ladder: can a policy that sees the exact cube poses learn these demonstrations?

Usage: python benchmarks/learnability.py [--ids ID ...] [--demos 300 1000] [--eval-episodes 50]
       [--noise 0.0] [--out benchmarks/results/learnability] [--data data/learnability]

For every env id: collect demonstrations with the scripted expert (reused when
the folder already holds enough), then on held-out seeds (from `EVAL_SEED`,
disjoint from the data's) report SR / PR / CR over `--eval-episodes` for the
expert and for `meco_policy.pipeline.privileged` trained on the first N demonstrations
for each N of `--demos`. Writes ``<out>/<id>.json`` per id, merged by
`meco_policy.report` into the README, and ``<out>/sr_vs_demos.png``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import gymnasium as gym  # noqa: E402
import torch  # noqa: E402

import meco_envs  # noqa: E402
from meco_envs.collect import SUMMARY_NAME, CollectConfig, collect  # noqa: E402
from meco_envs.dataset import list_episodes, load_low_dim  # noqa: E402
from meco_envs.expert import EXPERT_VERSION  # noqa: E402
from meco_envs.rollout import rollout_expert  # noqa: E402
from meco_policy.pipeline.episode_metrics import EpisodeResult, aggregate  # noqa: E402
from meco_policy.pipeline.evaluation import make_vec_factory, run_rollouts  # noqa: E402
from meco_policy.pipeline.privileged import PrivilegedConfig, train_privileged  # noqa: E402

EVAL_SEED = 1_000_000
"""First held-out evaluation seed; collection seeds start at 0 and stay far below it."""


def expert_metrics(env_id: str, seeds: list[int]) -> dict:
    """Aggregated metrics of the clean scripted expert on `seeds`."""
    env = gym.make(env_id, obs_type="state")
    expert, out = meco_envs.make_expert(env), []
    for s in seeds:
        r = rollout_expert(env, expert, seed=s)
        out.append(EpisodeResult(s, r.success, float(r.final_info["progress"]),
                                 float(r.final_info["corrections"]), r.final_info["completion_time"], r.steps))
    env.close()
    return aggregate(out)


def dataset_for(env_id: str, root: Path, episodes: int, noise: float, workers: int) -> Path:
    """A dataset of at least `episodes` demonstrations (collected unless already there)."""
    out = root / (env_id if noise == 0 else f"{env_id}-noise{noise:g}")
    summary = out / SUMMARY_NAME
    if summary.exists():
        old = json.loads(summary.read_text())
        if (len(list_episodes(out)) >= episodes and float(old["config"]["noise"]) == noise
                and int(old.get("expert_version", 1)) == EXPERT_VERSION):
            return out
    collect(CollectConfig(env_id=env_id, episodes=episodes, out=str(out), workers=workers, noise=noise,
                          image_size=32, overwrite=out.exists()))
    return out


def _summary(metrics: dict) -> dict:
    return {k: metrics[k]["mean"] for k in ("success_rate", "progress_rate", "corrections", "completion_time")}


def ladder(env_id: str, args: argparse.Namespace) -> dict:
    """Expert and privileged-baseline rows for one env id."""
    task = meco_envs.ENV_IDS[env_id]["task"]
    seeds = list(range(EVAL_SEED, EVAL_SEED + args.eval_episodes))
    rows = {"expert": {**_summary(expert_metrics(env_id, seeds)), "demos": None}}
    print(f"{env_id} expert: {rows['expert']}", flush=True)
    data = dataset_for(env_id, Path(args.data), max(args.demos), args.noise, args.workers)
    episodes = load_low_dim(data)
    make_vec = make_vec_factory(env_id, None, "front", obs_type="state")
    for n in args.demos:
        cfg = PrivilegedConfig(steps=args.steps, time_budget_s=args.budget_s, seed=args.seed)
        policy, log = train_privileged(episodes[:n], task, cfg, quiet=args.quiet)
        results, _ = run_rollouts(make_vec, policy, seeds, workers=1, max_steps=10_000)
        row = {**_summary(aggregate(results)), "demos": n, "noise": args.noise, "train_s": log["train_s"],
               "train_steps": log["steps"], "loss": log["loss"]}
        rows[f"privileged-{n}"] = row
        print(f"{env_id} privileged {n} demos: {row}", flush=True)
    return {"env_id": env_id, "eval_seeds": [seeds[0], seeds[-1]], "episodes": args.eval_episodes,
            "dataset": str(data), "expert_version": EXPERT_VERSION, "rows": rows}


def plot(out: Path) -> Path | None:
    """SR against number of demonstrations, one line per env id, from the JSON files in `out`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    for path in sorted(out.glob("*.json")):
        res = json.loads(path.read_text())
        pts = sorted((r["demos"], r["success_rate"]) for k, r in res["rows"].items() if k.startswith("privileged"))
        if pts:
            ax.plot(*zip(*pts), marker="o", label=res["env_id"])
    ax.set_xlabel("demonstrations")
    ax.set_ylabel("held-out SR (%)")
    ax.set_ylim(0, 100)
    ax.set_title("privileged-state baseline")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    png = out / "sr_vs_demos.png"
    fig.savefig(png, dpi=120)
    plt.close(fig)
    return png


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ids", nargs="*", default=list(meco_envs.ENV_IDS), help="env ids (default: all)")
    p.add_argument("--demos", type=int, nargs="+", default=[300, 1000], help="dataset sizes to train on")
    p.add_argument("--eval-episodes", type=int, default=50, help="held-out episodes per row")
    p.add_argument("--noise", type=float, default=0.0, help="DART noise scale of the collected data")
    p.add_argument("--steps", type=int, default=PrivilegedConfig.steps, help="baseline optimiser steps")
    p.add_argument("--budget-s", type=float, default=PrivilegedConfig.time_budget_s,
                   help="baseline training wall-time cap, s")
    p.add_argument("--seed", type=int, default=0, help="training seed")
    p.add_argument("--workers", type=int, default=2, help="collection workers")
    p.add_argument("--data", default="data/learnability", help="dataset root")
    p.add_argument("--out", default="benchmarks/results/learnability", help="results folder")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    args = p.parse_args()
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for env_id in args.ids:
        t0 = time.perf_counter()
        res = ladder(env_id, args)
        res["wall_s"] = time.perf_counter() - t0
        name = env_id if args.noise == 0 else f"{env_id}-noise{args.noise:g}"
        (out / f"{name}.json").write_text(json.dumps(res, indent=2))
    print(f"plot: {plot(out)}")


if __name__ == "__main__":
    main()
