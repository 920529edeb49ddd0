"""Env steps per second on one core, with and without rendering.

Usage: python benchmarks/bench_env.py [--env MecoStackCubes-v0] [--steps 2000]

The process is pinned to one CPU core. Actions replay a recorded expert
episode (so the arm moves, grasps and stacks as in real use; resets are
included in the timing). Two rates are printed: wall clock, and CPU time of
the process (all threads, including the software rasterizer's), which is the
fairer figure on a shared machine. Targets: >= 500 steps/s with one 96x96
camera, >= 3000 without rendering.
"""
from __future__ import annotations

import argparse
import os
import time

import gymnasium as gym
import numpy as np

import meco_envs
from meco_envs.rollout import rollout_expert
from meco_envs.scene import N_SUBSTEPS, PHYSICS_DT_S

TARGETS = {"state": 3000.0, "pixels_agent_pos": 500.0}


def expert_actions(env_id: str, seed: int) -> list[np.ndarray]:
    """Actions of one expert episode, recorded without rendering."""
    env = gym.make(env_id, obs_type="state")
    actions: list[np.ndarray] = []
    rollout_expert(env, meco_envs.make_expert(env), seed=seed, on_step=lambda o, a, i, e: actions.append(a))
    env.close()
    return actions


def bench(env_id: str, obs_type: str, actions: list[np.ndarray], steps: int, seed: int) -> tuple[float, float]:
    """Steps/s (wall, CPU) over `steps` steps replaying `actions`."""
    env = gym.make(env_id, obs_type=obs_type, image_size=96)
    env.reset(seed=seed)
    env.step(actions[0])  # first render creates the GL context: not part of the rate
    env.reset(seed=seed)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    k = 0
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(actions[k])
        k += 1
        if terminated or truncated or k == len(actions):
            env.reset(seed=seed)
            k = 0
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    env.close()
    return steps / wall, steps / cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="MecoStackCubes-v0")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-pin", action="store_true", help="do not pin the process to one core")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity") and not args.no_pin:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    actions = expert_actions(args.env, args.seed)
    print(f"{args.env}: physics dt {PHYSICS_DT_S} s x {N_SUBSTEPS} substeps per 10 Hz step, "
          f"expert episode of {len(actions)} steps replayed, one core")
    ok = True
    for obs_type, label in (("state", "no rendering"), ("pixels_agent_pos", "one 96x96 front camera"),
                            ("pixels_depth_agent_pos", "96x96 rgb + depth + camera params")):
        wall, cpu = bench(args.env, obs_type, actions, args.steps, args.seed)
        target = TARGETS.get(obs_type)
        verdict = "" if target is None else (" PASS" if cpu >= target else " FAIL") + f" (target >= {target:.0f})"
        ok &= target is None or cpu >= target
        print(f"  {label:36s} {wall:7.0f} steps/s wall  {cpu:7.0f} steps/s CPU{verdict}")
    print("all targets met" if ok else "SOME TARGETS MISSED")


if __name__ == "__main__":
    main()
