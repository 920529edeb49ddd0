"""Demonstration datasets: one compressed, chunked HDF5 file per episode.

Layout of ``<root>/episode_XXXXXX.h5`` (T control steps, see docs/CONTRACTS.md)::

    /obs/pixels/<cam>          uint8   (T, H, W, 3)   lzf, chunks of 4 frames
    /obs/depth/<cam>           float32 (T, H, W)      metres, shuffle + lzf
    /obs/agent_pos             float32 (T, 7)         six joints (rad) + gripper width (m)
    /obs/environment_state     float32 (T, 24)        privileged cube state (see below)
    /action                    float32 (T, 7)         label: the clean expert action for observation t
    /action_executed           float32 (T, 7)         the action actually executed (DART noise added)
    /camera/<cam>/intrinsics   float64 (3, 3)
    /camera/<cam>/extrinsics   float64 (T, 4, 4)      camera-to-world, OpenCV axes
    /info/progress             float32 (T,)
    /info/is_success           bool    (T,)
    /info/corrections          int32   (T,)
    (every dataset chunked with a Fletcher-32 checksum)
    attrs: task, episode_index, env_id, seed, success, control_hz, noise, stack_order

``obs/environment_state`` holds, for cube 0, 1, 2 in turn, x, y, z (m, world =
arm base frame), qw, qx, qy, qz and the edge length (m):
`meco_envs.observations.ENV_STATE_LAYOUT`, LeRobot's ``observation.environment_state``.
``action`` and ``action_executed`` differ only for recovery data (``noise`` > 0):
the perturbed action was executed, the clean one is the label. Files written
before these keys existed lack them; readers that need them raise `DatasetError`.

HDF5 rather than zarr: h5py is already a dependency, one file per episode makes
atomic writes a single `os.replace`, and lzf decompresses fast enough that a
CPU data loader reading 33-frame windows is not the bottleneck.
Files are built in memory, written under a hidden ``.part`` name and renamed
when complete, so a killed writer never leaves a half episode under an
``episode_*.h5`` name, and a full disk is a plain ``OSError`` (ENOSPC). A
truncated or corrupt episode file raises `DatasetError` naming it.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, NamedTuple, Sequence

import h5py
import numpy as np

from meco_envs.errors import DatasetError

EPISODE_GLOB = "episode_*.h5"
_EPISODE_RE = re.compile(r"^episode_(\d{6})\.h5$")
FRAME_CHUNK = 4
"""Frames per HDF5 chunk of the image and depth datasets (small, so sparse frame reads stay cheap)."""


def episode_filename(index: int) -> str:
    """File name of episode `index` (``episode_000042.h5``)."""
    if index < 0 or index > 999_999:
        raise DatasetError(f"episode index must be in [0, 999999], got {index}")
    return f"episode_{index:06d}.h5"


def list_episodes(root: str | os.PathLike) -> list[Path]:
    """Complete episode files under `root`, sorted by index."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"dataset folder {root} does not exist")
    return sorted(p for p in root.iterdir() if _EPISODE_RE.match(p.name))


