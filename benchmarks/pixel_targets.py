"""The pixel policies' targets: `python -m meco_policy.train` with its defaults, timed from nothing to SR.

For every (env id, variant, seed) it runs the training command with its defaults (collection when the
dataset is missing, tokenizer, frame cache, localiser, WAM, then the 50-episode evaluation on held-out seeds)
as a subprocess, times the whole wall clock, and reads the evaluation's results.json. Runs of one env id share
its dataset and frozen encoders, so only the first run of an env pays for collection and caching; its time is
reported as it happened.

    python benchmarks/pixel_targets.py [--envs MecoStackCubes-v0 MecoSortCubes-v0] [--variants fastwam meco]
        [--seeds 0 1 2] [--out benchmarks/results/targets] [--extra-args "--time-budget-min 30"]
    python benchmarks/pixel_targets.py --record runs/RUN --wall-min 58.2 [--out benchmarks/results/targets]
    python benchmarks/pixel_targets.py --record runs/RUN-loc-new [--out benchmarks/results/targets]
    python benchmarks/pixel_targets.py --table benchmarks/results/targets/targets.json [--readme README.md]
        [--ladder benchmarks/results/learnability/*.json]

The table gives SR per seed, mean and 95 % interval over seeds (Student t), and meco - fastwam per env id as
the mean of the per-seed differences with its interval.

A run made by `benchmarks/swap_localiser.py` (it has a `provenance.json`) is an earlier run's WAM with a
localiser trained for it again. The WAM reads the localiser only at deployment, so at today's defaults such a row
is the same recipe, but it was not timed from nothing: its rows are grouped apart, marked in the recipe column,
and pooled with the timed runs of today's defaults only in a last line that says so.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from meco_envs.expert import EXPERT_VERSION  # noqa: E402
from meco_policy.pipeline.confidence import mean_ci95  # noqa: E402
from meco_policy.pipeline.configuration_policy import EPISODES, default_episodes, default_values  # noqa: E402
from meco_policy.pipeline.report_tables import (  # noqa: E402
    recipe_changes, run_dataset_episodes, run_expert_version, todays_frame,
)
from meco_policy.report import replace_block  # noqa: E402

MARKS = ("<!-- meco-targets:start -->", "<!-- meco-targets:end -->")
SWAP_FILE = "provenance.json"
"""Written by `benchmarks/swap_localiser.py` into a run whose localiser it replaced."""
SWAP_MARK = " · localiser retrained under an earlier WAM"
"""Appended to the recipe of a swapped run's row: same recipe, not timed from nothing."""
# What a row is keyed by already, or what changes the run's speed but not its recipe.
_NOT_A_RECIPE = frozenset({"env", "variant", "seed", "num_threads", "dataset"})


def recipe_label(row: dict) -> str:
    """How a row's run differs from today's `TrainConfig` defaults: "defaults", the changed fields, or
    "not recorded" for a row stored before rows kept their run's config."""
    if "train" not in row:
        return "not recorded"
    today = default_values(row["env"]) | {"expert_version": EXPERT_VERSION, "env": row["env"]}
    overrides = json.loads(today["model_overrides"]) | {"localiser.frame": todays_frame(row["env"])}
    today["model_overrides"] = json.dumps(overrides)  # today's auto, resolved as a run records it
    change = recipe_changes(today, {"expert_version": 1} | row["train"], ignore=_NOT_A_RECIPE)
    changes = [] if change == "baseline" else [change]
    trained_on = row.get("dataset_episodes", EPISODES)  # rows recorded before the key all trained on 1000
    if trained_on != default_episodes(row["env"]):
        changes.insert(0, f"demos={trained_on}")  # the recipe table's name for it too
    return ", ".join(changes) or "defaults"


def group_label(row: dict) -> str:
    """The recipe column of a row: its recipe, marked when the run is a localiser swap."""
    return recipe_label(row) + (SWAP_MARK if row.get("localiser_swap") else "")


def run_one(env: str, variant: str, seed: int, out: Path, extra: list[str]) -> dict:
    """Train + evaluate one configuration with the command's defaults; the row of the results file."""
    run_dir = out / env / variant / f"s{seed}"
    cmd = [sys.executable, "-m", "meco_policy.train", "--env", env, "--variant", variant, "--seed", str(seed),
           "--out", str(run_dir), *extra]
    if (run_dir / "checkpoints").is_dir():
        cmd.append("--resume")
    print("$", shlex.join(cmd), flush=True)
    t0 = time.monotonic()
    proc = subprocess.run(cmd)
    return run_row(env, variant, seed, run_dir, (time.monotonic() - t0) / 60, proc.returncode)


