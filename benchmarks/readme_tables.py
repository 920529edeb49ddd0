"""Rewrite every generated table of the README from the committed results, in one command.

    python benchmarks/readme_tables.py [--readme README.md] [--parity docs/can_path_parity.md] [--dry-run]

The run lists below say which archived runs (`benchmarks/results/recipe/`, written by `archive_run.py`) each
table shows; add a run's name here once it is archived. The tables are written by `python -m meco_policy.report`
(closed loop with the ablation sweep's archived runs, learnability, ladder, recipe) and
`benchmarks/pixel_targets.py --table` (the timed defaults), which this script runs and prints. The same report on
`CAN_PARITY_RUNS` writes the CAN-path parity page.
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path("benchmarks/results")
RECIPE = RESULTS / "recipe"
ABLATION = RESULTS / "ablation"  # `meco_policy.ablate --archive`: the sweep's runs done so far

TIMED_DEFAULT_RUNS = (
    "s0-sort-meco", "s0-sort-fastwam", "s0-stack-meco", "s0-stack-fastwam", "s1-stack-meco", "s1-stack-fastwam",
    "s2-stack-meco", "s2-stack-fastwam", "t1-sort-meco", "t1-sort-fastwam",
    "t2-sort-meco", "t2-sort-fastwam", "t3-rand-meco", "t3-rand-fastwam", "s49-t4-rand-meco", "s49-t4-rand-fastwam",
    "s50-t5-rand-meco",
)
"""Runs of the training defaults timed from nothing (t3: the randomized defaults before s49); every table lists them."""

LENT_LOCALISER_RUNS = (
    "s2-sort-meco-loc-start", "s2-sort-meco-loc-hard", "s2-sort-fastwam-loc-start", "s1-sort-meco-loc-start",
    "s1-sort-fastwam-loc-start", "s2-meco-stack-loc-start", "s2-fastwam-stack-loc-start",
    "s0-stack-fastwam-loc-meco", "s0-stack-meco-loc-fastwam", "s1-stack-meco-loc-fastwam", "s1-stack-fastwam-loc-meco",
    "s2-stack-meco-loc-fastwam", "s2-stack-fastwam-loc-meco", "s51-loc-ctl", "s51-loc-maploss", "s51-loc-ema",
    "s51-loc-b32", "s51-f-loc-ctl", "s51-f-loc-maploss",
)
"""Runs that are another run's WAM with a retrained or lent localiser; the ladder and closed-loop lists show them."""

RECIPE_RUNS = (
    "p1-fastwam", "p2-fastwam-state", "p3-fastwam-pixtok", "p4-meco-pixtok", "p5-fastwam-pixtok-state",
    "p6-fastwam-loc", "p7-meco-loc", "p8-fastwam-loc-ema", "p9-fastwam-loc-h16", "p10-fastwam-loc-h16-as4",
    "p11-fastwam-loc-h16-ashift1", "p12-fastwam-loc-h16-lr3e-3", "p13-fastwam-loc-h16-patch6",
    "p14-meco-loc-h16-patch6", "p15-fastwam-patch6-9k", "p16-fastwam-patch6-b16", "p17-meco-patch6-b16",
    "p18-fastwam-b16-noise6mm", "p19-fastwam-pixtok-b16", "p20-fastwam-pixtok-45min", "s16-sort-fastwam-b16",
    "e1-meco-default", "r1-meco-randomized", "e2-meco-ema", "e3-meco-place4mm", "f1-fastwam-s0", "m1-meco-s1",
    "f2-fastwam-s1", "a1-meco-aw48", "a2-meco-aw48-s1", "a3-fastwam-aw48", "b1-meco-aw192", "b2-fastwam-aw192",
    "c1-sort-meco", "c2-sort-fastwam", "n1-meco-align", "n2-fastwam-align", "n3-meco-alone", "f3-fastwam-alone",
    "r2-meco-rand-camframe", "s1-meco-stack", "s1-fastwam-stack", "r4-meco-rand-default",
    "d1-sort-meco-default", "d2-sort-fastwam-default", "r7-rand-fastwam-default", "r8-rand-2000ep",
    "r11-rand-fastwam-default", "s2-meco-stack", "s2-fastwam-stack", "s1-sort-meco", "s1-sort-fastwam",
    "s2-sort-meco", "s2-sort-fastwam",
) + TIMED_DEFAULT_RUNS + ("s50-t5m-noise8mm",)
"""The recipe table: every archived run, in the order the levers were tried."""

