"""Chunk-inference latency of the deployed MECo-WAM against Fast-WAM, with and without the f0/a0 K/V cache.

    .venv/bin/python benchmarks/bench_inference.py [--preset tiny] [--threads 2] [--repeats 40] [--train-step]
        [--localiser] [--overrides JSON]

One chunk = prefill (cached variant) + N Euler steps (default 10) on H action tokens (32 by default), batch 1. Three modes
per variant: ``traced`` (the policy's default: the cached graph traced into one TorchScript graph,
`meco_policy.model.traced_sampler`), ``cached`` (the same graph in eager PyTorch) and ``uncached`` (f0 and a0
recomputed at every Euler step). The six configurations are timed interleaved (round-robin), so background
load hits them alike; the script prints the median and the minimum per configuration and the ratios measured
in this run. ``--train-step`` also times one
optimisation step (forward, backward, AdamW) at batch 32 for both variants. ``--localiser`` builds both variants
with the cube localiser (22-wide a0) and also times the localiser on one frame, which the policy runs once per
observation before the chunk.

Run it on an idle machine with the default OpenMP wait policy: that is the deployment setting. On an idle
2-core machine, ``OMP_WAIT_POLICY=PASSIVE`` makes the 2-thread timings about 4x slower (77 ms against 19 ms),
because every small op waits for sleeping threads to wake. Use PASSIVE only on a machine shared with other jobs,
where spinning threads fight the other jobs instead. The load average is printed before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import torch

from meco_policy.model.configuration_meco import MecoConfig
from meco_policy.model.localiser import CubeLocaliser
from meco_policy.model.modeling_meco import MecoWAM, TrainBatch
from meco_policy.model.traced_sampler import TracedActionSampler
from meco_policy.pipeline.configuration_policy import CPU_RECIPE

MODES = ("traced", "cached", "uncached")


OVERRIDES: dict = {}
"""Model overrides of every configuration timed (``--localiser`` sets localiser.enabled)."""


def _deployed(preset: str, variant: str, seed: int):
    torch.manual_seed(seed)
    return MecoWAM(MecoConfig.create(preset, variant, **OVERRIDES)).deploy().eval()


def time_localiser(preset: str, repeats: int) -> tuple[float, int]:
    """Median ms of the localiser on one uint8 frame, and its parameter count."""
    config = MecoConfig.create(preset, "fastwam", **OVERRIDES)
    net = CubeLocaliser(config.localiser)
    frame = torch.randint(0, 255, (1, *config.tokenizer.image_hw, 3), dtype=torch.uint8).numpy()
    for _ in range(3):
        net.locate(frame)
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        net.locate(frame)
        samples.append((time.perf_counter() - start) * 1e3)
    return statistics.median(samples), sum(p.numel() for p in net.parameters())


def _chunk_inputs(config: MecoConfig, seed: int):
    g = torch.Generator().manual_seed(seed)
    frame = torch.randn(1, config.tokens_per_frame, config.latent_token_dim, generator=g)
    state = torch.randn(1, config.anchor_dim, generator=g)
    ids = torch.randint(2, config.language.vocab_size, (1, config.language.max_tokens), generator=g)
    return frame, state, ids


def time_inference(preset: str, repeats: int, num_steps: int) -> tuple[dict, dict]:
    """Round-robin wall and process-CPU timings (ms) of one chunk for {meco, fastwam} x MODES.

    With one thread the CPU time is close to the latency on an otherwise idle core (it excludes time the
    process spends descheduled by other jobs); with more threads it sums the threads.
    """
    models = {v: _deployed(preset, v, seed=0) for v in ("meco", "fastwam")}
    samplers = {v: TracedActionSampler(m) for v, m in models.items()}
    inputs = _chunk_inputs(models["meco"].config, seed=1)
    chunk = {
        "traced": lambda v: samplers[v](*inputs, num_steps=num_steps),
        "cached": lambda v: models[v].predict_actions(*inputs, num_steps=num_steps, use_cache=True),
        "uncached": lambda v: models[v].predict_actions(*inputs, num_steps=num_steps, use_cache=False),
    }
    runs = [(v, mode) for v in models for mode in MODES]
    times: dict[tuple[str, str], list[float]] = {r: [] for r in runs}
    cpu: dict[tuple[str, str], list[float]] = {r: [] for r in runs}
    with torch.no_grad():
        for _ in range(3):  # warm-up (the first traced call builds the graph)
            for v, mode in runs:
                chunk[mode](v)
        for _ in range(repeats):
            for v, mode in runs:
                start, start_cpu = time.perf_counter(), time.process_time()
                chunk[mode](v)
                times[(v, mode)].append((time.perf_counter() - start) * 1e3)
                cpu[(v, mode)].append((time.process_time() - start_cpu) * 1e3)
    return times, cpu


def time_train_step(preset: str, variant: str, batch_size: int, repeats: int) -> float:
    """Median seconds of one forward + backward + AdamW step."""
    torch.manual_seed(0)
    config = MecoConfig.create(preset, variant, **OVERRIDES)
    model = MecoWAM(config)
    f, n = 1 + len(config.slots.keyframes), config.tokens_per_frame
    batch = TrainBatch(torch.randn(batch_size, f, n, config.latent_token_dim),
                       torch.randn(batch_size, f, n, config.teacher.geometry_dim),
                       torch.ones(batch_size, f, n, dtype=torch.bool), torch.randn(batch_size, config.anchor_dim),
                       torch.randn(batch_size, config.slots.horizon, 7),
                       torch.randint(2, 100, (batch_size, config.language.max_tokens)))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, foreach=True)
    samples = []
    for step in range(repeats + 2):
        start = time.perf_counter()
        out = model(batch, step=step)
        opt.zero_grad(set_to_none=True)
        out.loss.backward()
        opt.step()
        if step >= 2:
            samples.append(time.perf_counter() - start)
    return statistics.median(samples)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=40)
    parser.add_argument("--steps", type=int, default=None, help="Euler steps (default: config, 10)")
    parser.add_argument("--train-step", action="store_true", help="also time a training step at batch 32")
    parser.add_argument("--localiser", action="store_true", help="both variants with the cube localiser")
    parser.add_argument("--overrides", default="{}",
                        help='JSON model overrides, e.g. \'{"slots.horizon": 16, "slots.keyframes": [4, 8, 16]}\', or CPU_RECIPE')
    args = parser.parse_args()
    try:  # CPU_RECIPE names the training command's default, its localiser in the fixed camera's frame
        extra = {**CPU_RECIPE, "localiser.frame": "world"} if args.overrides == "CPU_RECIPE" else json.loads(args.overrides)
    except json.JSONDecodeError as exc:
        parser.error(f"--overrides: expected a JSON object ({exc})")
    if not isinstance(extra, dict):
        parser.error("--overrides: expected a JSON object")
    OVERRIDES.update(extra)
    if args.localiser:
        OVERRIDES["localiser.enabled"] = True
    torch.set_num_threads(args.threads)
    steps = args.steps or MecoConfig.create(args.preset, "meco").flow.num_inference_steps
    horizon = MecoConfig.create(args.preset, "meco", **OVERRIDES).slots.horizon
    print(f"preset={args.preset} threads={args.threads} H={horizon} euler_steps={steps} batch=1 "
          f"repeats={args.repeats} overrides={OVERRIDES}")
    print(f"load average before: {', '.join(f'{x:.2f}' for x in os.getloadavg())} on {os.cpu_count()} cores")
    times, cpu = time_inference(args.preset, args.repeats, steps)
    med = {k: statistics.median(v) for k, v in times.items()}
    for (variant, mode), values in times.items():
        print(f"{variant:8s} {mode:8s} wall median {med[(variant, mode)]:7.2f} ms  min {min(values):7.2f} ms   "
              f"cpu median {statistics.median(cpu[(variant, mode)]):7.2f} ms")
    for mode in MODES:
        print(f"ratio meco/fastwam ({mode})".ljust(35) + f"{med[('meco', mode)] / med[('fastwam', mode)]:.3f}")
    for variant in ("meco", "fastwam"):
        print(f"speed-up from K/V cache ({variant})".ljust(35)
              + f"{med[(variant, 'uncached')] / med[(variant, 'cached')]:.2f}x (eager)")
        print(f"speed-up from tracing ({variant})".ljust(35)
              + f"{med[(variant, 'cached')] / med[(variant, 'traced')]:.2f}x (both cached)")
    counts = {v: sum(p.numel() for p in _deployed(args.preset, v, 0).parameters()) for v in ("meco", "fastwam")}
    print(f"deployed parameters: meco {counts['meco']:,}  fastwam {counts['fastwam']:,}")
    if args.localiser:
        ms, params = time_localiser(args.preset, args.repeats)
        print(f"localiser (both variants): {ms:.2f} ms per frame, {params:,} parameters")
    print(f"load average after: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    if args.train_step:
        for variant in ("fastwam", "meco"):
            seconds = time_train_step(args.preset, variant, batch_size=32, repeats=5)
            print(f"train step {variant:8s} batch 32: {seconds:.3f} s")


if __name__ == "__main__":
    main()
