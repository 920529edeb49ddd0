"""Convert between our episode folders and LeRobot v3 datasets, with the `lerobot-dataset` package.

    python -m meco_envs.export_lerobot --dataset data/MecoStackCubes-v0 --out data/lerobot/stack
    python -m meco_envs.export_lerobot --from-lerobot data/lerobot/stack --out data/stack-from-lerobot

Both directions go through the package's own writer (`LeRobotDataset.create`, `add_frame`,
`save_episode`, `finalize`) and reader (`LeRobotDataset(repo_id, root=...)`); nothing here
writes the v3 layout by hand. Feature mapping, one LeRobot frame per control step:

    ours                           LeRobot v3
    obs/pixels/<cam>  (T,H,W,3)    observation.images.<cam>     image (PNG) or video, (H, W, 3)
    obs/agent_pos     (T,7)        observation.state            float32 (7,) joints rad, width m
    obs/environment_state (T,24)   observation.environment_state  float32 (24,), where stored
    action            (T,7)        action                       float32 (7,)
    attrs task                     task (every frame)
    attrs control_hz               fps

Depth, camera parameters, ``action_executed`` and ``info/*`` have no LeRobot counterpart and are
not exported; the reverse writes episodes with ``with_depth=False``, zero ``info/*`` and
``seed`` = -1. The optional extra is ``pip install -e ".[lerobot]"``.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import shutil
import sys
import types
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from meco_envs.dataset import (
    EpisodeBuffer,
    episode_filename,
    episode_info,
    list_episodes,
    open_episode,
    read_arrays,
    write_bytes_atomic,
)
from meco_envs.errors import DatasetError, MecoEnvError

PROG = "python -m meco_envs.export_lerobot"
INFO_FILE = Path("meta") / "info.json"
IMAGE_PREFIX = "observation.images."
STATE_KEY, ENV_STATE_KEY, ACTION_KEY = "observation.state", "observation.environment_state", "action"
ROBOT_TYPE = "arx_r5"
STATE_NAMES = ["joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "gripper_width_m"]


class ExtraNotInstalled(MecoEnvError, ImportError):
    """The optional ``lerobot`` extra (package `lerobot-dataset`) is not installed."""


class ExportError(MecoEnvError):
    """A conversion cannot start or complete (output folder in the way, inconsistent episodes)."""


def is_lerobot_dataset(path: str | Path) -> bool:
    """Whether `path` is a LeRobot dataset folder (it has ``meta/info.json``)."""
    return (Path(path) / INFO_FILE).is_file()


# ------------------------------------------------------------------------------------------ the package
def _torchvision_standin() -> types.ModuleType:
    """A module with the one torchvision call `ledataset` makes on image datasets, `transforms.ToTensor`.

    `ledataset` imports torchvision at module level but reads images only through ``ToTensor``
    (PIL -> float (C, H, W) in [0, 1]). PyPI's torchvision is a CUDA build that fails to import beside a
    CPU torch, so without a matching torchvision this stand-in is used for that import only.
    """
    import torch

    def to_tensor():
        def convert(image) -> torch.Tensor:
            arr = np.asarray(image)
            arr = arr[..., None] if arr.ndim == 2 else arr
            return torch.from_numpy(np.ascontiguousarray(arr.transpose(2, 0, 1))).float().div(255.0)
        return convert

    def no_video(*_args, **_kwargs):
        raise ExtraNotInstalled("decoding LeRobot videos needs torchvision (or torchcodec) built for your torch; "
                                "install it, or export with images (the default)")

    tv = types.ModuleType("torchvision")
    tv.transforms = types.SimpleNamespace(ToTensor=to_tensor)
    tv.set_video_backend = no_video
    tv.io = types.SimpleNamespace(VideoReader=no_video)
    return tv


def _torchvision_usable() -> bool:
    try:
        import torchvision  # noqa: F401
    except (ImportError, OSError, RuntimeError):  # absent, or a build for another torch (RuntimeError)
        for name in [m for m in sys.modules if m == "torchvision" or m.startswith("torchvision.")]:
            del sys.modules[name]
        return False
    return True


def lerobot_dataset_class() -> type:
    """`ledataset`'s `LeRobotDataset`; raises `ExtraNotInstalled` naming the install command."""
    stand_in = not _torchvision_usable()
    try:
        import datasets  # before the stand-in: `datasets` probes for a real torchvision

        datasets.disable_progress_bars()  # its per-episode "Map" bars; ours counts episodes

        if stand_in:
            sys.modules["torchvision"] = _torchvision_standin()
        from ledataset.datasets.lerobot_dataset import LeRobotDataset
    except ImportError as e:
        raise ExtraNotInstalled(f"LeRobot interop needs the optional extra: pip install -e \".[lerobot]\" "
                                f"(package lerobot-dataset; import failed: {e})") from e
    finally:
        if stand_in:  # the stand-in serves ledataset's import only, never another importer
            sys.modules.pop("torchvision", None)
    return LeRobotDataset