@dataclass
class EpisodeBuffer:
    """Accumulates one episode step by step, then writes it atomically.

    Args:
        cameras: Camera names whose images (and optionally depth) are stored.
        with_depth: Whether observations carry ``depth`` and ``camera`` entries.
    """

    cameras: Sequence[str]
    with_depth: bool = True
    _steps: list[dict[str, Any]] = field(default_factory=list, repr=False)

    def __len__(self) -> int:
        return len(self._steps)

    def add(self, obs: Mapping[str, Any], action: np.ndarray, info: Mapping[str, Any],
            executed: np.ndarray | None = None) -> None:
        """Record observation `obs`, the label `action`, the `info` it came with and the `executed` action.

        `executed` defaults to `action` (no recovery noise). ``environment_state`` is
        stored when `obs` carries it.
        """
        step = {
            "agent_pos": np.asarray(obs["agent_pos"], dtype=np.float32),
            "action": np.asarray(action, dtype=np.float32),
            "action_executed": np.asarray(action if executed is None else executed, dtype=np.float32),
            "progress": float(info["progress"]),
            "is_success": bool(info["is_success"]),
            "corrections": int(info["corrections"]),
        }
        if "environment_state" in obs:
            step["environment_state"] = np.asarray(obs["environment_state"], dtype=np.float32)
        for cam in self.cameras:
            step[f"pixels/{cam}"] = np.asarray(obs["pixels"][cam], dtype=np.uint8)
            if self.with_depth:
                step[f"depth/{cam}"] = np.asarray(obs["depth"][cam], dtype=np.float32)
                step[f"intr/{cam}"] = np.asarray(obs["camera"][cam]["intrinsics"])
                step[f"extr/{cam}"] = np.asarray(obs["camera"][cam]["extrinsics"])
        self._steps.append(step)

    def _stack(self, key: str) -> np.ndarray:
        return np.stack([s[key] for s in self._steps])

    def to_bytes(self, attrs: Mapping[str, Any]) -> bytes:
        """The episode as the bytes of a complete HDF5 file, built in memory.

        HDF5 never touches the disk here: a write error on a real file (a full
        disk) leaves HDF5's metadata cache unflushable and ``File.close`` then
        segfaults (h5py 3.16 / HDF5 2.0), so files go to disk as bytes via
        `write_bytes_atomic` instead.

        Args:
            attrs: File attributes: task, episode_index, env_id, seed, success, control_hz.
        """
        if not self._steps:
            raise DatasetError("cannot write an empty episode")
        with h5py.File.in_memory() as f:
            self._write_arrays(f)
            for key, value in attrs.items():
                f.attrs[key] = value
            f.flush()
            return f.id.get_file_image()

    def write(self, path: str | os.PathLike, attrs: Mapping[str, Any]) -> Path:
        """Write the episode to `path` atomically (in-memory file, then `write_bytes_atomic`).

        Args:
            path: Final file path (``.../episode_XXXXXX.h5``).
            attrs: File attributes: task, episode_index, env_id, seed, success, control_hz.

        Returns:
            The final path.

        Raises:
            OSError: The bytes could not be written (e.g. ENOSPC); nothing is left at `path`'s temp name.
        """
        return write_bytes_atomic(self.to_bytes(attrs), path)

    def _write_arrays(self, f: h5py.File) -> None:
        # Every dataset carries a Fletcher-32 checksum per chunk, so a flipped byte is an error on read,
        # not a silently wrong number.
        n = len(self._steps)
        chunk = min(FRAME_CHUNK, n)

        def put(name: str, data: np.ndarray, **kw) -> None:
            f.create_dataset(name, data=data, fletcher32=True, **kw)

        for cam in self.cameras:
            px = self._stack(f"pixels/{cam}")
            put(f"obs/pixels/{cam}", px, chunks=(chunk, *px.shape[1:]), compression="lzf")
            if self.with_depth:
                dp = self._stack(f"depth/{cam}")
                put(f"obs/depth/{cam}", dp, chunks=(chunk, *dp.shape[1:]), compression="lzf", shuffle=True)
                put(f"camera/{cam}/intrinsics", self._steps[0][f"intr/{cam}"])
                put(f"camera/{cam}/extrinsics", self._stack(f"extr/{cam}"))
        put("obs/agent_pos", self._stack("agent_pos"))
        if all("environment_state" in st for st in self._steps):
            put("obs/environment_state", self._stack("environment_state"))
        put("action", self._stack("action"))
        put("action_executed", self._stack("action_executed"))
        put("info/progress", self._stack("progress").astype(np.float32))
        put("info/is_success", self._stack("is_success").astype(bool))
        put("info/corrections", self._stack("corrections").astype(np.int32))


PART_SUFFIX = ".part"
"""Suffix of the hidden temp files `write_bytes_atomic` writes before the rename."""


