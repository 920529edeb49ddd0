"""Collect scripted-expert demonstrations into an HDF5 episode dataset.

    python -m meco_envs.collect --env MecoStackCubes-v0 --episodes 100 --out data/stack \
        [--seed S] [--workers N] [--noise X] [--place-noise M] [--image-size 96] [--cameras front wrist]
        [--overwrite | --resume]

``--episodes`` counts *saved* (successful) episodes. Attempt k uses reset seed
``seed + k``; failed attempts are dropped and more seeds are tried, up to
``max_attempts``. Saved episodes are numbered in seed order, so the dataset
does not depend on the number of workers. Workers build each episode file in
memory and return its bytes; the parent writes them to a hidden ``.part`` file
and renames it into place, so an interrupted run leaves only complete
``episode_*.h5`` files (and no ``summary.json``). ``summary.json`` is written last.

Nothing is deleted that the collector did not write: every argument is checked
(against the compiled scene for cameras and image size) before the disk is
touched; ``overwrite`` removes only ``episode_*.h5``, ``summary.json`` and the
collector's ``.part`` files, and refuses a folder holding anything else;
``resume`` keeps the episodes present and tops the dataset up to ``episodes``
from the seed after the last one used. Leftover ``.part`` files are removed at
start and at exit (also on SIGTERM). A full disk ends in `CollectError`.
"""

from __future__ import annotations

import argparse
import errno
import json
import math
import multiprocessing as mp
import os
import re
import signal
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Sequence

import gymnasium as gym
import numpy as np
from tqdm import tqdm

import meco_envs
from meco_envs import ENV_IDS
from meco_envs.dataset import (
    EpisodeBuffer,
    episode_filename,
    list_episodes,
    open_episode,
    recorded_expert_version,
    set_episode_index,
    write_bytes_atomic,
)
from meco_envs.errors import CollectError, MecoEnvError
from meco_envs.expert import EXPERT_VERSION
from meco_envs.progress import refresh_interval
from meco_envs.rollout import rollout_expert
from meco_envs.scene import CONTROL_HZ, build_scene_spec