# ------------------------------------------------------------------------------------------ ours -> LeRobot
def _episode_arrays(path: Path, cameras: Sequence[str]) -> dict[str, Any]:
    with open_episode(path) as f:
        keys = ["obs/agent_pos", "action", *(f"obs/pixels/{c}" for c in cameras)]
        if "obs/environment_state" in f:
            keys.append("obs/environment_state")
        out: dict[str, Any] = read_arrays(f, path, keys)
        out["task"], out["fps"] = str(f.attrs["task"]), float(f.attrs["control_hz"])
    return out


def _features(first: dict[str, Any], cameras: Sequence[str], video: bool) -> dict[str, dict]:
    feats = {f"{IMAGE_PREFIX}{c}": {"dtype": "video" if video else "image",
                                    "shape": tuple(first[f"obs/pixels/{c}"].shape[1:]),
                                    "names": ["height", "width", "channels"]} for c in cameras}
    feats[STATE_KEY] = {"dtype": "float32", "shape": (7,), "names": STATE_NAMES}
    if "obs/environment_state" in first:
        width = first["obs/environment_state"].shape[1]
        feats[ENV_STATE_KEY] = {"dtype": "float32", "shape": (width,), "names": None}
    feats[ACTION_KEY] = {"dtype": "float32", "shape": (7,), "names": STATE_NAMES}
    return feats


def _prepare_out(out: Path) -> None:
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ExportError(f"--out {out} already exists and is not an empty folder; choose another or remove it")
    if out.is_dir():
        out.rmdir()  # the writer creates the folder itself and refuses an existing one
    out.parent.mkdir(parents=True, exist_ok=True)


