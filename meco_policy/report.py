"""Results tables and plots, generated from results.json files and never typed by hand.

    python -m meco_policy.report --runs runs/A runs/B [--readme README.md] [--out report.md]

For every run folder it reads `RUN/eval/<env>/results.json` (written by `meco_policy.evaluate`)
and `RUN/train_config.json` + `RUN/metrics.jsonl` (training budget). It prints one table per env
in the paper's real-world layout, plus a compact summary, and with `--readme` replaces the block
between `<!-- meco-results:start -->` and `<!-- meco-results:end -->` (appended if absent).
`--ablation FILE` and `--depth-probe FILE` add the tables written by `ablate` and `depth_probe`.
`RUN/can_sim/*.json` files (from `drivers.run_arm --can sim --policy RUN --results-json ...`) add a
table of the CAN-path success rate next to the Gym success rate on the same task. `--can-replay FILE...` adds
the tables of `benchmarks/can_replay_parity.py` (demonstrations replayed open loop in the env and on the CAN
path).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Sequence

from meco_policy.cli import run_cli
from meco_policy.pipeline.report_tables import build_report, ladder_table, learnability_table, recipe_table

START_MARK = "<!-- meco-results:start -->"
END_MARK = "<!-- meco-results:end -->"
LEARNABILITY_MARKS = ("<!-- meco-learnability:start -->", "<!-- meco-learnability:end -->")
RECIPE_MARKS = ("<!-- meco-recipe:start -->", "<!-- meco-recipe:end -->")
LADDER_MARKS = ("<!-- meco-ladder:start -->", "<!-- meco-ladder:end -->")


def replace_block(text: str, block: str, marks: tuple[str, str] = (START_MARK, END_MARK)) -> str:
    """Replace the block between `marks` in `text` (append it when the markers are absent)."""
    start, end = marks
    body = f"{start}\n{block.rstrip()}\n{end}"
    if start in text and end in text:
        head, rest = text.split(start, 1)
        _, tail = rest.split(end, 1)
        return head + body + tail
    return text.rstrip() + "\n\n" + body + "\n"


def main(argv: Sequence[str] | None = None) -> str:
    parser = argparse.ArgumentParser(prog="python -m meco_policy.report", description=__doc__.split("\n")[0])
    parser.add_argument("--runs", nargs="*", default=(), help="run folders with eval/<env>/results.json")
    parser.add_argument("--learnability", nargs="*", default=(),
                        help="JSON files of benchmarks/learnability.py (their table goes in its own README block)")
    parser.add_argument("--ablation", default=None, help="ablation.json from meco_policy.ablate, or its --archive folder")
    parser.add_argument("--depth-probe", default=None, help="results.json from meco_policy.depth_probe")
    parser.add_argument("--can-replay", nargs="*", default=(), help="JSON files from benchmarks/can_replay_parity.py")
    parser.add_argument("--recipe", nargs="*", default=(),
                        help="run folders for the recipe table, first = the reference row (own README block)")
    parser.add_argument("--ladder", nargs="*", default=(),
                        help="WAM run folders for the ladder table, whose expert and privileged rows come from "
                             "--learnability (own README block)")
    parser.add_argument("--readme", default=None, help="markdown file whose marked block is replaced")
    parser.add_argument("--out", default=None, help="also write the report to this markdown file")
    args = parser.parse_args(argv)
    if not args.runs and not args.learnability and not args.recipe:
        parser.error("give --runs, --learnability and/or --recipe")
    if args.ladder and not args.learnability:
        parser.error("--ladder: give --learnability too (the expert and privileged rows come from it)")
    report, ladder = "", None
    if args.runs:
        report = build_report([Path(r) for r in args.runs], args.ablation, args.depth_probe, args.can_replay)
        print(report)
        if args.out:
            Path(args.out).write_text(report + "\n")
    if args.learnability:
        docs = [json.loads(Path(p).read_text()) for p in args.learnability]
        learnability = learnability_table(docs)
        print(learnability)
        ladder = ladder_table(docs, [Path(r) for r in args.ladder]) if args.ladder else None
        if ladder:
            print(ladder)
    if args.recipe:
        recipe = recipe_table([Path(r) for r in args.recipe])
        print(recipe)
    if args.readme:
        path = Path(args.readme)
        text = path.read_text() if path.is_file() else ""
        if args.runs:
            text = replace_block(text, report)
        if args.learnability:
            text = replace_block(text, learnability, LEARNABILITY_MARKS)
        if ladder:
            text = replace_block(text, ladder, LADDER_MARKS)
        if args.recipe:
            text = replace_block(text, recipe, RECIPE_MARKS)
        path.write_text(text)
    return report


if __name__ == "__main__":
    run_cli("python -m meco_policy.report", main)
