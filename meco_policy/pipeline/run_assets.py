"""How a run's inputs are found or built: the dataset (collected or converted), the tokenizer and the frame cache.

Everything here is idempotent: a dataset with episodes, a trained tokenizer or a cache with the right key is
reused, so rank 0 of a training job builds what is missing and every rank then loads the same files.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import multiprocessing
import os
import time
from pathlib import Path

import numpy as np

from meco_envs.collect import CollectConfig, collect
from meco_envs.dataset import DatasetError, episode_info, list_episodes, read_episode, recorded_expert_version
from meco_envs.expert import EXPERT_VERSION
from meco_envs.export_lerobot import converted_folder, ensure_converted, is_lerobot_dataset
from meco_policy.model.configuration_meco import MecoConfig
from meco_policy.model.localiser import WEIGHTS_FILE as LOCALISER_FILE
from meco_policy.model.localiser import save_localiser
from meco_policy.model.tokenizer import train_tokenizer
from meco_policy.pipeline.encoders import TOKENIZER_CONFIG_FILE, TOKENIZER_FILE, make_encoders
from meco_policy.pipeline.frame_cache import CACHE_DIR, CacheError, FrameCache, file_hash, get_or_build_cache
from meco_policy.pipeline.localiser_training import (
    joined, load_localiser_frames, reference_pose, relit_localiser_frames, split_paths, summary_line, train_localiser,
    write_log,
)

TOKENIZER_MAX_FRAMES = 8000  # frames sampled for tokenizer training (bounds memory: 8000 x 96 x 96 x 3 B = 221 MB)


def tokenizer_dir(dataset_dir: Path, model_cfg: MecoConfig, steps: int) -> Path:
    """Where the dataset's tokenizer for this tokenizer config and training length lives."""
    ident = json.dumps({"tokenizer": model_cfg.to_dict()["tokenizer"], "steps": steps}, sort_keys=True)
    return Path(dataset_dir) / CACHE_DIR / f"tokenizer-{hashlib.sha256(ident.encode()).hexdigest()[:12]}"


def episode_dir(dataset_dir: Path) -> Path:
    """The episode folder training reads: `dataset_dir`, or for a LeRobot v3 dataset its converted copy."""
    return converted_folder(dataset_dir) if is_lerobot_dataset(dataset_dir) else Path(dataset_dir)


def ensure_dataset(dataset_dir: Path, env_id: str, episodes: int, seed: int, quiet: bool = False,
                   place_noise_m: float = 0.0) -> Path:
    """Collect `episodes` expert demonstrations of `env_id` into `dataset_dir` unless it has episodes.

    `place_noise_m` is the expert's placement noise (recovery data) for a collection.

    A LeRobot v3 dataset (``meta/info.json``) is converted once into `episode_dir` instead.
    Returns the episode folder.

    Raises:
        DatasetError: The episodes were collected by another version of the scripted expert.
    """
    if is_lerobot_dataset(dataset_dir):
        return ensure_converted(dataset_dir, quiet=quiet)
    if Path(dataset_dir).is_dir() and (files := list_episodes(dataset_dir)):
        check_expert_version(files)
        if len(files) < episodes and not quiet:
            print(f"{dataset_dir}: training on its {len(files)} episodes, fewer than the {episodes} asked for; top it up "
                  f"with {top_up_command(env_id, dataset_dir, episodes)}")
        return Path(dataset_dir)
    if not quiet:
        print(f"collecting {episodes} demonstrations of {env_id} into {dataset_dir}")
    workers = max(1, min(2, os.cpu_count() or 1))
    collect(CollectConfig(env_id=env_id, episodes=episodes, out=str(dataset_dir), seed=seed, workers=workers,
                          place_noise_m=place_noise_m))
    return Path(dataset_dir)


def top_up_command(env_id: str, dataset_dir: Path, episodes: int) -> str:
    """The command, in backticks, that adds demonstrations to `dataset_dir` until it holds `episodes`."""
    return f"`python -m meco_envs.collect --env {env_id} --out {dataset_dir} --episodes {episodes} --resume`"


def check_expert_version(files: list[Path]) -> None:
    """Raise `DatasetError` if the first or last of `files` was collected by another version of the scripted
    expert (episodes recorded on the arm have no version and pass)."""
    for path in {files[0], files[-1]}:
        attrs = episode_info(path).attrs
        version = recorded_expert_version(attrs)
        if version not in (None, EXPERT_VERSION):
            raise DatasetError(
                f"{path} was collected by scripted expert version {version}; this code's expert is version "
                f"{EXPERT_VERSION} (meco_envs.expert.EXPERT_VERSION), whose demonstrations differ. Move the "
                f"folder {path.parent} aside and rerun to collect a new one, or collect with "
                f"`python -m meco_envs.collect --env {attrs.get('env_id')} --out {path.parent} --overwrite`")