def export_to_lerobot(dataset: str | Path, out: str | Path, repo_id: str | None = None,
                      video: bool = False, quiet: bool = False) -> Path:
    """Write our episode folder `dataset` as a LeRobot v3 dataset at `out`.

    Args:
        dataset: Folder of ``episode_XXXXXX.h5`` files.
        out: New dataset folder (must not exist, or be empty).
        repo_id: LeRobot repo id stored in the metadata (default ``local/<out name>``).
        video: Store camera frames as video (PyAV) instead of PNG images. Video is lossy.
        quiet: No progress bar.

    Returns:
        `out`.

    Raises:
        DatasetError: `dataset` is missing or holds no episodes.
        ExportError: `out` is in the way, or the episodes disagree on fps, cameras or state layout.
        ExtraNotInstalled: The ``lerobot`` extra is missing.
    """
    from tqdm import tqdm

    paths = list_episodes(dataset)
    if not paths:
        raise DatasetError(f"--dataset {dataset}: no episode_*.h5 files")
    out = Path(out)
    _prepare_out(out)
    LeRobotDataset = lerobot_dataset_class()
    cameras = episode_info(paths[0]).cameras
    first = _episode_arrays(paths[0], cameras)
    features = _features(first, cameras, video)
    lr = LeRobotDataset.create(repo_id=repo_id or f"local/{out.name}", fps=_fps(first["fps"], paths[0]),
                               features=features, root=out, robot_type=ROBOT_TYPE, use_videos=video)
    for path in tqdm(paths, desc="export to LeRobot", unit="ep", disable=quiet):
        ep = first if path == paths[0] else _episode_arrays(path, cameras)
        if _fps(ep["fps"], path) != lr.fps or (ENV_STATE_KEY in features) != ("obs/environment_state" in ep):
            raise ExportError(f"{path.name}: fps or environment_state differ from {paths[0].name}; "
                              "export the two kinds into separate datasets")
        for t in range(ep["action"].shape[0]):
            frame = {f"{IMAGE_PREFIX}{c}": ep[f"obs/pixels/{c}"][t] for c in cameras}
            frame[STATE_KEY], frame[ACTION_KEY] = ep["obs/agent_pos"][t], ep["action"][t]
            if ENV_STATE_KEY in features:
                frame[ENV_STATE_KEY] = ep["obs/environment_state"][t]
            lr.add_frame({**frame, "task": ep["task"]})
        lr.save_episode()
    lr.finalize()
    _remove_empty_dirs(out / "images")  # the writer's per-frame PNG staging folders, empty once embedded
    return out


def _remove_empty_dirs(folder: Path) -> None:
    if folder.is_dir() and not any(p.is_file() for p in folder.rglob("*")):
        shutil.rmtree(folder)


def _fps(control_hz: float, path: Path) -> int:
    if control_hz <= 0 or abs(control_hz - round(control_hz)) > 1e-6:
        raise ExportError(f"{path.name}: control_hz {control_hz} is not a positive whole number (LeRobot's fps is an int)")
    return int(round(control_hz))


# ------------------------------------------------------------------------------------------ LeRobot -> ours
def _image_hwc_uint8(value) -> np.ndarray:
    """A LeRobot image tensor, float (C, H, W) in [0, 1], as uint8 (H, W, C)."""
    arr = value.numpy() if hasattr(value, "numpy") else np.asarray(value)
    return np.clip(np.rint(arr.transpose(1, 2, 0) * 255.0), 0, 255).astype(np.uint8)


def import_from_lerobot(src: str | Path, out: str | Path, quiet: bool = False) -> Path:
    """Convert the LeRobot v3 dataset at `src` into our episode folder `out` (no depth).

    Cameras ``observation.images.<cam>`` become ``obs/pixels/<cam>``; ``observation.state``,
    ``observation.environment_state`` (if present) and ``action`` map as in the module table.
    Every episode takes the task of its first frame. Writes ``summary.json`` last.

    Raises:
        DatasetError: `src` is not a LeRobot dataset, or lacks observation.state or action.
        ExportError: `out` is in the way.
        ExtraNotInstalled: The ``lerobot`` extra is missing.
    """
    from tqdm import tqdm

    src, out = Path(src), Path(out)
    if not is_lerobot_dataset(src):
        raise DatasetError(f"--from-lerobot {src}: not a LeRobot dataset (no {INFO_FILE})")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ExportError(f"--out {out} already exists and is not an empty folder; choose another or remove it")
    LeRobotDataset = lerobot_dataset_class()
    lr = LeRobotDataset(f"local/{src.name}", root=src)
    missing = [k for k in (STATE_KEY, ACTION_KEY) if k not in lr.features]
    if missing:
        raise DatasetError(f"{src}: LeRobot dataset has no {missing} (features: {sorted(lr.features)})")
    if lr.meta.video_keys and not (_torchvision_usable() or importlib.util.find_spec("torchcodec")):
        raise ExtraNotInstalled(f"{src} stores video ({lr.meta.video_keys}); decoding it needs torchvision or "
                                "torchcodec built for your torch")
    cameras = [k[len(IMAGE_PREFIX):] for k in lr.meta.camera_keys if k.startswith(IMAGE_PREFIX)]
    has_env = ENV_STATE_KEY in lr.features
    out.mkdir(parents=True, exist_ok=True)
    starts = _episode_bounds(lr)
    for e, (lo, hi) in enumerate(tqdm(starts, desc="import from LeRobot", unit="ep", disable=quiet)):
        buf, task = EpisodeBuffer(cameras=cameras, with_depth=False), None
        for i in range(lo, hi):
            item = lr[i]
            task = item["task"] if task is None else task
            obs = {"agent_pos": item[STATE_KEY].numpy(),
                   "pixels": {c: _image_hwc_uint8(item[IMAGE_PREFIX + c]) for c in cameras}}
            if has_env:
                obs["environment_state"] = item[ENV_STATE_KEY].numpy()
            buf.add(obs, item[ACTION_KEY].numpy(), {"progress": 0.0, "is_success": False, "corrections": 0})
        buf.write(out / episode_filename(e), {"task": task, "episode_index": e, "env_id": "", "seed": -1,
                                               "success": False, "control_hz": float(lr.fps), "noise": 0.0})
    summary = {"converted_from": str(src), "source_total_episodes": lr.meta.total_episodes,
               "source_total_frames": lr.meta.total_frames, "episodes": len(starts), "fps": lr.fps,
               "cameras": cameras, "depth": False}
    write_bytes_atomic(json.dumps(summary, indent=2).encode(), out / "summary.json")
    return out