SUMMARY_NAME = "summary.json"
_EPISODE_RE = re.compile(r"^episode_\d{6}\.h5$")
# Temp files this collector (or an older version of it) writes: episode and summary temps
# (`write_bytes_atomic`) and the per-seed worker files of earlier versions.
_PART_RE = re.compile(r"^\.(episode_\d{6}\.h5\.\d+|seed_\d{8}\.h5(\.part\.\d+)?|summary\.json)\.part$")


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
        place_noise_m: Std (m) of the expert's placement offset, recovery data (see `meco_envs.expert`).
        image_size: Square image size (px).
        cameras: Cameras to record.
        max_attempts: Attempt budget of this run; default 2 * (episodes still missing) + 10.
        overwrite: Replace an existing dataset in `out` (only files the collector writes).
        resume: Keep the episodes in `out` and top the dataset up to `episodes`.
    """

    env_id: str = "MecoStackCubes-v0"
    episodes: int = 100
    out: str = "data/stack"
    seed: int = 0
    workers: int = 1
    noise: float = 0.0
    place_noise_m: float = 0.0
    image_size: int = 96
    cameras: tuple[str, ...] = ("front",)
    max_attempts: int | None = None
    overwrite: bool = False
    resume: bool = False

    def __post_init__(self) -> None:
        if self.env_id not in ENV_IDS:
            raise CollectError(f"env_id: unknown task id {self.env_id!r}; expected one of {sorted(ENV_IDS)}")
        _require_int("episodes", self.episodes, 1)
        _require_int("seed", self.seed, 0)
        _require_int("workers", self.workers, 1)
        _require_int("image_size", self.image_size, 1)
        _require_nonnegative("noise", self.noise)
        _require_nonnegative("place_noise_m", self.place_noise_m)
        if not isinstance(self.cameras, tuple) or not self.cameras \
                or not all(isinstance(c, str) for c in self.cameras) or len(set(self.cameras)) != len(self.cameras):
            raise CollectError(f"cameras must be a non-empty tuple of distinct names, got {self.cameras!r}")
        if not isinstance(self.out, str) or not self.out:
            raise CollectError(f"out must be a non-empty path, got {self.out!r}")
        if self.max_attempts is not None:
            _require_int("max_attempts", self.max_attempts, 1)
            if not self.resume and self.max_attempts < self.episodes:
                raise CollectError(f"max_attempts ({self.max_attempts}) must be >= episodes ({self.episodes})")
        if self.overwrite and self.resume:
            raise CollectError("overwrite and resume exclude each other: pick one")

    def attempt_budget(self, missing: int) -> int:
        """Largest number of attempts the run may make when `missing` episodes are still to be saved."""
        return self.max_attempts if self.max_attempts is not None else 2 * missing + 10


def _require_nonnegative(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise CollectError(f"{name} must be a finite number >= 0, got {value!r}")


def _require_int(name: str, value: object, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise CollectError(f"{name} must be an integer >= {minimum}, got {value!r}")


def check_scene(cfg: CollectConfig) -> None:
    """Check `cfg.cameras` and `cfg.image_size` against the compiled task scene (no renderer is made).

    Raises:
        CollectError: A camera the scene lacks, or an image larger than its offscreen framebuffer.
    """
    kw = ENV_IDS[cfg.env_id]
    model = build_scene_spec(kw["task"], kw["randomized"]).compile()
    names = [model.camera(i).name for i in range(model.ncam)]
    unknown = [c for c in cfg.cameras if c not in names]
    if unknown:
        raise CollectError(f"cameras: {cfg.env_id} has cameras {names}, got unknown {unknown}")
    limit = min(model.vis.global_.offwidth, model.vis.global_.offheight)
    if cfg.image_size > limit:
        raise CollectError(f"image_size must be <= {limit} px (the scene's offscreen framebuffer), "
                           f"got {cfg.image_size}")


@dataclass(frozen=True)
class _Attempt:
    seed: int
    success: bool
    steps: int
    image: bytes | None  # the episode file's bytes (successful attempts only)
    seconds: float
    corrections: int
    completion_time: float | None


# One env and expert per process and configuration: building the renderer is
# the slow part of making an env, and workers run many attempts.
_WORKER_CACHE: dict[tuple, tuple] = {}


def _env_and_expert(cfg: CollectConfig):
    key = (cfg.env_id, cfg.cameras, cfg.image_size, cfg.noise, cfg.place_noise_m)
    if key not in _WORKER_CACHE:
        env = gym.make(cfg.env_id, obs_type="all", cameras=cfg.cameras,
                       image_size=cfg.image_size)
        _WORKER_CACHE[key] = (env, meco_envs.make_expert(env, noise=cfg.noise, place_noise_m=cfg.place_noise_m))
    return _WORKER_CACHE[key]


def _close_worker_cache() -> None:
    """Close the envs cached by in-process attempts (frees their GL contexts)."""
    for env, _ in _WORKER_CACHE.values():
        env.close()
    _WORKER_CACHE.clear()


def _run_attempt(cfg: CollectConfig, seed: int) -> _Attempt:
    """Roll one expert episode out and, if it succeeds, build its HDF5 file in memory."""
    t0 = time.perf_counter()
    env, expert = _env_and_expert(cfg)
    buffer = EpisodeBuffer(cameras=cfg.cameras, with_depth=True)
    result = rollout_expert(env, expert, seed=seed, on_step=buffer.add)
    image = None
    if result.success:
        attrs = {"task": env.unwrapped.instruction, "episode_index": -1, "env_id": cfg.env_id,
                 "seed": seed, "success": True, "control_hz": CONTROL_HZ, "noise": cfg.noise,
                 "place_noise_m": cfg.place_noise_m, "stack_order": list(env.unwrapped.stack_order),
                 "expert_version": EXPERT_VERSION}
        image = buffer.to_bytes(attrs)
    info = result.final_info
    return _Attempt(seed, result.success, result.steps, image, time.perf_counter() - t0,
                    int(info["corrections"]), info["completion_time"])


def _run_attempt_star(args: tuple[CollectConfig, int]) -> _Attempt:
    return _run_attempt(*args)


@dataclass(frozen=True)
class _Existing:
    """What a resumed run keeps: the episodes in `out` and the seeds already used."""

    seeds: tuple[int, ...] = ()          # seeds of the kept episodes, by episode index
    failed_seeds: tuple[int, ...] = ()   # failed seeds named by the previous run's summary
    prior_attempts: int = 0              # attempts the previous summary counted (0 without one)


class _Terminated(BaseException):
    """SIGTERM arrived; a BaseException so that nothing on the way up handles it as an error."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"terminated by {signal.Signals(signum).name}")
        self.signum = signum


