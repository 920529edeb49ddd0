"""Median time of one IK control step (`IKSolver.step`) on one core.

Prints the median and 90th percentile over many steps of a scripted-expert
style loop: the target moves along a small circle and every call starts from
the previous step's joints. Target: median <= 0.3 ms. Also prints the cost of
a full `solve` and of the Pinocchio helpers for reference.

Run: .venv/bin/python benchmarks/bench_ik.py [--steps N]
"""

from __future__ import annotations

import os

# One core: must be set before numpy / mujoco / pinocchio load their thread pools.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from robots.arx_r5 import HOME_QPOS_RAD, JOINT_LOWER_RAD, JOINT_UPPER_RAD  # noqa: E402
from robots.arx_r5.ik import IKSolver  # noqa: E402
from robots.arx_r5.kinematics import ArmKinematics  # noqa: E402

TARGET_MS = 0.3
CONTROL_DT_S = 0.1  # 10 Hz control, as in the environments


def _time_calls(fn, n: int) -> np.ndarray:
    times = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        times[i] = time.perf_counter() - t0
    return times * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5000, help="IK steps to time")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})

    solver, kin = IKSolver(), ArmKinematics()
    centre = kin.fk_tcp(HOME_QPOS_RAD)
    q = HOME_QPOS_RAD.copy()

    def one_step(i: int) -> None:
        nonlocal q
        target = centre.copy()
        angle = 2 * np.pi * i / 200
        target[:3, 3] += 0.05 * np.array([np.cos(angle) - 1.0, np.sin(angle), 0.0])
        q = solver.step(target, q, CONTROL_DT_S)

    _time_calls(one_step, 200)  # warm-up
    step_ms = _time_calls(one_step, args.steps)

    rng = np.random.default_rng(0)
    targets = [kin.fk_tcp(rng.uniform(JOINT_LOWER_RAD, JOINT_UPPER_RAD)) for _ in range(100)]
    results = []
    solve_ms = _time_calls(lambda i: results.append(solver.solve(targets[i], HOME_QPOS_RAD)), 100)
    fk_ms = _time_calls(lambda i: kin.fk_tcp(HOME_QPOS_RAD), 2000)
    grav_ms = _time_calls(lambda i: kin.gravity_torques(HOME_QPOS_RAD), 2000)

    median = float(np.median(step_ms))
    print(f"IK step (mink, daqp), one core: median {median:.3f} ms, "
          f"p90 {np.percentile(step_ms, 90):.3f} ms over {args.steps} steps "
          f"(target <= {TARGET_MS} ms: {'met' if median <= TARGET_MS else 'NOT met'})")
    print(f"IK solve of random reachable poses: median {np.median(solve_ms):.2f} ms, "
          f"max {solve_ms.max():.1f} ms, converged {sum(r.converged for r in results)}/100")
    print(f"Pinocchio fk_tcp median {np.median(fk_ms) * 1e3:.1f} us, "
          f"gravity_torques median {np.median(grav_ms) * 1e3:.1f} us")


if __name__ == "__main__":
    main()
