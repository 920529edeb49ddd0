"""Copy a finished run's results into the committed results tree: what the report tables read, no weights.

    python benchmarks/archive_run.py runs/a1-meco-aw48 [runs/...] [--into benchmarks/results/recipe]

Copied: train_config.json, metrics.jsonl, loss_curve.png, dataset.json, provenance.json (a run made by
`swap_localiser.py`), every eval/*/results.json, every can_sim/*.json and the localiser's log from the newest
checkpoint. Files already in the destination are replaced; others stay.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

REQUIRED = ("train_config.json", "metrics.jsonl")
OPTIONAL = ("loss_curve.png", "dataset.json", "provenance.json")
GLOBS = ("eval/*/results.json", "can_sim/*.json")


def archive(run: Path, into: Path) -> list[Path]:
    """Copy `run`'s result files to `into/<run name>`; the files written."""
    missing = [name for name in REQUIRED if not (run / name).is_file()]
    if missing:
        raise FileNotFoundError(f"{run}: not a finished training run (missing {', '.join(missing)})")
    sources = [run / n for n in REQUIRED + OPTIONAL if (run / n).is_file()]
    sources += [p for pattern in GLOBS for p in sorted(run.glob(pattern))]
    copies = {src: src.relative_to(run) for src in sources}  # source -> path inside the archived run
    latest = run / "checkpoints" / "latest"
    if latest.is_file():  # the localiser's training log travels with each checkpoint
        log = run / "checkpoints" / latest.read_text().strip() / "localiser_log.json"
        if log.is_file():
            copies[log] = Path(log.name)
    dest = into / run.name
    written = []
    for src, rel in copies.items():
        target = dest / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, target)
        written.append(target)
    return written


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run folders made by python -m meco_policy.train")
    parser.add_argument("--into", default="benchmarks/results/recipe", help="results folder (default: %(default)s)")
    args = parser.parse_args(argv)
    for run in args.runs:
        try:
            written = archive(Path(run), Path(args.into))
        except FileNotFoundError as err:
            parser.exit(2, f"archive_run: {err}\n")
        print(f"{run} -> {Path(args.into) / Path(run).name}: {len(written)} files")


if __name__ == "__main__":
    main(sys.argv[1:])