def dataset_record(dataset_dir: Path) -> dict:
    """What a run records of its episode folder: the path, the episode count and the scripted expert's version
    that the first episode records (`recorded_expert_version`)."""
    files = list_episodes(dataset_dir)
    version = recorded_expert_version(episode_info(files[0]).attrs) if files else None
    return {"dataset": str(dataset_dir), "episodes": len(files), "expert_version": version}


def _sample_frames(dataset_dir: Path, camera: str, max_frames: int, seed: int) -> np.ndarray:
    files = list_episodes(dataset_dir)
    lengths = [episode_info(p).length for p in files]
    stride = max(1, int(np.ceil(sum(lengths) / max_frames)))
    offset = int(np.random.default_rng(seed).integers(stride))
    frames = [read_episode(p, ("pixels",), camera, steps=slice(offset, None, stride))["pixels"] for p in files]
    return np.concatenate(frames)


def ensure_tokenizer(dataset_dir: Path, model_cfg: MecoConfig, camera: str, steps: int, seed: int, batch_size: int = 16,
                     quiet: bool = False) -> Path:
    """Train and save the dataset's video tokenizer unless it exists; returns its folder."""
    folder = tokenizer_dir(dataset_dir, model_cfg, steps)
    if (folder / TOKENIZER_FILE).is_file() and (folder / TOKENIZER_CONFIG_FILE).is_file():
        return folder
    frames = _sample_frames(Path(dataset_dir), camera, TOKENIZER_MAX_FRAMES, seed)
    if tuple(frames.shape[1:3]) != tuple(model_cfg.tokenizer.image_hw):
        raise CacheError(f"dataset frames are {frames.shape[1:3]}, the tokenizer expects "
                         f"{tuple(model_cfg.tokenizer.image_hw)} (set tokenizer.image_hw or re-collect)")
    log = None if quiet else (lambda s, loss: print(f"tokenizer step {s}: mse {loss:.4f}"))
    tok = train_tokenizer(frames, model_cfg.tokenizer, steps=steps, batch_size=batch_size, seed=seed, log=log)
    tmp = folder.with_name(folder.name + ".tmp")
    tok.save(tmp)
    tmp.replace(folder)
    return folder


def dataset_cache(dataset_dir: Path, model_cfg: MecoConfig, camera: str, tokenizer_steps: int) -> FrameCache:
    """The frame cache of a dataset for this model config's tokenizer and teacher (built if missing)."""
    folder = tokenizer_dir(dataset_dir, model_cfg, tokenizer_steps)
    has_depth = check_teacher_input(Path(dataset_dir), model_cfg, camera)
    enc = make_encoders(model_cfg, folder, with_teacher=has_depth)
    parts = {"tokenizer": file_hash(folder / TOKENIZER_FILE), "patch": model_cfg.slots.patch_size,
             "teacher": model_cfg.to_dict()["teacher"], "language": model_cfg.to_dict()["language"]}
    return get_or_build_cache(Path(dataset_dir), camera, enc.encode, enc.geometry if has_depth else None,
                              enc.tokenize, parts)


def check_teacher_input(dataset_dir: Path, model_cfg: MecoConfig, camera: str) -> bool:
    """Whether the dataset has depth for `camera` (its first episode); the teacher runs exactly then.

    Datasets with depth always get teacher tokens (one cache for every variant). One without depth (converted
    from LeRobot) serves only variants without the 4D expert.

    Raises:
        CacheError: The variant has the 4D expert and the dataset has no depth.
    """
    files = list_episodes(dataset_dir)
    if not files:
        return True  # no episodes: the cache builder reports it
    has_depth = camera in episode_info(files[0]).depth_cameras
    if model_cfg.variant.geo_expert and not has_depth:
        raise CacheError(f"{dataset_dir}: variant {model_cfg.variant.name!r} needs depth (/obs/depth/{camera}) for "
                         "its geometry teacher and this dataset has none (a LeRobot dataset has no depth); "
                         "train it with --variant fastwam")
    return has_depth


