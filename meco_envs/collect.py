"""Collect scripted-expert demonstrations into an HDF5 episode dataset.

    python -m meco_envs.collect --env MecoStackCubes-v0 --episodes 100 --out data/stack \
        [--seed S] [--workers N] [--noise X] [--image-size 96] [--cameras front wrist] [--overwrite]

``--episodes`` counts *saved* (successful) episodes. Attempt k uses reset seed
``seed + k``; failed attempts are dropped and more seeds are tried, up to
``max_attempts``. Saved episodes are numbered in seed order, so the dataset
does not depend on the number of workers. Workers write each episode to a
hidden ``.part`` file and the parent renames it into place, so an
interrupted run leaves only complete ``episode_*.h5`` files (and no
``summary.json``). ``summary.json`` is written last.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import shutil
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Sequence

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from meco_envs.dataset import EpisodeBuffer, episode_filename, list_episodes  # noqa: E402
from meco_envs.errors import CollectError  # noqa: E402
from meco_envs.scene import CONTROL_HZ  # noqa: E402

SUMMARY_NAME = "summary.json"


@dataclass(frozen=True)
class CollectConfig:
    """Everything a collection run needs (one source of the defaults).

    Attributes:
        env_id: Registered env id.
        episodes: Number of successful episodes to save.
        out: Dataset folder.
        seed: Seed of the first attempt.
        workers: Parallel worker processes (1 = in process).
        noise: Expert noise scale (see `meco_envs.expert`).
        image_size: Square image size (px).
        cameras: Cameras to record.
        max_attempts: Attempt budget; default 2 * episodes + 10.
        overwrite: Replace an existing dataset in `out`.
    """

    env_id: str = "MecoStackCubes-v0"
    episodes: int = 100
    out: str = "data/stack"
    seed: int = 0
    workers: int = 1
    noise: float = 0.0
    image_size: int = 96
    cameras: tuple[str, ...] = ("front",)
    max_attempts: int | None = None
    overwrite: bool = False

    def __post_init__(self) -> None:
        from meco_envs import ENV_IDS

        if self.env_id not in ENV_IDS:
            raise CollectError(f"env_id: unknown task id {self.env_id!r}; expected one of {sorted(ENV_IDS)}")
        if self.episodes < 1:
            raise CollectError(f"episodes must be >= 1, got {self.episodes}")
        if self.workers < 1:
            raise CollectError(f"workers must be >= 1, got {self.workers}")
        if self.max_attempts is not None and self.max_attempts < self.episodes:
            raise CollectError(f"max_attempts ({self.max_attempts}) must be >= episodes ({self.episodes})")

    @property
    def attempt_budget(self) -> int:
        """Largest number of attempts the run may make."""
        return self.max_attempts if self.max_attempts is not None else 2 * self.episodes + 10


@dataclass(frozen=True)
class _Attempt:
    seed: int
    success: bool
    steps: int
    part_path: str | None
    seconds: float
    corrections: int
    completion_time: float | None


# One env and expert per process and configuration: building the renderer is
# the slow part of making an env, and workers run many attempts.
_WORKER_CACHE: dict[tuple, tuple] = {}


def _env_and_expert(cfg: CollectConfig):
    import gymnasium as gym

    import meco_envs

    key = (cfg.env_id, cfg.cameras, cfg.image_size, cfg.noise)
    if key not in _WORKER_CACHE:
        env = gym.make(cfg.env_id, obs_type="all", cameras=cfg.cameras,
                       image_size=cfg.image_size)
        _WORKER_CACHE[key] = (env, meco_envs.make_expert(env, noise=cfg.noise))
    return _WORKER_CACHE[key]


def _close_worker_cache() -> None:
    """Close the envs cached by in-process attempts (frees their GL contexts)."""
    for env, _ in _WORKER_CACHE.values():
        env.close()
    _WORKER_CACHE.clear()


def _run_attempt(cfg: CollectConfig, seed: int, part_dir: str) -> _Attempt:
    """Roll one expert episode out and, if it succeeds, write it to a hidden `.part` file."""
    from meco_envs.rollout import rollout_expert

    t0 = time.perf_counter()
    env, expert = _env_and_expert(cfg)
    buffer = EpisodeBuffer(cameras=cfg.cameras, with_depth=True)
    result = rollout_expert(env, expert, seed=seed, on_step=buffer.add)
    part = None
    if result.success:
        part = os.path.join(part_dir, f".seed_{seed:08d}.h5.part")
        attrs = {"task": env.unwrapped.instruction, "episode_index": -1, "env_id": cfg.env_id,
                 "seed": seed, "success": True, "control_hz": CONTROL_HZ, "noise": cfg.noise,
                 "stack_order": list(env.unwrapped.stack_order)}
        buffer.write(part, attrs)
    info = result.final_info
    return _Attempt(seed, result.success, result.steps, part, time.perf_counter() - t0,
                    int(info["corrections"]), info["completion_time"])


def _run_attempt_star(args: tuple[CollectConfig, int, str]) -> _Attempt:
    return _run_attempt(*args)


def _prepare_out(cfg: CollectConfig) -> Path:
    out = Path(cfg.out)
    if out.exists() and any(out.iterdir()):
        if not cfg.overwrite:
            raise CollectError(f"{out} is not empty; pass overwrite=True (--overwrite) to replace it")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    return out


def _finalize(part: str, out: Path, index: int) -> Path:
    """Give a finished `.part` file its episode index and move it into place atomically."""
    import h5py

    with h5py.File(part, "r+") as f:
        f.attrs["episode_index"] = index
    final = out / episode_filename(index)
    os.replace(part, final)
    return final


def _attempt_rounds(cfg: CollectConfig):
    """Yield lists of seeds to try, sized to what is still missing."""
    next_seed, used = cfg.seed, 0
    missing = cfg.episodes
    while used < cfg.attempt_budget:
        n = min(cfg.attempt_budget - used, max(missing + cfg.workers - 1, cfg.workers))
        seeds = list(range(next_seed, next_seed + n))
        next_seed += n
        used += n
        missing = yield seeds


def collect(cfg: CollectConfig | None = None, **overrides) -> dict:
    """Run a collection; returns the summary it writes to ``summary.json``.

    Args:
        cfg: Full configuration; or leave it out and pass `CollectConfig`
            fields as keywords, e.g. ``collect(env_id="MecoSortCubes-v0",
            episodes=50, out="data/sort")``.
        **overrides: Fields replacing those of `cfg`.

    Raises:
        CollectError: Bad configuration, non-empty output without overwrite, or
            fewer successes than requested within the attempt budget (the
            complete episodes and a summary stay on disk either way).
    """
    cfg = replace(cfg or CollectConfig(), **overrides)
    out = _prepare_out(cfg)
    t0 = time.perf_counter()
    attempts: list[_Attempt] = []
    saved = 0
    pool = mp.get_context("spawn").Pool(cfg.workers) if cfg.workers > 1 else None
    bar = tqdm(total=cfg.episodes, desc=f"collect {cfg.env_id}", unit="ep")
    try:
        rounds = _attempt_rounds(cfg)
        seeds = next(rounds)
        while True:
            jobs = [(cfg, s, str(out)) for s in seeds]
            results = pool.imap(_run_attempt_star, jobs) if pool else map(_run_attempt_star, jobs)
            for attempt in results:
                attempts.append(attempt)
                if attempt.success and saved < cfg.episodes:
                    _finalize(attempt.part_path, out, saved)
                    saved += 1
                    bar.update(1)
                elif attempt.part_path and os.path.exists(attempt.part_path):
                    os.remove(attempt.part_path)  # a surplus success past the target
                bar.set_postfix(success=f"{np.mean([a.success for a in attempts]):.0%}")
            if saved >= cfg.episodes:
                break
            try:
                seeds = rounds.send(cfg.episodes - saved)
            except StopIteration:
                break
    finally:
        bar.close()
        if pool is not None:
            pool.terminate()
            pool.join()
        else:
            _close_worker_cache()
    summary = _summary(cfg, out, attempts, saved, time.perf_counter() - t0)
    if saved < cfg.episodes:
        raise CollectError(f"only {saved} of {cfg.episodes} episodes succeeded in {len(attempts)} attempts")
    return summary


def _summary(cfg: CollectConfig, out: Path, attempts: list[_Attempt], saved: int, wall_s: float) -> dict:
    files = list_episodes(out)
    sizes = [p.stat().st_size for p in files]
    ok = [a for a in attempts if a.success]
    summary = {
        "env_id": cfg.env_id,
        "episodes": saved,
        "attempts": len(attempts),
        "success_rate": len(ok) / max(len(attempts), 1),
        "seeds": [a.seed for a in attempts if a.success][:saved],
        "failed_seeds": [a.seed for a in attempts if not a.success],
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
        "control_hz": CONTROL_HZ,
        "mean_steps": float(np.mean([a.steps for a in ok])) if ok else None,
        "mean_corrections": float(np.mean([a.corrections for a in ok])) if ok else None,
        "timing": {
            "wall_s": wall_s,
            "per_attempt_s": float(np.mean([a.seconds for a in attempts])) if attempts else None,
            "wall_per_saved_episode_s": wall_s / max(saved, 1),
        },
        "bytes_total": int(sum(sizes)),
        "bytes_per_episode": float(np.mean(sizes)) if sizes else None,
    }
    tmp = out / f".{SUMMARY_NAME}.part"
    tmp.write_text(json.dumps(summary, indent=2))
    os.replace(tmp, out / SUMMARY_NAME)
    return summary


def parse_args(argv: Sequence[str] | None = None) -> CollectConfig:
    """Parse the command line into a `CollectConfig`."""
    d = CollectConfig()
    p = argparse.ArgumentParser(prog="python -m meco_envs.collect", description=__doc__.splitlines()[0])
    p.add_argument("--env", dest="env_id", default=d.env_id)
    p.add_argument("--episodes", type=int, default=d.episodes)
    p.add_argument("--out", default=d.out)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--workers", type=int, default=d.workers)
    p.add_argument("--noise", type=float, default=d.noise)
    p.add_argument("--image-size", type=int, default=d.image_size)
    p.add_argument("--cameras", nargs="+", default=list(d.cameras))
    p.add_argument("--max-attempts", type=int, default=d.max_attempts)
    p.add_argument("--overwrite", action="store_true")
    a = p.parse_args(argv)
    return CollectConfig(env_id=a.env_id, episodes=a.episodes, out=a.out, seed=a.seed,
                         workers=a.workers, noise=a.noise, image_size=a.image_size,
                         cameras=tuple(a.cameras), max_attempts=a.max_attempts,
                         overwrite=a.overwrite)


def main(argv: Sequence[str] | None = None) -> None:
    """Command-line entry point."""
    summary = collect(parse_args(argv))
    print(json.dumps({k: summary[k] for k in ("episodes", "attempts", "success_rate", "timing",
                                              "bytes_per_episode")}, indent=2))


if __name__ == "__main__":
    main()