def _episode_bounds(lr) -> list[tuple[int, int]]:
    """(first, end) global frame index of every episode, from the dataset's episode metadata."""
    eps = lr.meta.episodes
    return [(int(a), int(b)) for a, b in zip(eps["dataset_from_index"], eps["dataset_to_index"])]


def converted_folder(src: str | Path) -> Path:
    """Where `meco_policy` keeps the episode-format copy of LeRobot dataset `src`."""
    return Path(src) / ".meco_episodes"


def ensure_converted(src: str | Path, quiet: bool = False) -> Path:
    """The episode-format copy of LeRobot dataset `src`, converted once (again when the source changed).

    The copy is built under a temp name and renamed, so a killed conversion leaves no half copy.
    """
    src = Path(src)
    dst = converted_folder(src)
    info = json.loads((src / INFO_FILE).read_text())
    summary_path = dst / "summary.json"
    if summary_path.is_file():
        s = json.loads(summary_path.read_text())
        if (s.get("source_total_episodes"), s.get("source_total_frames")) == (info.get("total_episodes"),
                                                                            info.get("total_frames")):
            return dst
        shutil.rmtree(dst)  # our own copy, stale
    tmp = dst.with_name(dst.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    if not quiet:
        print(f"converting LeRobot dataset {src} into {dst}")
    import_from_lerobot(src, tmp, quiet=quiet)
    tmp.replace(dst)
    return dst


# ------------------------------------------------------------------------------------------ command line
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--dataset", help="our episode folder to export to LeRobot v3")
    src.add_argument("--from-lerobot", dest="from_lerobot", help="LeRobot v3 dataset folder to convert to ours")
    p.add_argument("--out", required=True, help="new output folder (must not exist or be empty)")
    p.add_argument("--repo-id", default=None, help="LeRobot repo id in the metadata (default local/<out name>)")
    p.add_argument("--video", action="store_true", help="export camera frames as video (lossy) instead of PNG")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> None:
    """Command-line entry point: errors are one line, ``prog: error: ...``, exit 2."""
    a = build_parser().parse_args(argv)
    try:
        if a.dataset is not None:
            out = export_to_lerobot(a.dataset, a.out, repo_id=a.repo_id, video=a.video, quiet=a.quiet)
        else:
            out = import_from_lerobot(a.from_lerobot, a.out, quiet=a.quiet)
    except MecoEnvError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        sys.exit(2)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