def write_bytes_atomic(data: bytes, path: str | os.PathLike) -> Path:
    """Write `data` to `path` via a hidden ``.<name>.<pid>.part`` file, fsync and `os.replace`.

    Plain `os` calls only, so a full disk is an ordinary `OSError` (ENOSPC) and
    the temp file is removed before it propagates.

    Returns:
        The final path.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}{PART_SUFFIX}")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def set_episode_index(image: bytes, index: int) -> bytes:
    """`image` (the bytes of an episode file) with its ``episode_index`` attribute set to `index`."""
    with h5py.File.in_memory(image) as f:
        f.attrs["episode_index"] = int(index)
        f.flush()
        return f.id.get_file_image()


def open_episode(path: str | os.PathLike) -> h5py.File:
    """Open episode file `path` read-only; a truncated or corrupt file raises `DatasetError` naming it."""
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(f"episode file {path} is unreadable (truncated or corrupt: {e}); "
                           "delete it or re-collect") from e


def read_arrays(f: h5py.File, path: str | os.PathLike, keys: Sequence[str]) -> dict[str, np.ndarray]:
    """Read datasets `keys` of open episode file `f` (at `path`) in full.

    Raises:
        DatasetError: A key is missing, or its bytes do not decode (corruption), naming `path`.
    """
    return {key: _read_dataset(f, path, key) for key in keys}


def _read_dataset(f: h5py.File, path: str | os.PathLike, key: str, index: slice | tuple = ()) -> np.ndarray:
    """``f[key][index]``; a missing key or undecodable bytes raise `DatasetError` naming `path`."""
    if key not in f:
        raise DatasetError(f"episode file {path} has no dataset {key!r}")
    try:
        if isinstance(index, slice) and index.step is not None and index.step > 1:
            # h5py's strided selection of chunked data runs ~10x slower than a contiguous read
            return f[key][index.start:index.stop][::index.step]
        return f[key][index]
    except OSError as e:
        raise DatasetError(f"episode file {path}: dataset {key!r} is corrupt ({e}); delete it or re-collect") from e


def require_environment_state(f: h5py.File, path: str | os.PathLike) -> None:
    """Raise `DatasetError` if episode file `f` (at `path`) has no ``obs/environment_state``."""
    if "obs/environment_state" not in f:
        raise DatasetError(
            f"{Path(path).name} has no obs/environment_state (recorded before the privileged state was "
            "stored); re-collect it with `python -m meco_envs.collect`")


_FIELD_KEYS: Mapping[str, str] = {
    "pixels": "obs/pixels/{camera}",
    "depth": "obs/depth/{camera}",
    "intrinsics": "camera/{camera}/intrinsics",
    "extrinsics": "camera/{camera}/extrinsics",
    "agent_pos": "obs/agent_pos",
    "environment_state": "obs/environment_state",
    "action": "action",
    "action_executed": "action_executed",
    "progress": "info/progress",
    "is_success": "info/is_success",
    "corrections": "info/corrections",
}
"""Field name (as `EpisodeDataset` names it) -> dataset path inside an episode file."""
_PER_EPISODE_FIELDS = frozenset({"intrinsics"})
"""Fields with no time axis (`read_episode` does not slice them)."""


class EpisodeInfo(NamedTuple):
    """What an episode file holds, read without its arrays.

    Attributes:
        length: Control steps T.
        cameras: Cameras with images.
        depth_cameras: Cameras with depth.
        attrs: The file's attributes (task, episode_index, env_id, seed, ...), as Python values.
    """

    length: int
    cameras: tuple[str, ...]
    depth_cameras: tuple[str, ...]
    attrs: dict[str, Any]


def recorded_expert_version(attrs) -> int | None:
    """The `meco_envs.expert.EXPERT_VERSION` an episode's attributes record: 1 for a collection from before
    versions were recorded, None for an episode no scripted expert made (seed -1: recorded on the arm, or
    converted from a LeRobot dataset)."""
    if int(attrs.get("seed", 0)) < 0:
        return None
    return int(attrs.get("expert_version", 1))


def episode_info(path: str | os.PathLike) -> EpisodeInfo:
    """Length, cameras and attributes of episode file `path`.

    Raises:
        DatasetError: The file is unreadable or has no ``action``.
    """
    with open_episode(path) as f:
        if "action" not in f:
            raise DatasetError(f"episode file {path} has no dataset 'action'")
        attrs = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in f.attrs.items()}
        return EpisodeInfo(int(f["action"].shape[0]), tuple(f["obs/pixels"]) if "obs/pixels" in f else (),
                           tuple(f["obs/depth"]) if "obs/depth" in f else (), attrs)


def read_episode(
    path: str | os.PathLike,
    fields: Sequence[str],
    camera: str = "front",
    steps: slice = slice(None),
    optional: Sequence[str] = (),
) -> dict[str, np.ndarray]:
    """Arrays of episode file `path`, by field name (see `_FIELD_KEYS`), at control steps `steps`.

    Args:
        path: The episode file.
        fields: Fields to read; a missing one raises.
        camera: The camera of the per-camera fields (pixels, depth, intrinsics, extrinsics).
        steps: Which steps of the per-step fields to read (e.g. ``slice(None, None, 5)``: every fifth).
        optional: Fields to read when the file has them, left out of the result when it does not.

    Raises:
        DatasetError: Unknown field name, missing field, or an unreadable file, naming `path`.
    """
    unknown = [name for name in (*fields, *optional) if name not in _FIELD_KEYS]
    if unknown:
        raise DatasetError(f"fields: unknown {unknown}; expected some of {sorted(_FIELD_KEYS)}")
    out = {}
    with open_episode(path) as f:
        for name in (*fields, *optional):
            key = _FIELD_KEYS[name].format(camera=camera)
            if name in fields or key in f:
                out[name] = _read_dataset(f, path, key, () if name in _PER_EPISODE_FIELDS else steps)
    return out


class LowDimEpisode(NamedTuple):
    """The per-step arrays of one episode, without images.

    Attributes:
        agent_pos: (T, 7) joints (rad) and gripper width (m).
        environment_state: (T, 24) privileged cube state.
        action: (T, 7) label actions.
        task: The episode's instruction.
        seed: The env reset seed it was recorded with.
    """

    agent_pos: np.ndarray
    environment_state: np.ndarray
    action: np.ndarray
    task: str
    seed: int


def load_low_dim(root: str | os.PathLike, limit: int | None = None) -> list[LowDimEpisode]:
    """The low-dimensional arrays of the first `limit` episodes under `root` (all by default).

    Raises:
        DatasetError: No episodes, or an episode without ``obs/environment_state``.
    """
    paths = list_episodes(root)[:limit]
    if not paths:
        raise DatasetError(f"no episodes found under {root}")
    out = []
    for path in paths:
        with open_episode(path) as f:
            require_environment_state(f, path)
            a = read_arrays(f, path, ("obs/agent_pos", "obs/environment_state", "action"))
            out.append(LowDimEpisode(a["obs/agent_pos"], a["obs/environment_state"], a["action"],
                                     str(f.attrs["task"]), int(f.attrs["seed"])))
    return out


@dataclass(frozen=True)
class _EpisodeIndex:
    path: Path
    length: int
    task: str
    episode_index: int


class EpisodeDataset:
    """Serves fixed-length windows from a folder of episode files.

    Window ``i`` starts at some step t of some episode and covers steps
    t .. t+window-1; steps past the episode's end repeat its last step, and
    the ``valid`` mask marks which steps are real.

    Args:
        root: Dataset folder holding ``episode_XXXXXX.h5`` files.
        window: Steps per window (33 for the policy: 1 context + 32 future).
        cameras: Cameras to load. With one camera, image arrays have no camera
            axis; with several, the camera axis follows the time axis.
        load_depth: Whether to return ``depth``, ``intrinsics`` and ``extrinsics``.
        episodes: Optional subset of episode indices (for train/validation splits).
        cache_images: Keep each episode's decoded images (and depth) in memory
            after its first read: about 28 kB per 96x96 frame, plus 37 kB with
            depth. Off by default; the small per-step arrays are always cached.
        image_offsets: Optional window offsets (e.g. ``(0, 8, 16, 24, 32)``) at
            which images, depth and extrinsics are returned; their time axis then
            has ``len(image_offsets)`` entries instead of `window`. Reading fewer
            frames is the main lever on loader speed.
        load_environment_state: Also return ``environment_state`` (window, 24);
            a file recorded without it raises `DatasetError` naming the file.

    Items are dicts of numpy arrays: ``pixels`` (window, H, W, 3) uint8, ``depth``
    (window, H, W) float32 in m, ``intrinsics`` (3, 3), ``extrinsics`` (window, 4, 4)
    camera-to-world, ``agent_pos`` and ``action`` (window, 7) float32,
    ``progress`` (window,), ``valid`` (window,) bool, ``task`` str, ``episode_index`` int.
    With `image_offsets`, the image arrays and ``extrinsics`` hold only those steps.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        window: int = 33,
        cameras: Sequence[str] = ("front",),
        load_depth: bool = True,
        episodes: Sequence[int] | None = None,
        cache_images: bool = False,
        image_offsets: Sequence[int] | None = None,
        load_environment_state: bool = False,
    ) -> None:
        if window < 1:
            raise DatasetError(f"window must be >= 1, got {window}")
        offsets = np.arange(window) if image_offsets is None else np.asarray(image_offsets, dtype=int)
        if offsets.ndim != 1 or offsets.size == 0 or offsets.min() < 0 or offsets.max() >= window:
            raise DatasetError(f"image_offsets must be non-empty offsets in [0, {window}), got {image_offsets}")
        self.image_offsets = offsets
        if not cameras:
            raise DatasetError("cameras must name at least one camera")
        self.root = Path(root)
        self.window = int(window)
        self.cameras = tuple(cameras)
        self.load_depth = bool(load_depth)
        self.load_environment_state = bool(load_environment_state)
        self._episodes = self._index(list_episodes(self.root), episodes)
        if not self._episodes:
            raise DatasetError(f"no episodes found under {self.root}")
        lengths = np.array([e.length for e in self._episodes])
        self._starts = np.concatenate([[0], np.cumsum(lengths)])
        self._files: dict[int, h5py.File] = {}
        self._pid = os.getpid()
        self.cache_images = bool(cache_images)
        self._image_cache: dict[tuple[int, str], np.ndarray] = {}
        self._small = [self._read_small(e.path) for e in self._episodes]

    def _index(self, paths: list[Path], subset: Sequence[int] | None) -> list[_EpisodeIndex]:
        wanted = None if subset is None else set(int(i) for i in subset)
        out = []
        for path in paths:
            with open_episode(path) as f:
                idx = int(f.attrs["episode_index"])
                if wanted is not None and idx not in wanted:
                    continue
                for cam in self.cameras:
                    if f"obs/pixels/{cam}" not in f:
                        raise DatasetError(f"{path.name} has no camera {cam!r}")
                    if self.load_depth and f"obs/depth/{cam}" not in f:
                        raise DatasetError(f"{path.name} has no depth for camera {cam!r}")
                if self.load_environment_state:
                    require_environment_state(f, path)
                out.append(_EpisodeIndex(path, int(f["action"].shape[0]), str(f.attrs["task"]), idx))
        return out

    def _read_small(self, path: Path) -> dict[str, np.ndarray]:
        """The per-step arrays that are cheap to hold in memory for every episode."""
        keys = ["obs/agent_pos", "action", "info/progress"]
        if self.load_environment_state:
            keys.append("obs/environment_state")
        if self.load_depth:
            keys += [f"camera/{c}/intrinsics" for c in self.cameras]
            keys += [f"camera/{c}/extrinsics" for c in self.cameras]
        with open_episode(path) as f:
            return read_arrays(f, path, keys)

    def _images(self, k: int, key: str, steps: np.ndarray) -> np.ndarray:
        """Frames `steps` (episode step indices, any order, repeats allowed) of image dataset `key`.

        Raises:
            DatasetError: The frames do not decode (a corrupt chunk), naming the file.
        """
        try:
            return self._read_images(k, key, steps)
        except OSError as e:
            raise DatasetError(f"episode file {self._episodes[k].path}: dataset {key!r} is corrupt ({e}); "
                               "delete it or re-collect") from e

    def _read_images(self, k: int, key: str, steps: np.ndarray) -> np.ndarray:
        if self.cache_images:
            if (k, key) not in self._image_cache:
                self._image_cache[(k, key)] = self._file(k)[key][()]
            return self._image_cache[(k, key)][steps]
        unique, inverse = np.unique(steps, return_inverse=True)
        if unique[-1] - unique[0] + 1 == unique.size:  # contiguous: one slice read
            frames = self._file(k)[key][int(unique[0]) : int(unique[-1]) + 1]
        else:  # sparse: one small slice per frame (h5py list selections are much slower)
            data = self._file(k)[key]
            frames = np.stack([data[int(i) : int(i) + 1][0] for i in unique])
        return frames[inverse]

    @property
    def num_episodes(self) -> int:
        """Number of episodes served."""
        return len(self._episodes)

    @property
    def num_steps(self) -> int:
        """Total number of control steps over all episodes."""
        return int(self._starts[-1])

    def __len__(self) -> int:
        return self.num_steps

    def _file(self, k: int) -> h5py.File:
        # A file handle opened before a fork must not be shared with the child.
        if os.getpid() != self._pid:
            self._files, self._pid = {}, os.getpid()
        if k not in self._files:
            self._files[k] = open_episode(self._episodes[k].path)
        return self._files[k]

    def locate(self, i: int) -> tuple[int, int]:
        """Map window index `i` to (episode position, start step)."""
        if not 0 <= i < len(self):
            raise IndexError(f"window index {i} out of range [0, {len(self)})")
        k = int(np.searchsorted(self._starts, i, side="right") - 1)
        return k, int(i - self._starts[k])

    def __getitem__(self, i: int) -> dict[str, Any]:
        k, t0 = self.locate(int(i))
        ep = self._episodes[k]
        small = self._small[k]
        t1 = min(t0 + self.window, ep.length)
        # Indices into the read slice, clamped so padding repeats the last step.
        take = np.minimum(np.arange(self.window), t1 - t0 - 1)
        item: dict[str, Any] = {
            "agent_pos": small["obs/agent_pos"][t0:t1][take],
            "action": small["action"][t0:t1][take],
            "progress": small["info/progress"][t0:t1][take],
            **({"environment_state": small["obs/environment_state"][t0:t1][take]}
               if self.load_environment_state else {}),
            "valid": np.arange(self.window) < (t1 - t0),
            "task": ep.task,
            "episode_index": ep.episode_index,
        }
        img_steps = take[self.image_offsets]  # indices into the t0:t1 slice
        per_cam: dict[str, list[np.ndarray]] = {"pixels": [], "depth": [], "intrinsics": [], "extrinsics": []}
        for cam in self.cameras:
            per_cam["pixels"].append(self._images(k, f"obs/pixels/{cam}", t0 + img_steps))
            if self.load_depth:
                per_cam["depth"].append(self._images(k, f"obs/depth/{cam}", t0 + img_steps))
                per_cam["intrinsics"].append(small[f"camera/{cam}/intrinsics"])
                per_cam["extrinsics"].append(small[f"camera/{cam}/extrinsics"][t0:t1][img_steps])
        time_axis = {"pixels": 1, "depth": 1, "intrinsics": 0, "extrinsics": 1}
        for key, arrays in per_cam.items():
            if arrays:
                item[key] = arrays[0] if len(arrays) == 1 else np.stack(arrays, axis=time_axis[key])
        return item

    def sample_windows(self, rng: np.random.Generator, n: int) -> dict[str, Any]:
        """Draw `n` windows uniformly at random and stack them on a new leading axis.

        Returns:
            The item dict with a batch axis on every array; ``task`` becomes a
            list of str and ``episode_index`` an int64 array.
        """
        if n < 1:
            raise DatasetError(f"n must be >= 1, got {n}")
        items = [self[int(i)] for i in rng.integers(0, len(self), size=n)]
        batch: dict[str, Any] = {}
        for key in items[0]:
            values = [it[key] for it in items]
            if key == "task":
                batch[key] = values
            else:
                batch[key] = np.stack([np.asarray(v) for v in values])
        batch["episode_index"] = batch["episode_index"].astype(np.int64)
        return batch

    def close(self) -> None:
        """Close open file handles."""
        for f in self._files.values():
            f.close()
        self._files = {}

    def __del__(self) -> None:
        # Interpreter shutdown may already have torn h5py down; closing is best effort there.
        files = getattr(self, "_files", {})
        for f in files.values():
            if f.id.valid:
                f.close()