def _is_ours(path: Path) -> bool:
    return path.is_file() and bool(_EPISODE_RE.match(path.name) or path.name == SUMMARY_NAME
                                   or _PART_RE.match(path.name))


def remove_part_files(out: str | os.PathLike) -> list[Path]:
    """Remove the collector's temp files (``.episode_*.h5.<pid>.part``, ...) from `out`; returns them."""
    out = Path(out)
    parts = [p for p in out.iterdir() if p.is_file() and _PART_RE.match(p.name)] if out.is_dir() else []
    for part in parts:
        part.unlink(missing_ok=True)
    return parts


def _prepare_out(cfg: CollectConfig) -> tuple[Path, _Existing]:
    """Make `cfg.out` ready: refuse, clear (only our files) or read it for a resume."""
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise CollectError(f"out: {out} exists and is not a folder")
    existing = _Existing()
    entries = sorted(out.iterdir()) if out.is_dir() else []
    contents = [p for p in entries if not (p.is_file() and _PART_RE.match(p.name))]
    if contents and cfg.resume:
        existing = _read_existing(cfg, out)
    elif contents and cfg.overwrite:
        foreign = [p.name for p in contents if not _is_ours(p)]
        if foreign:
            raise CollectError(f"overwrite: {out} holds files the collector did not write, so it is left "
                               f"untouched: {foreign[:10]}{' ...' if len(foreign) > 10 else ''}; "
                               "move them away or pick another --out")
        for path in contents:
            path.unlink()
    elif contents:
        raise CollectError(f"{out} is not empty; pass --overwrite (overwrite=True) to replace the dataset "
                           "or --resume (resume=True) to top it up")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CollectError(f"out: cannot create {out}: {e.strerror}") from e
    if not os.access(out, os.W_OK | os.X_OK):
        raise CollectError(f"out: {out} is not writable")
    remove_part_files(out)
    return out, existing


def _read_existing(cfg: CollectConfig, out: Path) -> _Existing:
    """The episodes a resume keeps, checked against `cfg`; the old summary is removed (it goes stale)."""
    files = list_episodes(out)
    seeds = []
    for index, path in enumerate(files):
        if path.name != episode_filename(index):
            raise CollectError(f"resume: episode files in {out} are not numbered 0..{len(files) - 1} "
                               f"(expected {episode_filename(index)}, found {path.name})")
        with open_episode(path) as f:
            got = (str(f.attrs.get("env_id")), float(f.attrs.get("noise", 0.0)),
                   float(f.attrs.get("place_noise_m", 0.0)), recorded_expert_version(f.attrs))
            shapes = [f[f"obs/pixels/{c}"].shape[1:3] if f"obs/pixels/{c}" in f else None for c in cfg.cameras]
            seeds.append(int(f.attrs["seed"]))
        if got != (cfg.env_id, float(cfg.noise), float(cfg.place_noise_m), EXPERT_VERSION) \
                or any(s != (cfg.image_size,) * 2 for s in shapes):
            raise CollectError(
                f"resume: {path.name} was recorded with env_id={got[0]!r}, noise={got[1]}, place_noise_m={got[2]}, "
                f"expert version {got[3]}, image shapes {dict(zip(cfg.cameras, shapes))}; this run asks for "
                f"env_id={cfg.env_id!r}, noise={cfg.noise}, place_noise_m={cfg.place_noise_m}, "
                f"expert version {EXPERT_VERSION}, "
                f"cameras {list(cfg.cameras)} at {cfg.image_size}x{cfg.image_size}")
    failed, prior = (), 0
    summary_path = out / SUMMARY_NAME
    if summary_path.is_file():
        try:
            old = json.loads(summary_path.read_text())
        except json.JSONDecodeError as e:
            raise CollectError(f"resume: {summary_path} is not valid JSON ({e}); delete it and rerun") from e
        failed, prior = tuple(int(s) for s in old.get("failed_seeds", [])), int(old.get("attempts", 0))
        summary_path.unlink()
    return _Existing(tuple(seeds), failed, prior)


def _save_episode(image: bytes, out: Path, index: int) -> Path:
    """Give an episode's bytes their index and write them atomically to ``episode_<index>.h5``."""
    final = out / episode_filename(index)
    try:
        return write_bytes_atomic(set_episode_index(image, index), final)
    except OSError as e:
        raise CollectError(_write_failure(e, final, index)) from e


