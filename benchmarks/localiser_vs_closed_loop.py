"""Which held-out localiser measure predicts the closed loop: each run's localiser errors beside its success.

For each run: the localiser's held-out readings (a `benchmarks/localiser_errors.py` JSON, each-frame reading,
the policy's default) beside the run's SR from pixels, its SR on the exact cube poses, and the gap between the
two, which is what reading the cubes from pixels costs the policy. Then, per measure: the Spearman rank
correlation with the gap over all runs, and in how many same-seed meco/fastwam pairs the localiser that measures
better belongs to the run with the higher SR from pixels.

Usage: python benchmarks/localiser_vs_closed_loop.py RUN=ERRORS.json [RUN=ERRORS.json ...]
       (RUN: a run folder with train_config.json and, under eval/, its training env's evaluations from pixels and
       on the exact cube poses, told apart by the `object_source` each results.json ran with)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Callable, Sequence

from scipy.stats import spearmanr

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from meco_policy.pipeline.report_tables import eval_recipe, run_summary  # noqa: E402

READING = "each frame"
"""The reading the policy gets by default (no cube memory)."""


def _class_row(errors: dict, name: str) -> dict:
    return next(r for r in errors[READING] if r["class"] == name)


MEASURES: dict[str, Callable[[dict], float]] = {
    "mean mm": lambda e: _class_row(e, "all")["mean"],
    "p90 mm": lambda e: _class_row(e, "all")["p90"],
    "carried p90 mm": lambda e: _class_row(e, "carried")["p90"],
    "confused episodes %": lambda e: 100.0 * e[f"{READING} confused"]["episodes"],
}
"""Held-out localiser measures; lower is better for each."""


def success_by_source(run: Path, env: str) -> dict[str, float]:
    """SR of the run's evaluations on `env` without the cube memory, keyed by their `object_source`."""
    rates = {}
    for path in sorted(run.glob("eval/*/results.json")):
        res = json.loads(path.read_text())
        recipe = eval_recipe(res)
        if res["env"] == env and not recipe.get("cube_memory"):
            rates[recipe["object_source"]] = float(res["success_rate"]["mean"])
    return rates


def load_row(run: Path, errors_file: Path) -> dict:
    """One run's localiser measures and closed-loop success rates."""
    summary = run_summary(run)
    errors = json.loads(errors_file.read_text())
    rates = success_by_source(run, summary["env"])
    for source, what in (("pixels", "from pixels"), ("privileged", "on the exact cube poses")):
        if source not in rates:
            raise FileNotFoundError(f"{run}: no evaluation {what} on {summary['env']} under eval/ "
                                    f"(run meco_policy.evaluate --object-source {source})")
    pixels, exact = rates["pixels"], rates["privileged"]
    row = {"run": run.name, "variant": summary["variant"], "seed": int(summary["seed"]),
           "sr_pixels": pixels, "sr_exact": exact, "gap": exact - pixels}
    row.update({name: fn(errors) for name, fn in MEASURES.items()})
    return row


def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman's rank correlation (ties share their mean rank); nan when either side is constant."""
    if len(x) != len(y) or len(x) < 2:
        raise ValueError(f"spearman needs two equal-length series of at least 2, got {len(x)} and {len(y)}")
    if len(set(x)) < 2 or len(set(y)) < 2:
        return float("nan")  # scipy returns nan here too, with a warning
    return float(spearmanr(x, y).statistic)


def pair_agreement(rows: list[dict], measure: str) -> tuple[int, int]:
    """Same-seed meco/fastwam pairs with a strict SR order: (pairs where the better-measuring localiser is the
    higher-SR run's, such pairs)."""
    by_seed: dict[int, dict[str, dict]] = {}
    for r in rows:
        by_seed.setdefault(r["seed"], {})[r["variant"]] = r
    agree = total = 0
    for pair in by_seed.values():
        if set(pair) != {"meco", "fastwam"}:
            continue
        a, b = pair["meco"], pair["fastwam"]
        if a["sr_pixels"] == b["sr_pixels"] or a[measure] == b[measure]:
            continue
        total += 1
        agree += (a[measure] < b[measure]) == (a["sr_pixels"] > b["sr_pixels"])
    return agree, total


def report(rows: list[dict]) -> str:
    """The per-run table and the per-measure summary, as markdown."""
    head = ["run", "variant", "seed", *MEASURES, "SR pixels %", "SR exact %", "gap"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in sorted(rows, key=lambda r: (r["seed"], r["variant"])):
        cells = [r["run"], r["variant"], str(r["seed"]), *(f"{r[m]:.2f}" for m in MEASURES),
                 f"{r['sr_pixels']:.0f}", f"{r['sr_exact']:.0f}", f"{r['gap']:+.0f}"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "| measure | Spearman with the gap | same-seed pairs it orders like SR |", "|---|---|---|"]
    gaps = [r["gap"] for r in rows]
    for m in MEASURES:
        agree, total = pair_agreement(rows, m)
        lines.append(f"| {m} | {spearman([r[m] for r in rows], gaps):+.2f} | {agree} of {total} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("pairs", nargs="+", metavar="RUN=ERRORS.json")
    args = parser.parse_args(argv)
    rows = []
    for item in args.pairs:
        run, sep, errors = item.partition("=")
        if not sep or not run or not errors:
            parser.error(f"expected RUN=ERRORS.json, got {item!r}")
        rows.append(load_row(Path(run), Path(errors)))
    text = report(rows)
    print(text)
    return text


if __name__ == "__main__":
    main()