def run_row(env: str, variant: str, seed: int, run_dir: Path, wall_min: float, exit_code: int) -> dict:
    """The results-file row of one finished run: its wall time and its evaluation's SR / PR when present."""
    res_path = run_dir / "eval" / env / "results.json"
    row = {"env": env, "variant": variant, "seed": seed, "run": str(run_dir), "wall_min": wall_min,
           "exit_code": exit_code}
    cfg_path = run_dir / "train_config.json"
    if cfg_path.is_file():  # the recipe it ran, so a later change of the defaults does not relabel it
        row["train"] = json.loads(cfg_path.read_text()) | {"expert_version": run_expert_version(run_dir)}
        row["dataset_episodes"] = run_dataset_episodes(run_dir)  # what it trained on, not what it would collect
    if (run_dir / SWAP_FILE).is_file():
        row["localiser_swap"] = json.loads((run_dir / SWAP_FILE).read_text())["wam_from"]
    if res_path.is_file():
        res = json.loads(res_path.read_text())
        row.update(success_rate=res["success_rate"]["mean"], progress_rate=res["progress_rate"]["mean"],
                   episodes=len(res["success_rate"]["per_episode"]))
    return row


def ladder_rows(learnability: list[dict], env: str) -> list[str]:
    """Table lines of the expert and the 1000-demo privileged baseline of `env` (benchmarks/learnability.py)."""
    lines = []
    for doc in learnability:
        if doc["env_id"] != env:
            continue
        for name, label in (("expert", "expert (scripted, reads the simulator)"),
                            ("privileged-1000", "privileged MLP on the cube poses, 1000 demos")):
            if name in doc["rows"]:
                r = doc["rows"][name]
                lines.append(f"| {env} | {label} | -- | 1 | {r['success_rate']:.0f} | {r['success_rate']:.1f} | "
                             f"{r['progress_rate']:.1f} | -- |")
    return lines


def targets_table(rows: list[dict], learnability: list[dict] | None = None) -> str:
    """Markdown: one line per (env, variant, recipe) with per-seed SR, mean ± CI, wall time; then meco - fastwam
    per env and recipe. A recipe is how the runs differ from today's training defaults, so runs made before a
    default changed are never pooled with runs made after.

    With `learnability` documents, each env id's expert and privileged rows come first (the ladder)."""
    lines = ["| env id | policy | recipe vs today's defaults | seeds | SR % per seed | SR % mean ± 95 % CI | "
             "PR % mean | wall min per run |",
             "|---|---|---|---|---|---|---|---|"]
    groups: dict[tuple[str, str, str], list[dict]] = {}
    for r in rows:
        if "success_rate" in r:
            groups.setdefault((r["env"], r["variant"], group_label(r)), []).append(r)
    shown: set[str] = set()
    order = sorted(groups.items(), key=lambda kv: (kv[0][0], not kv[0][2].startswith("defaults"), kv[0][2],
                                                   kv[0][1] != "fastwam"))
    for (env, variant, recipe), rs in order:
        if env not in shown:
            lines += ladder_rows(learnability or [], env)
            shown.add(env)
        rs = sorted(rs, key=lambda r: r["seed"])
        sr, ci = mean_ci95([r["success_rate"] for r in rs])
        pr, _ = mean_ci95([r["progress_rate"] for r in rs])
        walls = ", ".join("--" if r["wall_min"] is None else f"{r['wall_min']:.0f}" for r in rs)
        per_seed = ", ".join(f"{r['success_rate']:.0f}" for r in rs)
        spread = f"{sr:.1f} ± {ci:.1f}" if len(rs) > 1 else f"{sr:.1f} (one seed: no interval)"
        lines.append(f"| {env} | {variant} | {recipe} | {len(rs)} | {per_seed} | {spread} | {pr:.1f} | {walls} |")
    diffs = []
    for env, recipe in sorted({(e, rc) for e, _, rc in groups},
                              key=lambda k: (k[0], not k[1].startswith("defaults"), k[1])):
        meco = {r["seed"]: r["success_rate"] for r in groups.get((env, "meco", recipe), [])}
        fast = {r["seed"]: r["success_rate"] for r in groups.get((env, "fastwam", recipe), [])}
        difference = paired_difference(meco, fast)
        if difference:
            diffs.append(f"- {env}, recipe {recipe}: {difference}")
    diffs += pooled_defaults(rows)
    return "\n".join(lines + ([""] + diffs if diffs else []))


def paired_difference(meco: dict[int, float], fastwam: dict[int, float]) -> str | None:
    """meco - fastwam over the seeds both have ({seed: SR}), with its t interval; None when they share none."""
    paired = [meco[s] - fastwam[s] for s in sorted(set(meco) & set(fastwam))]
    if not paired:
        return None
    d, ci = mean_ci95(paired)
    spread = f"{d:+.1f} ± {ci:.1f}" if len(paired) > 1 else f"{d:+.1f} (no interval)"
    return f"meco - fastwam = {spread} SR points over {len(paired)} paired seeds"