def _write_failure(e: OSError, path: Path, complete: int) -> str:
    what = "disk full" if e.errno == errno.ENOSPC else (e.strerror or str(e))
    return (f"cannot write {path}: {what}; the {complete} complete episode(s) before it are kept and no partial "
            "file is left; free space and rerun with --resume")


def _attempt_rounds(cfg: CollectConfig, first_seed: int, missing: int):
    """Yield lists of seeds to try, sized to what is still missing."""
    next_seed, used, budget = first_seed, 0, cfg.attempt_budget(missing)
    while used < budget:
        n = min(budget - used, max(missing + cfg.workers - 1, cfg.workers))
        seeds = list(range(next_seed, next_seed + n))
        next_seed += n
        used += n
        missing = yield seeds


def _raise_terminated(signum: int, frame) -> None:
    raise _Terminated(signum)


def collect(cfg: CollectConfig | None = None, **overrides) -> dict:
    """Run a collection; returns the summary it writes to ``summary.json``.

    Args:
        cfg: Full configuration; or leave it out and pass `CollectConfig`
            fields as keywords, e.g. ``collect(env_id="MecoSortCubes-v0",
            episodes=50, out="data/sort")``.
        **overrides: Fields replacing those of `cfg`.

    Raises:
        CollectError: Bad configuration (checked before the disk is touched), a
            non-empty output without overwrite/resume, a folder with foreign
            files under overwrite, a failed write (full disk), or fewer successes
            than requested within the attempt budget. Complete episodes stay on
            disk in every case; ``.part`` files never do.
        DatasetError: A resume found an unreadable episode file (named).
    """
    cfg = replace(cfg or CollectConfig(), **overrides)
    check_scene(cfg)
    out, existing = _prepare_out(cfg)
    in_main = mp.current_process().name == "MainProcess" and _is_main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if in_main else None
    try:
        return _collect_into(cfg, out, existing)
    finally:
        remove_part_files(out)
        if in_main:
            signal.signal(signal.SIGTERM, previous)


def _is_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _collect_into(cfg: CollectConfig, out: Path, existing: _Existing) -> dict:
    t0 = time.perf_counter()
    attempts: list[_Attempt] = []
    saved = len(existing.seeds)
    missing = cfg.episodes - saved
    if missing > 0:
        pool = mp.get_context("spawn").Pool(cfg.workers) if cfg.workers > 1 else None
        bar = tqdm(total=cfg.episodes, initial=saved, desc=f"collect {cfg.env_id}", unit="ep",
                   mininterval=refresh_interval())
        first_seed = max([cfg.seed, *(s + 1 for s in existing.seeds + existing.failed_seeds)])
        try:
            rounds = _attempt_rounds(cfg, first_seed, missing)
            seeds = next(rounds)
            while True:
                jobs = [(cfg, s) for s in seeds]
                results = pool.imap(_run_attempt_star, jobs) if pool else map(_run_attempt_star, jobs)
                for attempt in results:
                    attempts.append(attempt)
                    if attempt.success and saved < cfg.episodes:  # a surplus success is dropped
                        _save_episode(attempt.image, out, saved)
                        saved += 1
                        bar.update(1)
                    bar.set_postfix(success=f"{np.mean([a.success for a in attempts]):.0%}", refresh=False)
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
    summary = _summary(cfg, out, existing, attempts, saved, time.perf_counter() - t0)
    if saved < cfg.episodes:
        raise CollectError(f"only {saved} of {cfg.episodes} episodes succeeded in {len(attempts)} attempts "
                           "(the complete ones are kept; rerun with --resume and a larger --max-attempts)")
    return summary


