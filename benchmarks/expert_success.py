"""Scripted-expert success over many seeds, per registered env id.

Usage: python benchmarks/expert_success.py [--seeds 100] [--ids ID ...] [--noise 0.0] [--workers 2]

Runs without rendering (obs_type="state"); the expert reads privileged state
anyway, so images do not change its behaviour. Prints SR / PR / CR / CT and
episode length per id, and the issue's pass thresholds (98 % clean, 95 % randomized).
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import time

import numpy as np

import meco_envs
from meco_envs.rollout import rollout_expert

THRESHOLD = {False: 0.98, True: 0.95}


def _one(args: tuple[str, int, float]) -> dict:
    env_id, seed, noise = args
    import gymnasium as gym

    env = gym.make(env_id, obs_type="state")
    expert = meco_envs.make_expert(env, noise=noise)
    result = rollout_expert(env, expert, seed=seed)
    env.close()
    return {"success": result.success, "steps": result.steps, "progress": result.final_info["progress"],
            "corrections": result.final_info["corrections"],
            "completion_time": result.final_info["completion_time"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--ids", nargs="*", default=list(meco_envs.ENV_IDS))
    parser.add_argument("--noise", type=float, default=0.0)
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args()
    print(f"{'env id':32s} {'SR':>6s} {'PR':>5s} {'CR':>5s} {'CT s':>6s} {'steps':>6s} {'max':>4s} {'wall s':>7s}  pass")
    all_pass = True
    for env_id in args.ids:
        t0 = time.perf_counter()
        jobs = [(env_id, seed, args.noise) for seed in range(args.seeds)]
        if args.workers > 1:
            with mp.get_context("spawn").Pool(args.workers) as pool:
                rows = pool.map(_one, jobs)
        else:
            rows = [_one(j) for j in jobs]
        wall = time.perf_counter() - t0
        sr = np.mean([r["success"] for r in rows])
        ct = [r["completion_time"] for r in rows if r["completion_time"] is not None]
        need = THRESHOLD[meco_envs.ENV_IDS[env_id]["randomized"]]
        ok = sr >= need
        all_pass &= ok
        failed = [j[1] for j, r in zip(jobs, rows) if not r["success"]]
        print(f"{env_id:32s} {sr:6.1%} {np.mean([r['progress'] for r in rows]):5.2f} "
              f"{np.mean([r['corrections'] for r in rows]):5.2f} {np.mean(ct) if ct else float('nan'):6.2f} "
              f"{np.mean([r['steps'] for r in rows]):6.1f} {max(r['steps'] for r in rows):4d} {wall:7.1f}  "
              f"{'PASS' if ok else 'FAIL'} (>= {need:.0%}){'  failed seeds: ' + str(failed) if failed else ''}")
    print("all pass" if all_pass else "SOME FAIL")


if __name__ == "__main__":
    main()