class LocaliserJob:
    """The dataset's localiser, trained in a second process while the WAM trains (or already there).

    `wait()` joins it and returns the folder. The child runs on one torch thread, so on a 2-core machine the
    WAM keeps the other core. Runs on one dataset and seed share one training: the first claims a lock file
    beside the folder, and the others wait for its weights instead of training a copy on the same cores.

    Args:
        dataset_dir, model_cfg, camera, seed, end_by: as for `ensure_localiser`.
    """

    def __init__(self, dataset_dir: Path, model_cfg: MecoConfig, camera: str, seed: int,
                 end_by: float | None = None) -> None:
        self.folder = localiser_dir(dataset_dir, model_cfg, seed)
        self._args = (str(dataset_dir), model_cfg.to_dict(), camera, seed, end_by)
        self._process = None
        self._lock = self.folder.with_name(self.folder.name + ".lock")
        self.trained_by: int | None = None  # pid of another run's localiser process this job waits for
        if (self.folder / LOCALISER_FILE).is_file():
            return
        self.trained_by = _claim_lock(self._lock)
        if self.trained_by is None:
            ctx = multiprocessing.get_context("spawn")  # no fork of a process holding torch threads
            self._process = ctx.Process(target=_localiser_worker, name="meco-localiser", args=self._args,
                                        daemon=True)
            self._process.start()
            self._lock.write_text(str(self._process.pid))  # waiters watch the process that does the work

    @property
    def running(self) -> bool:
        """Whether this job's own training process is alive (another run's is not counted)."""
        return self._process is not None and self._process.is_alive()

    @property
    def busy(self) -> bool:
        """Whether the localiser is still in training, by this job's process or by another run's."""
        if self.running:
            return True
        return (self.trained_by is not None and not (self.folder / LOCALISER_FILE).is_file()
                and _pid_alive(self.trained_by))

    def wait(self, poll_s: float = 5.0) -> Path:
        """Join the training process (or wait for the run that trains it); the localiser's folder.

        When the other run's process ends without weights, this one trains the localiser in the foreground.

        Raises:
            CacheError: the process failed (its traceback is on stderr above) or left no weights.
        """
        if self._process is not None:
            self._process.join()
            code, self._process = self._process.exitcode, None
            self._release()
            if code != 0:
                raise CacheError(f"localiser training failed (exit code {code}); its error is printed above. "
                                 f"Train it alone with localiser.train_beside_wam false to see it in the foreground")
        elif self.trained_by is not None:
            while not (self.folder / LOCALISER_FILE).is_file() and _pid_alive(self.trained_by):
                time.sleep(poll_s)
            if not (self.folder / LOCALISER_FILE).is_file():
                print(f"localiser: the process training it (pid {self.trained_by}) ended without weights; "
                      "training it here")
                dataset_dir, model_dict, camera, seed, end_by = self._args
                ensure_localiser(Path(dataset_dir), MecoConfig.from_dict(model_dict), camera, seed, end_by=end_by)
            self.trained_by = None
        if not (self.folder / LOCALISER_FILE).is_file():
            raise CacheError(f"{self.folder}: localiser training ended without writing {LOCALISER_FILE}")
        return self.folder

    def stop(self) -> None:
        """Terminate an unfinished training process (nothing is written; a rerun trains it again)."""
        if self._process is not None and self._process.is_alive():
            self._process.terminate()
            self._process.join()
        if self._process is not None:
            self._release()
        self._process = None
        self.trained_by = None

    def _release(self) -> None:
        self._lock.unlink(missing_ok=True)


def _claim_lock(lock: Path) -> int | None:
    """Take `lock` for this process (None), or the pid of the live process that holds it."""
    lock.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                owner = int(lock.read_text().strip() or 0)
            except (OSError, ValueError):
                owner = 0
            if owner and _pid_alive(owner):
                return owner
            lock.unlink(missing_ok=True)  # stale: its owner died without releasing it
            continue
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        return None
    raise CacheError(f"{lock}: could not claim the localiser lock (another run keeps replacing it)")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # alive, owned by another user
    return True


def _localiser_worker(dataset_dir: str, model_dict: dict, camera: str, seed: int, end_by: float | None) -> None:
    import torch  # in the child: one thread, so the WAM keeps the other cores

    torch.set_num_threads(1)
    ensure_localiser(Path(dataset_dir), MecoConfig.from_dict(model_dict), camera, seed, quiet=True, end_by=end_by)


CAMERA_MOVED_M = 1e-3
"""Episodes whose first camera poses differ by more than this (m, or rad of rotation) have a moving camera."""