def _summary(cfg: CollectConfig, out: Path, existing: _Existing, attempts: list[_Attempt], saved: int,
             wall_s: float) -> dict:
    """Write ``summary.json``. Attempts and success rate count this run's attempts plus those of the
    summary a resume found (a killed run leaves none: its kept episodes then count as one attempt each)."""
    files = list_episodes(out)
    sizes = [p.stat().st_size for p in files]
    ok = [a for a in attempts if a.success]
    new_seeds = [a.seed for a in ok][: max(saved - len(existing.seeds), 0)]
    prior_attempts = max(existing.prior_attempts, len(existing.seeds) + len(existing.failed_seeds))
    prior_ok = prior_attempts - len(existing.failed_seeds)
    summary = {
        "env_id": cfg.env_id,
        "episodes": len(files),
        "attempts": prior_attempts + len(attempts),
        "success_rate": (prior_ok + len(ok)) / max(prior_attempts + len(attempts), 1),
        "seeds": list(existing.seeds) + new_seeds,
        "failed_seeds": list(existing.failed_seeds) + [a.seed for a in attempts if not a.success],
        "resumed_episodes": len(existing.seeds),
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
        "control_hz": CONTROL_HZ,
        "expert_version": EXPERT_VERSION,
        "mean_steps": float(np.mean([a.steps for a in ok])) if ok else None,
        "mean_corrections": float(np.mean([a.corrections for a in ok])) if ok else None,
        "timing": {
            "wall_s": wall_s,
            "per_attempt_s": float(np.mean([a.seconds for a in attempts])) if attempts else None,
            "wall_per_saved_episode_s": wall_s / max(len(new_seeds), 1),
        },
        "bytes_total": int(sum(sizes)),
        "bytes_per_episode": float(np.mean(sizes)) if sizes else None,
    }
    try:
        write_bytes_atomic(json.dumps(summary, indent=2).encode(), out / SUMMARY_NAME)
    except OSError as e:
        raise CollectError(_write_failure(e, out / SUMMARY_NAME, len(files))) from e
    return summary


PROG = "python -m meco_envs.collect"


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser; every flag's help states its unit and default."""
    d = CollectConfig()
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--env", dest="env_id", default=d.env_id, help="registered task id")
    p.add_argument("--episodes", type=int, default=d.episodes,
                   help="successful episodes the dataset should hold (count)")
    p.add_argument("--out", default=d.out, help="dataset folder")
    p.add_argument("--seed", type=int, default=d.seed, help="reset seed of the first attempt")
    p.add_argument("--workers", type=int, default=d.workers, help="worker processes (1 = in process)")
    p.add_argument("--noise", type=float, default=d.noise,
                   help="expert DART noise scale (>= 0; 1 = 0.01 rad joint-target std)")
    p.add_argument("--place-noise", dest="place_noise_m", type=float, default=d.place_noise_m,
                   help="std (m) of the expert's tcp offset while placing, recovery data (>= 0)")
    p.add_argument("--image-size", type=int, default=d.image_size, help="square image side (px)")
    p.add_argument("--cameras", nargs="+", default=list(d.cameras), help="cameras to record (front, wrist)")
    p.add_argument("--max-attempts", type=int, default=d.max_attempts,
                   help="attempt budget of this run; None means 2 x episodes missing + 10")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--overwrite", action="store_true",
                      help="replace the dataset in --out (only episode_*.h5, summary.json and .part files)")
    mode.add_argument("--resume", action="store_true",
                      help="keep the episodes in --out and top the dataset up to --episodes")
    return p


def parse_args(argv: Sequence[str] | None = None) -> CollectConfig:
    """Parse the command line into a `CollectConfig` (bad values: ``prog: error: ...``, exit 2)."""
    p = build_parser()
    a = p.parse_args(argv)
    try:
        return CollectConfig(env_id=a.env_id, episodes=a.episodes, out=a.out, seed=a.seed,
                             workers=a.workers, noise=a.noise, place_noise_m=a.place_noise_m, image_size=a.image_size,
                             cameras=tuple(a.cameras), max_attempts=a.max_attempts,
                             overwrite=a.overwrite, resume=a.resume)
    except CollectError as e:
        p.error(str(e))


def main(argv: Sequence[str] | None = None) -> None:
    """Command-line entry point: errors are one line, ``prog: error: ...``, exit 2 (SIGTERM: 143)."""
    cfg = parse_args(argv)
    try:
        summary = collect(cfg)
    except MecoEnvError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        sys.exit(2)
    except _Terminated as e:
        print(f"{PROG}: {e}; the complete episodes in {cfg.out} are kept (continue with --resume)",
              file=sys.stderr)
        sys.exit(128 + e.signum)
    print(json.dumps({k: summary[k] for k in ("episodes", "attempts", "success_rate", "timing",
                                              "bytes_per_episode")}, indent=2))


if __name__ == "__main__":
    main()
