"""Two evaluations of the same layouts, compared layout by layout: exact McNemar test on the discordant seeds.

Each input is a `meco_policy.evaluate` results.json (or the folder holding one). Episodes are matched by their
seed; only the seeds both files ran are compared. The test counts the layouts only A solves (b) and only B
solves (c) and asks how likely a split this uneven is when either is equally likely: a two-sided binomial test
of b against b + c at one half (`scipy.stats.binomtest`), the exact form of McNemar's test.

Usage: python benchmarks/paired_eval.py A B [A B ...]      (pairs; several pairs print one line each)
       python benchmarks/paired_eval.py --pool A1 B1 A2 B2 (the pairs' layouts pooled into one test)
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from scipy.stats import binomtest


def _p_text(p: float) -> str:
    return f"{p:.2f}" if p >= 0.01 else f"{p:.1e}"


@dataclass(frozen=True)
class Paired:
    """Layouts both runs evaluated, and how their successes split."""

    layouts: int
    success_a: int
    success_b: int
    only_a: int
    only_b: int
    p_value: float

    def line(self, name_a: str, name_b: str) -> str:
        return (f"{name_a} {100.0 * self.success_a / self.layouts:.0f} % vs {name_b} "
                f"{100.0 * self.success_b / self.layouts:.0f} % over {self.layouts} layouts: "
                f"only A {self.only_a}, only B {self.only_b}, p = {_p_text(self.p_value)}")


def load_successes(path: str | Path) -> dict[int, bool]:
    """Seed -> success from an evaluation's results.json (or its folder)."""
    path = Path(path)
    if path.is_dir():
        path = path / "results.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no results.json (expected a meco_policy.evaluate output)")
    try:
        episodes = json.loads(path.read_text())["episodes"]
        out = {int(e["seed"]): bool(e["success"]) for e in episodes}
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: not an evaluation results file ({exc})") from exc
    if len(out) != len(episodes):
        raise ValueError(f"{path}: a seed appears twice")
    return out


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value for the discordant counts; 1.0 when no layout is discordant."""
    if only_a < 0 or only_b < 0:
        raise ValueError(f"discordant counts must be >= 0, got {only_a} and {only_b}")
    if only_a + only_b == 0:
        return 1.0
    return float(binomtest(only_a, only_a + only_b, 0.5).pvalue)


def paired(pairs: Sequence[tuple[dict[int, bool], dict[int, bool]]]) -> Paired:
    """The layouts of every (A, B) pair pooled: counts over the seeds both sides of each pair share."""
    layouts = success_a = success_b = only_a = only_b = 0
    for a, b in pairs:
        shared = sorted(set(a) & set(b))
        if not shared:
            raise ValueError("a pair shares no evaluation seed")
        layouts += len(shared)
        success_a += sum(a[s] for s in shared)
        success_b += sum(b[s] for s in shared)
        only_a += sum(a[s] and not b[s] for s in shared)
        only_b += sum(b[s] and not a[s] for s in shared)
    return Paired(layouts, success_a, success_b, only_a, only_b, mcnemar_exact(only_a, only_b))


def main(argv: Sequence[str] | None = None) -> list[Paired]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", nargs="+", help="results.json files or their folders, as A B pairs")
    parser.add_argument("--pool", action="store_true", help="one test over all pairs' layouts")
    args = parser.parse_args(argv)
    if len(args.results) % 2:
        parser.error(f"expected A B pairs, got {len(args.results)} paths")
    names = list(args.results)
    loaded = [load_successes(p) for p in names]
    pairs = list(zip(loaded[0::2], loaded[1::2]))
    labels = list(zip(names[0::2], names[1::2]))
    if args.pool:
        result = [paired(pairs)]
        print(result[0].line(" + ".join(a for a, _ in labels), " + ".join(b for _, b in labels)))
        return result
    result = [paired([p]) for p in pairs]
    for r, (a, b) in zip(result, labels):
        print(r.line(a, b))
    return result


if __name__ == "__main__":
    try:
        main()
    except (FileNotFoundError, ValueError) as exc:
        sys.exit(f"paired_eval: {exc}")
