"""The paper's ablation: train every variant on the same data and budget over seeds, then measure.

    python -m meco_policy.ablate --variants fastwam,+4d,+read,+geo,+tem,full-uniform,meco --seeds 0,1,2 \
        --out runs/ablation --archive benchmarks/results/ablation

Per (variant, seed) run, on the same dataset and training budget:
    video PSNR / SSIM  of the predicted future keyframes f1, f2, fh, decoded by the frozen tokenizer,
                       against the recorded frames of held-out windows;
    action MSE (x10)   of the predicted 32-step chunk against the demonstrated one, in normalised
                       units, on held-out windows (the paper's "MSE (x10)" column);
    SR clean / random  closed-loop success on the clean env and its randomized twin.
The table reports mean ± 95% confidence half-width (Student t over seeds). Everything is written to
`<out>/ablation.json` (per-run values too) and `<out>/ablation.md`. Runs go seed by seed (every variant at
seed 0 first); rerun the command after a stop and it does only what is missing, from `--archive` too when the
run folders are gone. Every run at a seed reads one localiser, trained once per seed, and `--jobs` (default 2)
runs go side by side on one thread each, their output in `<out>/logs/`; `--jobs 1` runs one at a time on all cores.
"""
from __future__ import annotations

import argparse
from typing import Sequence

from meco_policy.cli import add_dataclass_args, parse_config, run_cli
from meco_policy.pipeline.ablation import ablate
from meco_policy.pipeline.configuration_policy import AblateConfig


def main(argv: Sequence[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m meco_policy.ablate", description=__doc__.split("\n")[0])
    add_dataclass_args(parser, AblateConfig)
    return ablate(parse_config(parser, AblateConfig, argv), quiet=False)


if __name__ == "__main__":
    run_cli("python -m meco_policy.ablate", main)
