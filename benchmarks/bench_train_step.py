"""Training-step cost of the tiny preset on CPU: ms per optimisation step and windows per second.

    python benchmarks/bench_train_step.py [--threads 1] [--batch-size 32] [--repeats 12] [--action-windows 48 192]

Each row builds a fresh model, runs `--repeats` full steps (forward, backward, AdamW) on a random batch and
reports the median of all but the first two. The rows are the recipe's levers that change the per-step cost:
the variant, the horizon (16 or 32 action tokens), extra action noise draws (`flow.action_samples`), the
patch size (tokens per frame) and action-only windows beside the joint batch (`TrainConfig.action_windows`,
`--action-windows N [N ...]` adds those rows). Ratios are against the first row of the same run; on a shared machine
only the ratios are meaningful.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from meco_policy.model.modeling_meco import TrainBatch, build_model  # noqa: E402
from meco_policy.pipeline.configuration_policy import CPU_RECIPE  # noqa: E402

H16 = {"slots.horizon": 16, "slots.keyframes": [4, 8, 16]}
ROWS: list[tuple[str, str, dict]] = [
    ("fastwam, horizon 32", "fastwam", {}),
    ("fastwam, horizon 16", "fastwam", H16),
    ("fastwam, horizon 16, action_samples 4", "fastwam", {**H16, "flow.action_samples": 4}),
    ("fastwam, horizon 16, patch 6 (4 tokens a frame)", "fastwam", {**H16, "slots.patch_size": 6}),
    ("meco, horizon 32", "meco", {}),
    ("meco, horizon 16, action_samples 4", "meco", {**H16, "flow.action_samples": 4}),
]


def random_batch(model: torch.nn.Module, batch_size: int) -> TrainBatch:
    """A batch of the model's shapes (values do not change the cost)."""
    c = model.config
    frames, n = 1 + len(c.slots.keyframes), c.tokens_per_frame
    geo = c.variant.geo_expert
    return TrainBatch(
        video_latents=torch.randn(batch_size, frames, n, c.latent_token_dim),
        geometry_tokens=torch.randn(batch_size, frames, n, c.teacher.geometry_dim) if geo else None,
        geometry_valid=torch.ones(batch_size, frames, n, dtype=torch.bool) if geo else None,
        state=torch.randn(batch_size, c.anchor_dim), actions=torch.randn(batch_size, c.slots.horizon, 7),
        instruction_ids=torch.randint(2, 100, (batch_size, 16)))


def step_seconds(variant: str, overrides: dict, batch_size: int, repeats: int, fused: bool = True,
                 action_windows: int = 0) -> float:
    """Median seconds of one full training step (`fused`: the fused AdamW kernel training uses, else foreach),
    with `action_windows` action-only windows beside the `batch_size` joint ones (read edge off)."""
    torch.manual_seed(0)
    model = build_model("tiny", variant, **overrides)
    batch = random_batch(model, batch_size + action_windows)
    optimizer = torch.optim.AdamW(model.parameters(), 1e-3, fused=fused, foreach=None if fused else True)
    times = []
    for step in range(repeats):
        t0 = time.perf_counter()
        out = model(batch, step=step, read_edge=False, action_only=action_windows) if action_windows \
            else model(batch, step=step)
        optimizer.zero_grad(set_to_none=True)
        out.loss.backward()
        optimizer.step()
        times.append(time.perf_counter() - t0)
    return statistics.median(times[2:])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=12)
    parser.add_argument("--optimizer", choices=("fused", "foreach"), default="fused",
                        help="AdamW implementation (training uses fused; foreach was the default before)")
    parser.add_argument("--action-windows", type=int, nargs="*", default=[],
                        help="also time the CPU recipe with each of these counts of action-only windows beside "
                             "the batch")
    args = parser.parse_args()
    if args.repeats < 3:
        parser.error("--repeats: need at least 3 (the first two are warm-up)")
    torch.set_num_threads(args.threads)
    print(f"tiny preset, batch {args.batch_size}, {args.threads} thread(s), {args.optimizer} AdamW, "
          f"median of {args.repeats - 2} steps")
    print("| setup | ms / step | windows / s | x first row |")
    print("|---|---|---|---|")
    first = None
    rows = [(label, variant, overrides, 0) for label, variant, overrides in ROWS]
    if args.action_windows:
        for variant in ("fastwam", "meco"):
            rows.append((f"{variant}, CPU recipe", variant, CPU_RECIPE, 0))
            rows += [(f"{variant}, CPU recipe, + {n} action-only windows", variant, CPU_RECIPE, n)
                     for n in args.action_windows]
    for label, variant, overrides, extra in rows:
        s = step_seconds(variant, overrides, args.batch_size, args.repeats, args.optimizer == "fused", extra)
        first = first or s
        print(f"| {label} | {1000 * s:.0f} | {args.batch_size / s:.0f} | {s / first:.2f} |", flush=True)


if __name__ == "__main__":
    main()