def camera_moves(dataset_dir: Path, camera: str, max_episodes: int = 50) -> bool:
    """Whether the camera's recorded pose differs between the first `max_episodes` episodes (False when none record
    it, e.g. converted LeRobot data)."""
    poses = []
    for path in list_episodes(dataset_dir)[:max_episodes]:
        try:
            poses.append(read_episode(path, ("extrinsics",), camera, steps=slice(0, 1))["extrinsics"][0])
        except DatasetError:
            return False
    if len(poses) < 2:
        return False
    poses = np.asarray(poses, dtype=np.float64)
    return bool(np.abs(poses[:, :3, :] - poses[0, :3, :]).max() > CAMERA_MOVED_M)


def resolve_localiser_frame(model_cfg: MecoConfig, dataset_dir: Path, camera: str) -> MecoConfig:
    """`model_cfg` with ``localiser.frame='auto'`` replaced by ``image`` or ``world`` (`camera_moves`)."""
    if model_cfg.localiser.frame != "auto":
        return model_cfg
    frame = "image" if camera_moves(dataset_dir, camera) else "world"
    return dataclasses.replace(model_cfg, localiser=dataclasses.replace(model_cfg.localiser, frame=frame))


LATER_LOCALISER_FIELDS = {"frame": "world", "augment": False, "peak_window": 0, "cube_keypoints": False,
                          "relit_copies": 0, "global_context": False, "start_share": 0.0, "hard_share": 0.0,
                          "ema_decay": 0.0, "map_loss": 0.0}
"""Localiser config fields added after cached localisers were first named, with their defaults."""


def localiser_dir(dataset_dir: Path, model_cfg: MecoConfig, seed: int) -> Path:
    """Where the dataset's cube localiser for this localiser config and seed lives."""
    cfg = {k: v for k, v in model_cfg.to_dict()["localiser"].items() if k not in ("train_beside_wam", "position_noise_m")}
    for name, default in LATER_LOCALISER_FIELDS.items():  # at its default a later field keeps the older name
        if cfg.get(name) == default:
            del cfg[name]
    ident = json.dumps({"localiser": cfg, "seed": seed}, sort_keys=True)
    return Path(dataset_dir) / CACHE_DIR / f"localiser-{hashlib.sha256(ident.encode()).hexdigest()[:12]}"


def ensure_localiser(dataset_dir: Path, model_cfg: MecoConfig, camera: str, seed: int, quiet: bool = False,
                     end_by: float | None = None) -> Path:
    """Train and save the dataset's cube localiser unless it exists; returns its folder. `end_by`: as for
    `train_localiser` (the folder's name does not depend on it; its log records the budget).

    Raises:
        CacheError: some episode has no ``obs/environment_state`` (the localiser's targets).
    """
    folder = localiser_dir(dataset_dir, model_cfg, seed)
    if (folder / LOCALISER_FILE).is_file():
        return folder
    episodes = list_episodes(dataset_dir)
    if not episodes:
        raise CacheError(f"{dataset_dir}: no episodes to train the localiser on")
    train_files, held_files = split_paths(episodes, seed)
    stride = model_cfg.localiser.frame_stride
    started = time.perf_counter()
    try:
        reference = reference_pose(train_files, camera) if model_cfg.localiser.frame == "camera" else None
        frame = model_cfg.localiser.frame
        train = load_localiser_frames(train_files, camera, stride, reference, frame)
        held = load_localiser_frames(held_files, camera, stride, reference, frame)
        loaded = time.perf_counter()
        if model_cfg.localiser.relit_copies:
            train = joined(train, relit_localiser_frames(train_files, camera, stride, model_cfg.localiser.relit_copies,
                                                         seed, quiet=quiet))
    except DatasetError as exc:
        raise CacheError(f"{dataset_dir}: the localiser (localiser.enabled) trains on obs/environment_state (and "
                         f"the camera calibration in the camera and image frames): {exc}; re-collect with `python -m "
                         "meco_envs.collect` or set localiser.enabled to false") from exc
    prepared = time.perf_counter()
    net, log = train_localiser(train, held, model_cfg.localiser, seed, quiet=quiet, reference=reference,
                               end_by=end_by)
    log.update(load_s=loaded - started, relight_s=prepared - loaded)
    if not quiet and log["held_out_mm"]:
        print(summary_line(log))
    tmp = folder.with_name(folder.name + ".tmp")
    save_localiser(net, tmp / LOCALISER_FILE)
    write_log(tmp, log)
    tmp.replace(folder)
    return folder
