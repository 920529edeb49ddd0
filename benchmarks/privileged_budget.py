"""How much training the privileged MLP needs: held-out SR against batch size, steps and learning rate.

    python benchmarks/privileged_budget.py [--dataset data/pix/stack] [--env MecoStackCubes-v0]
        [--budgets 32x3000 32x16000 256x16000 ...] [--episodes 30] [--out benchmarks/results/privileged_budget.json]
    python benchmarks/privileged_budget.py --table benchmarks/results/privileged_budget.json [--readme README.md]

Each budget is BATCHxSTEPS or BATCHxSTEPSxLR. The MLP (`meco_policy.pipeline.privileged`) reads the same
22 features the WAM's a0 token gets with the localiser (joints + exact role-ordered cube poses), so at the
WAM's own batch and steps it tells whether a WAM's gap is its architecture or its training budget.
Evaluation: closed loop, temporal ensembling, seeds from 100000 (disjoint from the data's). The results file
is rewritten after every row.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

MARKS = ("<!-- meco-privileged-budget:start -->", "<!-- meco-privileged-budget:end -->")
DEFAULT_BUDGETS = ["32x1000", "32x3000", "32x3000x0.003", "32x6000", "32x16000", "8x16000", "16x12000",
                   "256x2000", "256x6000", "256x16000"]


def parse_budget(text: str) -> tuple[int, int, float]:
    """BATCHxSTEPS[xLR] -> (batch, steps, lr); lr defaults to the baseline's 1e-3."""
    parts = text.lower().split("x")
    try:
        if len(parts) not in (2, 3):
            raise ValueError
        batch, steps = int(parts[0]), int(parts[1])
        lr = float(parts[2]) if len(parts) == 3 else 1e-3
    except ValueError:
        raise argparse.ArgumentTypeError(f"budget {text!r}: expected BATCHxSTEPS or BATCHxSTEPSxLR, e.g. 32x3000")
    if batch < 1 or steps < 1 or not lr > 0:
        raise argparse.ArgumentTypeError(f"budget {text!r}: batch and steps must be >= 1 and lr > 0")
    return batch, steps, lr


def run(args: argparse.Namespace) -> Path:
    import torch

    import meco_envs  # noqa: F401  (registers the env ids)
    from meco_envs.dataset import load_low_dim
    from meco_policy.pipeline.episode_metrics import aggregate
    from meco_policy.pipeline.evaluation import make_vec_factory, run_rollouts
    from meco_policy.pipeline.privileged import PrivilegedConfig, train_privileged

    torch.set_num_threads(args.threads)
    task = meco_envs.ENV_IDS[args.env]["task"]
    episodes = load_low_dim(Path(args.dataset))
    make_vec = make_vec_factory(args.env, None, "front", obs_type="state")
    seeds = list(range(args.seed, args.seed + args.episodes))
    out = Path(args.out)
    doc = {"env": args.env, "dataset": args.dataset, "demos": len(episodes), "eval_seeds": [seeds[0], seeds[-1]],
           "rows": []}
    for batch, steps, lr in args.budgets:
        cfg = PrivilegedConfig(batch_size=batch, steps=steps, lr=lr, time_budget_s=1e9, seed=0)
        policy, log = train_privileged(episodes, task, cfg, quiet=True)
        results, _ = run_rollouts(make_vec, policy, seeds, workers=1, max_steps=10_000)
        agg = aggregate(results)
        row = {"batch": batch, "steps": steps, "lr": lr, "windows": batch * steps, "train_s": log["train_s"],
               "success_rate": agg["success_rate"]["mean"], "progress_rate": agg["progress_rate"]["mean"]}
        doc["rows"].append(row)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(doc, indent=2) + "\n")
        print(f"batch {batch} x {steps} steps, lr {lr:g}: SR {row['success_rate']:.0f} %, PR "
              f"{row['progress_rate']:.0f} % ({log['train_s']:.0f} s)", flush=True)
    return out


def table(doc: dict) -> str:
    """Markdown table of a results file."""
    lines = [f"{doc['env']}, {doc['demos']} demonstrations, {doc['eval_seeds'][1] - doc['eval_seeds'][0] + 1} "
             f"held-out episodes (seeds {doc['eval_seeds'][0]}..{doc['eval_seeds'][1]})", "",
             "| batch | steps | lr | windows seen | SR % | PR % |", "|---|---|---|---|---|---|"]
    for r in sorted(doc["rows"], key=lambda r: (r["batch"], r["steps"], r["lr"])):
        lines.append(f"| {r['batch']} | {r['steps']} | {r['lr']:g} | {r['windows']:,} | {r['success_rate']:.0f} | "
                     f"{r['progress_rate']:.0f} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", default="data/pix/stack")
    parser.add_argument("--env", default="MecoStackCubes-v0")
    parser.add_argument("--budgets", nargs="+", type=parse_budget, default=[parse_budget(b) for b in DEFAULT_BUDGETS])
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=100_000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default="benchmarks/results/privileged_budget.json")
    parser.add_argument("--table", help="print the table of this results file instead of running")
    parser.add_argument("--readme", help="with --table: also write it between the markers in this file")
    args = parser.parse_args()
    if args.table:
        from meco_policy.report import replace_block

        text = table(json.loads(Path(args.table).read_text()))
        print(text)
        if args.readme:
            readme = Path(args.readme)
            readme.write_text(replace_block(readme.read_text(), text, MARKS))
        return
    if args.episodes < 1:
        parser.error("--episodes: expected >= 1")
    run(args)


if __name__ == "__main__":
    main()
