"""Torque the env's actuators use, against what the driver's motors can deliver.

    .venv/bin/python benchmarks/torque_headroom.py [--policy RUN] [--env MecoStackCubes-v0] [--seeds 3]

The env's position actuators saturate at the MJCF forcerange (`JOINT_TORQUE_LIMIT_NM`), and the
CAN driver encodes torque within the motors' MIT T range (Damiao factory defaults: DM-J4340 28 N m on joints
1-3, DM-J4310 10 N m on joints 4-6) and damps after `overcurrent_cycles` above `overcurrent_fraction` of it.
A rollout that spends long runs above that line in the env trips the over-current rule on the CAN path.
Prints, per joint, the peak |torque|, the fraction of physics steps above the driver's line, and the longest
such run in seconds. The source is the scripted expert, or a trained policy with `--policy`.
"""
from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import meco_envs  # noqa: F401  (registers the ids; before mujoco, it picks offscreen rendering)
import mujoco
from drivers.config import ArmConfig
from drivers.motors import ranges_for_motors
from drivers.arm import JOINT_MOTOR_IDS
from robots.arx_r5 import JOINT_TORQUE_LIMIT_NM


def _longest_run(flags: np.ndarray) -> int:
    best = current = 0
    for flag in flags:
        current = current + 1 if flag else 0
        best = max(best, current)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="MecoStackCubes-v0")
    parser.add_argument("--policy", default=None, help="run folder; default: the scripted expert")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--seed", type=int, default=100000)
    args = parser.parse_args()

    cfg = ArmConfig()
    ranges = ranges_for_motors(cfg.motor_models, cfg.model_ranges, cfg.range_overrides_by_id)
    motor_t_max = np.array([ranges[m].t_max_nm for m in JOINT_MOTOR_IDS])
    line = cfg.overcurrent_fraction * np.minimum(motor_t_max, JOINT_TORQUE_LIMIT_NM)

    forces: list[np.ndarray] = []
    recording = [False]

    def record(_model: mujoco.MjModel, data: mujoco.MjData) -> None:
        # Runs inside every physics step (and model compiles); the forces it reads are the previous step's.
        if recording[0]:
            forces.append(np.abs(data.actuator_force[:6]).copy())

    obs_type = "state" if args.policy is None else "pixels_agent_pos"
    env = gym.make(args.env, obs_type=obs_type)
    env_forcerange = env.unwrapped.model.actuator_forcerange[:6, 1].copy()
    if args.policy is None:
        source = meco_envs.make_expert(env)
        act = source.act
    else:
        import meco_policy  # here: torch is heavy, and the expert source never needs it

        source = meco_policy.load_policy(args.policy)
        act = source.select_action
    mujoco.set_mjcb_control(record)  # after every model is compiled: MjSpec.compile fails with a callback set
    try:
        successes = 0
        for seed in range(args.seed, args.seed + args.seeds):
            obs, _ = env.reset(seed=seed)
            source.reset()
            while True:
                action = act(obs)
                recording[0] = True
                obs, _, terminated, truncated, info = env.step(action)
                recording[0] = False
                if terminated or truncated:
                    successes += bool(info["is_success"])
                    break
        dt = float(env.unwrapped.model.opt.timestep)
        env.close()
    finally:
        mujoco.set_mjcb_control(None)

    f = np.array(forces)
    over = f >= line
    print(f"{args.env}, {args.policy or 'scripted expert'}: {args.seeds} episodes ({successes} successful), "
          f"{len(f)} physics steps of {dt * 1e3:.1f} ms")
    print(f"driver over-current: {cfg.overcurrent_cycles} cycles at {cfg.control_hz:.0f} Hz "
          f"= {cfg.overcurrent_cycles / cfg.control_hz * 1e3:.0f} ms above {cfg.overcurrent_fraction:.0%} of the T range")
    print("| joint | motor T range (N m) | driver line (N m) | env forcerange (N m) | peak |tau| (N m) | "
          "steps above line | longest run above (s) |")
    print("|---|---|---|---|---|---|---|")
    for j in range(6):
        print(f"| joint{j + 1} | {motor_t_max[j]:.0f} | {line[j]:.1f} | {env_forcerange[j]:.0f} | "
              f"{f[:, j].max():.1f} | {over[:, j].mean():.1%} | {_longest_run(over[:, j]) * dt:.3f} |")


if __name__ == "__main__":
    main()
