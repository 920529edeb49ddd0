"""Closed-loop evaluation with the paper's real-world metrics, in (vector) gymnasium envs.

    python -m meco_policy.evaluate --ckpt RUN --env MecoStackCubes-v0 --episodes 20 [--seed S] [--workers K]

Metrics, per episode and aggregated (keys of results.json):
    success_rate     SR, % of episodes with `info["is_success"]` at the end.
    progress_rate    PR, mean final `info["progress"]` (fraction of sub-goals reached), in %.
    corrections      CR, mean final `info["corrections"]` (re-grasps/drops beyond the minimum), count.
    completion_time  CT, mean seconds to success over the successful episodes (None if none).

Episode i runs with env seed `seed + i`, so two checkpoints evaluated with the same arguments face
the same initial scenes.
"""
from __future__ import annotations

import argparse
from typing import Sequence

from meco_policy.cli import add_dataclass_args, parse_config, run_cli
from meco_policy.pipeline.configuration_policy import EvalConfig
from meco_policy.pipeline.evaluation import evaluate


def main(argv: Sequence[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m meco_policy.evaluate", description=__doc__.split("\n")[0])
    add_dataclass_args(parser, EvalConfig)
    cfg = parse_config(parser, EvalConfig, argv)  # a bad value: one `prog: error:` line, exit 2
    if not cfg.ckpt:
        parser.error("--ckpt RUN is required")
    return evaluate(cfg)


if __name__ == "__main__":
    run_cli("python -m meco_policy.evaluate", main)