def pooled_defaults(rows: list[dict]) -> list[str]:
    """Per env id where a swapped row at today's defaults fills a seed no timed run has: the timed and the swapped
    runs of the defaults as one sample of seeds (a timed run wins a seed both have), each variant's mean ± CI and
    meco - fastwam."""
    at_defaults = [r for r in rows if "success_rate" in r and recipe_label(r) == "defaults"]
    lines = []
    for env in sorted({r["env"] for r in at_defaults if r.get("localiser_swap")}):
        by_seed: dict[str, dict[int, dict]] = {"fastwam": {}, "meco": {}}
        for r in sorted(at_defaults, key=lambda r: not r.get("localiser_swap")):  # timed rows come last and win
            if r["env"] == env and r["variant"] in by_seed:
                by_seed[r["variant"]][r["seed"]] = r
        if not any(r.get("localiser_swap") for seeds in by_seed.values() for r in seeds.values()):
            continue  # timed runs cover every swapped seed: the table's defaults rows already say it all
        parts = []
        for variant, seeds in by_seed.items():
            if seeds:
                sr, ci = mean_ci95([seeds[s]["success_rate"] for s in sorted(seeds)])
                per = ", ".join(f"{seeds[s]['success_rate']:.0f}{'*' if seeds[s].get('localiser_swap') else ''}"
                                for s in sorted(seeds))
                parts.append(f"{variant} {per}: {sr:.1f}" + (f" ± {ci:.1f}" if len(seeds) > 1 else ""))
        difference = paired_difference(*({s: r["success_rate"] for s, r in by_seed[v].items()}
                                         for v in ("meco", "fastwam")))
        if difference:
            parts.append(difference)
        lines.append(f"- {env}, today's defaults, timed runs and localiser swaps (*) pooled by seed: "
                     + "; ".join(parts))
    return lines


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="*", default=["MecoStackCubes-v0", "MecoSortCubes-v0"])
    p.add_argument("--variants", nargs="*", default=["fastwam", "meco"])
    p.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2])
    p.add_argument("--out", default="benchmarks/results/targets", help="run folders and targets.json")
    p.add_argument("--extra-args", default="", help="more `meco_policy.train` arguments, quoted (default: none)")
    p.add_argument("--table", nargs="*", default=None, help="print the table of these targets.json files and exit")
    p.add_argument("--readme", default=None, help="with --table: write it into this file's targets block")
    p.add_argument("--ladder", nargs="*", default=[],
                   help="with --table: benchmarks/learnability.py JSON files whose expert and privileged rows lead")
    p.add_argument("--record", default=None, metavar="RUN",
                   help="add a run the training command made outside this script (its train_config.json names "
                        "env, variant and seed) to OUT/targets.json, with --wall-min, and exit")
    p.add_argument("--wall-min", type=float, default=None,
                   help="with --record: the run's measured wall time (not for a localiser swap, never timed)")
    args = p.parse_args()
    if args.record is not None:
        swap = (Path(args.record) / SWAP_FILE).is_file()
        if args.wall_min is None and not swap:
            p.error("--record needs --wall-min, the run's measured wall time from nothing to results")
        if args.wall_min is not None and swap:
            p.error(f"--record {args.record}: a localiser swap ({SWAP_FILE}) was not timed from nothing; "
                    "drop --wall-min")
        cfg_path = Path(args.record) / "train_config.json"
        if not cfg_path.is_file():
            p.error(f"--record {args.record}: no train_config.json there")
        cfg = json.loads(cfg_path.read_text())
        row = run_row(cfg["env"], cfg["variant"], cfg["seed"], Path(args.record), args.wall_min, 0)
        if "success_rate" not in row:
            p.error(f"--record {args.record}: no eval/{cfg['env']}/results.json there")
        _store(Path(args.out), row)
        return
    if args.table is not None:
        rows = [r for t in args.table for r in json.loads(Path(t).read_text())["rows"]]
        table = targets_table(rows, [json.loads(Path(f).read_text()) for f in args.ladder])
        print(table)
        if args.readme:
            readme = Path(args.readme)
            readme.write_text(replace_block(readme.read_text(), table, MARKS))
        return
    out = Path(args.out)
    results_path = out / "targets.json"
    doc = json.loads(results_path.read_text()) if results_path.is_file() else {"rows": []}
    # Done means a result with today's defaults; a grid with --extra-args runs every configuration.
    done = set() if args.extra_args else {(r["env"], r["variant"], r["seed"]) for r in doc["rows"]
                                          if "success_rate" in r and group_label(r) == "defaults"}
    for env in args.envs:
        for seed in args.seeds:
            for variant in args.variants:
                if (env, variant, seed) in done:
                    continue
                doc = _store(out, run_one(env, variant, seed, out, shlex.split(args.extra_args)))
                print(targets_table(doc["rows"]), flush=True)


def _row_key(row: dict) -> tuple[str, str, int, str]:
    return row["env"], row["variant"], row["seed"], group_label(row)


def _store(out: Path, row: dict) -> dict:
    """Put `row` into OUT/targets.json in place of any row of the same (env, variant, seed, recipe); the
    document."""
    out.mkdir(parents=True, exist_ok=True)
    results_path = out / "targets.json"
    doc = json.loads(results_path.read_text()) if results_path.is_file() else {"rows": []}
    key = _row_key(row)
    doc["rows"] = [r for r in doc["rows"] if _row_key(r) != key] + [row]
    results_path.write_text(json.dumps(doc, indent=2))  # after every run: a crash loses none
    return doc


if __name__ == "__main__":
    main()
