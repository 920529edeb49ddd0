"""Control-loop timing of the ARX-R5 driver against the virtual arm on python-can's virtual bus.

Runs the driver (500 Hz control thread, gravity feed-forward) and the
MuJoCo-backed virtual arm in one process for a fixed time while a 50 Hz
target stream moves the arm, then prints period statistics, compute time per
cycle, missed feedback and bus rates. Targets from the issue: 500 Hz, p99
period error <= 0.5 ms, zero missed feedback. Numbers are printed as measured.

Usage: python benchmarks/bench_control_loop.py [--seconds 10] [--hz 500] [--priority 50] [--plot loop.png]
"""

from __future__ import annotations

import argparse
import os
import time
import uuid
from pathlib import Path

import numpy as np

from drivers.arm import ArxR5
from drivers.config import REALTIME_PRIORITY, ArmConfig, BusConfig
from drivers.realtime import thread_policy
from drivers.virtual_arm import VirtualArm, VirtualArmConfig
from robots.arx_r5 import HOME_QPOS_RAD


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--hz", type=float, default=500.0)
    parser.add_argument("--task", default=None, help="simulate a task scene (stack|sort) instead of the bare arm")
    parser.add_argument(
        "--priority", type=int, default=REALTIME_PRIORITY,
        help="SCHED_FIFO priority of the control, receive and virtual-arm threads; 0 = normal scheduling",
    )
    parser.add_argument("--plot", type=Path, default=None, help="also save a PNG of the periods and their errors")
    args = parser.parse_args()
    priority = args.priority or None
    channel = f"bench-{uuid.uuid4().hex[:8]}"
    config = ArmConfig(
        bus=BusConfig(interface="virtual", channel=channel, receive_priority=priority),
        control_hz=args.hz, control_priority=priority, gain_ramp_s=0.5, shutdown_damping_s=0.2,
    )
    start_called_s = time.monotonic()  # includes the scene build, the register checks, the handshake and the ramp
    sim_config = VirtualArmConfig(channel=channel, task=args.task, realtime_priority=priority)
    with VirtualArm(sim_config) as sim, ArxR5(config) as arm:
        startup_s = time.monotonic() - start_called_s
        policies = {
            "control": thread_policy(arm.control_thread), "receive": thread_policy(arm.bus.receive_thread),
            "virtual arm": thread_policy(sim.motor_thread),
        }
        before = arm.loop_stats()
        t0, cpu0_s = time.monotonic(), time.process_time()
        errors = []
        while (t := time.monotonic() - t0) < args.seconds:
            q_ref = HOME_QPOS_RAD + np.array([0.3, 0.2, -0.2, 0.3, 0.4, 0.5]) * np.sin(2 * np.pi * 0.25 * t)
            arm.set_target(q_ref, 0.04)
            errors.append(np.abs(arm.state().q_rad - q_ref))
            time.sleep(0.02)
        after = arm.loop_stats()
        cpu_share = (time.process_time() - cpu0_s) / (time.monotonic() - t0)
        bus = arm.bus.stats()
        sim_stats = sim.stats()
        fault = arm.fault
    n = after.cycles - before.cycles
    periods = after.periods_s[-(n - 1):]
    busy = after.busy_s[-(n - 1):]
    target = 1.0 / args.hz
    err = np.abs(periods - target)
    load = os.getloadavg()
    print(f"control loop vs virtual arm, {args.seconds:.1f} s, target {args.hz:.0f} Hz ({target * 1e3:.3f} ms)")
    print(f"  machine                   {os.cpu_count()} CPUs, load average {load[0]:.2f} / {load[1]:.2f} (1 / 5 min); "
          "driver, virtual arm physics and bus share one Python process")
    print(f"  CPU used by the process   {cpu_share:.2f} cores (one interpreter: above ~0.8 the loop starves)")
    print("  thread scheduling         " + ", ".join(f"{k} {v}" for k, v in policies.items()))
    print(f"  start-up                  {startup_s:.3f} s (scene, register checks, handshake, {config.gain_ramp_s} s ramp)")
    print(f"  cycles                    {n}  (expected {int(args.seconds * args.hz)}), achieved {n / args.seconds:.1f} Hz")
    print(f"  period mean / std         {periods.mean() * 1e3:.3f} / {periods.std() * 1e3:.3f} ms")
    print(f"  period min / max          {periods.min() * 1e3:.3f} / {periods.max() * 1e3:.3f} ms")
    print(f"  |period error| p50/p99/max {np.percentile(err, 50) * 1e3:.3f} / {np.percentile(err, 99) * 1e3:.3f} / {err.max() * 1e3:.3f} ms  (target p99 <= 0.5 ms)")
    print(f"  cycle busy p50 / p99      {np.percentile(busy, 50) * 1e3:.3f} / {np.percentile(busy, 99) * 1e3:.3f} ms")
    print(f"  overruns (> 1 period late) {after.overruns - before.overruns}")
    print(f"  missed feedback           {after.missed_feedback_cycles - before.missed_feedback_cycles} cycles, "
          f"{after.missed_feedback_frames - before.missed_feedback_frames} frames (target 0)")
    print(f"  bus rx / tx rate          {bus.rx_rate_hz:.0f} / {bus.tx_rate_hz:.0f} frames/s, decode errors {bus.decode_errors}, send errors {bus.send_errors}")
    print(f"  virtual arm               {sim_stats.physics_steps} physics steps, {sim_stats.catch_up_skips} skipped, {sim_stats.comm_timeouts} comm timeouts")
    e = np.array(errors)[int(1.0 / 0.02):]  # skip the first second
    print(f"  tracking |q - q_ref| max / mean over joints: {e.max():.4f} / {e.mean():.4f} rad (50 Hz targets, 0.25 Hz sine)")
    print(f"  fault                     {fault}")
    if args.plot is not None:
        _plot(args.plot, periods, target, policies["control"])
        print(f"  plot                      {args.plot}")


def _plot(path: Path, periods: np.ndarray, target_s: float, scheduling: str) -> None:
    """Period over time and the distribution of its error (log counts, so the tail shows)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_t, ax_h) = plt.subplots(1, 2, figsize=(11, 3.5))
    ax_t.plot(np.cumsum(periods), periods * 1e3, lw=0.5)
    ax_t.axhline(target_s * 1e3, color="k", lw=0.8, ls="--")
    ax_t.set(xlabel="time (s)", ylabel="period (ms)", title=f"control period ({scheduling})")
    ax_h.hist(np.abs(periods - target_s) * 1e3, bins=100, log=True)
    ax_h.axvline(0.5, color="r", lw=0.8, ls="--", label="p99 target 0.5 ms")
    ax_h.set(xlabel="|period error| (ms)", ylabel="cycles", title="period error")
    ax_h.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
