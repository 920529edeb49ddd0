"""Replay recorded expert actions in the Gym env and through the CAN path; compare success.

    .venv/bin/python benchmarks/can_replay_parity.py [--env MecoStackCubes-v0] [--episodes 10] [--dataset DIR]

A trained policy's CAN-path success mixes two things: how good the policy is, and how faithfully the CAN path
(driver, safety layer, Damiao frames, virtual motors at 2 ms physics) reproduces the env (position servos at
12.5 ms physics). This script isolates the second. It takes demonstration episodes, whose seeds fix the cube
start poses in both the env and the virtual arm (from `--dataset`, or recorded from the scripted expert on seeds
`--seed`, `--seed` + 1, ... when no dataset is given), and replays each episode's actions open loop, at 10 Hz, then
holds the last action for `--hold-s`. In the env the replay is exact by construction; any success lost on the
CAN path is the path's own gap. It prints one row per episode and both success rates; `--out FILE.json` also
writes them for `python -m meco_policy.report --can-replay FILE.json`, which puts the summary in the README.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import meco_envs  # noqa: F401
from meco_envs.dataset import episode_info, list_episodes, read_episode
from meco_envs.expert import make_expert
from meco_envs.rollout import rollout_expert
from meco_policy.pipeline.report_tables import can_replay_table
from robot_loop.run_arm import TrajectorySource, execute, parse_args

TASK_OF_ENV = {"MecoStackCubes-v0": "stack", "MecoSortCubes-v0": "sort"}


def replay_in_env(env_id: str, seed: int, actions: np.ndarray) -> tuple[bool, float]:
    """Open-loop replay in the Gym env; (success at any step, final progress)."""
    env = gym.make(env_id, obs_type="state", max_episode_steps=len(actions) + 1)
    env.reset(seed=seed)
    success, info = False, {"progress": 0.0}
    for action in actions:
        _, _, terminated, truncated, info = env.step(action)
        success = success or bool(info["is_success"])
        if terminated or truncated:
            break
    env.close()
    return success, float(info["progress"])


def expert_episodes(env_id: str, seed: int, n: int) -> list[tuple[str, int, str, np.ndarray]]:
    """(name, seed, env id, actions) of `n` scripted-expert episodes on seeds seed, seed + 1, ..."""
    env = gym.make(env_id, obs_type="state")
    expert, episodes = make_expert(env), []
    for s in range(seed, seed + n):
        actions: list[np.ndarray] = []
        rollout_expert(env, expert, s, on_step=lambda _obs, action, _info, _executed: actions.append(np.asarray(action)))
        episodes.append((f"expert seed {s}", s, env_id, np.stack(actions)))
    env.close()
    return episodes


def dataset_episodes(folder: Path, n: int) -> list[tuple[str, int, str, np.ndarray]]:
    """(name, seed, env id, actions) of the first `n` episodes of a demonstration folder."""
    files = list_episodes(folder)[:n]
    if not files:
        raise SystemExit(f"no episode_*.h5 files in {folder}")
    episodes = []
    for path in files:
        attrs = episode_info(path).attrs
        episodes.append((path.name, int(attrs["seed"]), str(attrs["env_id"]), read_episode(path, ("action",))["action"]))
    if episodes[0][2] not in TASK_OF_ENV:
        raise SystemExit(f"{folder}: env {episodes[0][2]!r} has no CAN-path scene here; use one of {sorted(TASK_OF_ENV)}")
    return episodes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="MecoStackCubes-v0", choices=sorted(TASK_OF_ENV))
    parser.add_argument("--dataset", type=Path, default=None, help="demonstration folder; default: run the expert")
    parser.add_argument("--seed", type=int, default=1000, help="first expert seed (without --dataset)")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--hold-s", type=float, default=2.0, help="hold the last action this long after the replay")
    parser.add_argument("--out", type=Path, default=None, help="also write the results to this JSON file")
    args = parser.parse_args()
    episodes = (dataset_episodes(args.dataset, args.episodes) if args.dataset is not None
                else expert_episodes(args.env, args.seed, args.episodes))
    source = str(args.dataset) if args.dataset is not None else f"the scripted expert, seeds {args.seed}+"
    rows = []
    for name, seed, env_id, actions in episodes:
        actions = np.concatenate([actions, np.repeat(actions[-1:], int(round(args.hold_s * 10)), axis=0)])
        gym_success, gym_progress = replay_in_env(env_id, seed, actions)
        run, _ = parse_args(["--can", "sim", "--task", TASK_OF_ENV[env_id], "--seed", str(seed),
                             "--max-seconds", str(len(actions) / 10 + 5)])
        start = time.monotonic()
        result = execute(run, TrajectorySource(actions))
        rows.append((name, seed, gym_success, gym_progress, bool(result.get("success")),
                     result.get("progress"), result.get("end"), time.monotonic() - start))
    n = len(rows)
    episodes = [dict(zip(("episode", "seed", "gym_success", "gym_progress", "can_success", "can_progress", "can_end",
                          "wall_s"), row)) for row in rows]
    doc = {"source": source, "env_id": env_id, "hold_s": args.hold_s,
           "gym_success_rate": 100.0 * sum(r[2] for r in rows) / n, "can_success_rate": 100.0 * sum(r[4] for r in rows) / n,
           "episodes": episodes}
    print(f"open-loop replay of {n} demonstrations from {source}, 10 Hz, hold {args.hold_s} s")
    print("| episode | seed | Gym success | Gym progress | CAN-path success | CAN-path progress | CAN-path end |")
    print("|---|---|---|---|---|---|---|")
    for name, seed, gs, gp, cs, cp, end, _ in rows:
        print(f"| {name} | {seed} | {gs} | {gp:.2f} | {cs} | {cp:.2f} | {end} |")
    print(can_replay_table([doc]))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"load average: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