LADDER_RUNS = (
    "p16-fastwam-patch6-b16", "p17-meco-patch6-b16", "p19-fastwam-pixtok-b16", "p20-fastwam-pixtok-45min",
    "s16-sort-fastwam-b16", "e1-meco-default", "r1-meco-randomized", "f1-fastwam-s0", "m1-meco-s1",
    "f2-fastwam-s1", "a1-meco-aw48", "a2-meco-aw48-s1", "a3-fastwam-aw48", "c1-sort-meco", "c2-sort-fastwam",
    "n1-meco-align", "n2-fastwam-align", "n3-meco-alone", "f3-fastwam-alone", "r2-meco-rand-camframe",
    "s1-meco-stack", "s1-fastwam-stack", "r4-meco-rand-default", "d1-sort-meco-default", "d2-sort-fastwam-default",
    "r6-r4-loc-3k", "r7-rand-fastwam-default", "r8-rand-2000ep", "r9-r8-loc-cubekp", "r10-r8-loc-peak2",
    "r11-rand-fastwam-default", "r12-r11-loc-relit", "r13-r11-loc-context",
    "s2-meco-stack", "s2-fastwam-stack", "s1-sort-meco", "s1-sort-fastwam", "s2-sort-meco", "s2-sort-fastwam",
    "s2-sort-meco-loc-s1", "s2-sort-fastwam-loc-s1", "s1-sort-meco-loc-s2",
) + LENT_LOCALISER_RUNS + TIMED_DEFAULT_RUNS
"""The ladder: runs evaluated from pixels and on exact cube poses."""

CLOSED_LOOP_RUNS = (
    "a1-meco-aw48", "a2-meco-aw48-s1", "a3-fastwam-aw48", "n1-meco-align", "n2-fastwam-align", "n3-meco-alone",
    "f3-fastwam-alone", "r2-meco-rand-camframe", "c1-sort-meco", "c2-sort-fastwam", "s1-meco-stack",
    "s1-fastwam-stack", "r4-meco-rand-default", "d1-sort-meco-default", "d2-sort-fastwam-default", "r6-r4-loc-3k",
    "r7-rand-fastwam-default", "r8-rand-2000ep", "r11-rand-fastwam-default", "s2-meco-stack", "s2-fastwam-stack",
    "s1-sort-meco", "s1-sort-fastwam", "s2-sort-meco", "s2-sort-fastwam", "s2-sort-meco-loc-s1",
    "s2-sort-fastwam-loc-s1", "s1-sort-meco-loc-s2",
) + LENT_LOCALISER_RUNS + TIMED_DEFAULT_RUNS
"""The closed-loop block: the paper's metrics per task, and the CAN path."""

CAN_PARITY_RUNS = ("r4-meco-rand-default", "d1-sort-meco-default", "r8-rand-2000ep")
"""The CAN-path parity page: runs with `drivers.run_arm --can sim` results beside their Gym evaluation."""

LEARNABILITY = ("learnability", "learnability-dart", "learnability-v2")


def _runs(names: tuple[str, ...]) -> list[str]:
    """The archived folders of `names` that exist (a run listed before it is archived is left out)."""
    return [str(RECIPE / n) for n in names if (ROOT / RECIPE / n).is_dir()]


def not_archived() -> list[str]:
    """The listed runs with no archived folder yet."""
    names = dict.fromkeys(RECIPE_RUNS + LADDER_RUNS + CLOSED_LOOP_RUNS + CAN_PARITY_RUNS)
    return [n for n in names if not (ROOT / RECIPE / n).is_dir()]


def commands(readme: str, parity: str = "docs/can_path_parity.md") -> list[list[str]]:
    """The commands that write the README's tables and the CAN-path parity page, in order."""
    py = [sys.executable]
    learn = [str(p.relative_to(ROOT)) for d in LEARNABILITY for p in sorted((ROOT / RESULTS / d).glob("*.json"))]
    replays = [str(RESULTS / "can_replay/stack.json"), str(RESULTS / "can_replay/sort.json")]
    ablation = ["--ablation", str(ABLATION)] if any((ROOT / ABLATION).glob("*.json")) else []
    return [
        py + ["-m", "meco_policy.report", "--runs", *_runs(CLOSED_LOOP_RUNS),
              "--can-replay", *replays, *ablation,
              "--depth-probe", str(RESULTS / "depth_probe_stack.json"),
              "--learnability", *learn, "--ladder", *_runs(LADDER_RUNS), "--recipe", *_runs(RECIPE_RUNS),
              "--readme", readme],
        py + ["benchmarks/pixel_targets.py", "--table", str(RESULTS / "targets/targets.json"), "--readme", readme],
        py + ["-m", "meco_policy.report", "--runs", *_runs(CAN_PARITY_RUNS), "--can-replay", *replays,
              "--out", parity],
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--readme", default="README.md", help="markdown file whose marked blocks are replaced")
    parser.add_argument("--parity", default="docs/can_path_parity.md", help="CAN-path parity page, rewritten whole")
    parser.add_argument("--dry-run", action="store_true", help="print the commands, run none")
    args = parser.parse_args(argv)
    if not_archived():
        print(f"readme_tables: not archived yet, left out: {', '.join(not_archived())}", file=sys.stderr)
    for cmd in commands(args.readme, args.parity):
        print("$", shlex.join([Path(cmd[0]).name, *cmd[1:]]), flush=True)
        if not args.dry_run:
            done = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.DEVNULL)
            if done.returncode != 0:
                print(f"readme_tables: the command above failed ({done.returncode})", file=sys.stderr)
                return done.returncode
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
