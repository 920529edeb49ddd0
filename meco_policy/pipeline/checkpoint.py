"""Checkpoint folders: weights, config, normalisation stats and resumable training state.

A checkpoint is a folder::

    step_000100/
      model.safetensors     # full training model state dict (the policy deploys from it)
      config.json           # everything needed to rebuild the model and the policy
      normalization.json    # state/action mean and std (see normalization.py)
      training_state.pt     # optimizer, scheduler, RNG states, step, data position (optional)
      manifest.json         # format version plus sha256 and size of every file above

Folders are written under a temporary name and renamed into place, and a run's
`checkpoints/latest` pointer is replaced atomically, so a killed run never leaves a half-written
checkpoint where a reader would look. Loading verifies the manifest, so truncation or bit rot
raises `CheckpointCorrupt` instead of a confusing error deep inside torch. Weights holding NaN or inf
are refused both ways (`NonFiniteWeights`): a diverged run cannot leave a loadable checkpoint.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from meco_policy.errors import CheckpointError
from meco_policy.pipeline.atomic import atomic_write_bytes


FORMAT_VERSION = 1
MODEL_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
NORM_FILE = "normalization.json"
STATE_FILE = "training_state.pt"
MANIFEST_FILE = "manifest.json"
LATEST_FILE = "latest"
CHECKPOINTS_DIR = "checkpoints"


class CheckpointNotFound(CheckpointError):
    """No checkpoint at the given path or under the given run folder."""


class CheckpointCorrupt(CheckpointError):
    """A checkpoint file is missing, truncated or does not match its manifest."""


class NonFiniteWeights(CheckpointCorrupt):
    """Weights hold NaN or infinite values (a diverged run): refused on save and on load."""


class CheckpointMismatch(CheckpointError):
    """A checkpoint does not fit the model or config it is loaded into."""


@dataclass(frozen=True)
class Checkpoint:
    """Contents of one loaded checkpoint.

    Attributes:
        path: the checkpoint folder.
        config: parsed config.json.
        normalization: parsed normalization.json (see `Normalizer.from_dict`).
        state_dict: model weights on CPU.
        training_state: the resumable state, or None when not requested or not saved.
    """

    path: Path
    config: dict
    normalization: dict
    state_dict: dict[str, torch.Tensor]
    training_state: dict | None


def non_finite_tensors(tensors: Mapping[str, torch.Tensor]) -> list[str]:
    """Names of the floating-point tensors in `tensors` holding a NaN or an infinity, sorted."""
    return sorted(k for k, v in tensors.items()
                  if torch.is_floating_point(v) and not bool(torch.isfinite(v.detach()).all()))


def _describe_non_finite(bad: list[str], total: int) -> str:
    return f"{len(bad)} of {total} weight tensors hold NaN or inf (e.g. {bad[:3]})"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def save_checkpoint(
    ckpt_dir: Path,
    state_dict: Mapping[str, torch.Tensor],
    config: Mapping,
    normalization: Mapping,
    training_state: Mapping | None = None,
    extra_files: Mapping[str, Path] | None = None,
) -> Path:
    """Write a checkpoint folder atomically; an existing folder of that name is replaced.

    Args:
        ckpt_dir: destination folder, e.g. RUN/checkpoints/step_000100.
        state_dict: model weights; tensors are copied to contiguous CPU memory.
        config: JSON-serialisable model/policy config.
        normalization: JSON-serialisable normalisation stats.
        training_state: optional resumable state for `torch.save` (tensors, numbers, strings).
        extra_files: name -> source file copied into the folder (e.g. the frozen tokenizer), so a
            checkpoint is self-contained.

    Returns:
        The final checkpoint folder.

    Raises:
        NonFiniteWeights: `state_dict` holds NaN or inf; nothing is written.
    """
    ckpt_dir = Path(ckpt_dir)
    bad = non_finite_tensors(state_dict)
    if bad:
        raise NonFiniteWeights(f"refusing to write {ckpt_dir}: {_describe_non_finite(bad, len(state_dict))}")
    ckpt_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp_dir = Path(tempfile.mkdtemp(prefix=f".tmp-{ckpt_dir.name}-", dir=ckpt_dir.parent))
    try:
        tensors = {k: v.detach().to("cpu").contiguous() for k, v in state_dict.items()}
        save_file(tensors, str(tmp_dir / MODEL_FILE), metadata={"format_version": str(FORMAT_VERSION)})
        (tmp_dir / CONFIG_FILE).write_text(json.dumps(dict(config), indent=2, sort_keys=True) + "\n")
        (tmp_dir / NORM_FILE).write_text(json.dumps(dict(normalization), indent=2, sort_keys=True) + "\n")
        if training_state is not None:
            torch.save(dict(training_state), tmp_dir / STATE_FILE)
        for name, src in (extra_files or {}).items():
            if name in (MODEL_FILE, CONFIG_FILE, NORM_FILE, STATE_FILE, MANIFEST_FILE):
                raise ValueError(f"extra_files: {name!r} collides with a checkpoint file")
            shutil.copyfile(src, tmp_dir / name)
        files = sorted(p.name for p in tmp_dir.iterdir())
        manifest = {
            "format_version": FORMAT_VERSION,
            "files": {n: {"sha256": _sha256(tmp_dir / n), "bytes": (tmp_dir / n).stat().st_size} for n in files},
        }
        (tmp_dir / MANIFEST_FILE).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
        if ckpt_dir.exists():
            # Move the old folder aside first: os.replace cannot overwrite a non-empty directory.
            old = Path(tempfile.mkdtemp(prefix=f".old-{ckpt_dir.name}-", dir=ckpt_dir.parent))
            os.replace(ckpt_dir, old / ckpt_dir.name)
            os.replace(tmp_dir, ckpt_dir)
            shutil.rmtree(old)
        else:
            os.replace(tmp_dir, ckpt_dir)
    except BaseException:
        shutil.rmtree(tmp_dir, ignore_errors=True)
        raise
    return ckpt_dir


def _read_manifest(ckpt_dir: Path) -> dict:
    manifest_path = ckpt_dir / MANIFEST_FILE
    if not manifest_path.is_file():
        raise CheckpointCorrupt(f"{ckpt_dir}: missing {MANIFEST_FILE}; not a complete checkpoint")
    try:
        manifest = json.loads(manifest_path.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointCorrupt(f"{manifest_path}: invalid JSON ({exc})") from exc
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointMismatch(f"{ckpt_dir}: format_version {version!r}, this code reads {FORMAT_VERSION}")
    return manifest


def verify_checkpoint(ckpt_dir: Path) -> dict:
    """Check every file against the manifest; returns the manifest.

    Raises:
        CheckpointCorrupt: a file is missing, has the wrong size or the wrong hash.
    """
    ckpt_dir = Path(ckpt_dir)
    manifest = _read_manifest(ckpt_dir)
    for name, entry in manifest["files"].items():
        path = ckpt_dir / name
        if not path.is_file():
            raise CheckpointCorrupt(f"{ckpt_dir}: {name} listed in the manifest is missing")
        size = path.stat().st_size
        if size != entry["bytes"]:
            raise CheckpointCorrupt(f"{path}: expected {entry['bytes']} bytes, found {size} (truncated?)")
        if _sha256(path) != entry["sha256"]:
            raise CheckpointCorrupt(f"{path}: sha256 does not match the manifest (file modified or corrupt)")
    for required in (MODEL_FILE, CONFIG_FILE, NORM_FILE):
        if required not in manifest["files"]:
            raise CheckpointCorrupt(f"{ckpt_dir}: manifest lacks required file {required}")
    return manifest


def resolve_checkpoint(path: Path) -> Path:
    """Return the checkpoint folder for a checkpoint folder or a run folder (its latest checkpoint)."""
    path = Path(path)
    if (path / MANIFEST_FILE).is_file():
        return path
    pointer = path / CHECKPOINTS_DIR / LATEST_FILE
    if pointer.is_file():
        target = path / CHECKPOINTS_DIR / pointer.read_text().strip()
        if not (target / MANIFEST_FILE).is_file():
            raise CheckpointCorrupt(f"{pointer} points at {target.name}, which is not a complete checkpoint")
        return target
    if not path.exists():
        raise CheckpointNotFound(f"{path}: no such file or folder")
    raise CheckpointNotFound(f"{path}: neither a checkpoint (no {MANIFEST_FILE}) nor a run folder (no {CHECKPOINTS_DIR}/{LATEST_FILE})")


def set_latest(run_dir: Path, ckpt_dir: Path) -> None:
    """Point RUN/checkpoints/latest at `ckpt_dir` (which must live in RUN/checkpoints)."""
    atomic_write_bytes(Path(run_dir) / CHECKPOINTS_DIR / LATEST_FILE, (Path(ckpt_dir).name + "\n").encode())


def prune_checkpoints(run_dir: Path, keep: int) -> None:
    """Delete all but the newest `keep` step_* checkpoints (the latest one is always kept)."""
    ckpts = sorted((Path(run_dir) / CHECKPOINTS_DIR).glob("step_*"))
    latest = resolve_checkpoint(run_dir).name if (Path(run_dir) / CHECKPOINTS_DIR / LATEST_FILE).is_file() else None
    for old in ckpts[: max(0, len(ckpts) - keep)]:
        if old.name != latest:
            shutil.rmtree(old)


def load_checkpoint(path: Path, load_training_state: bool = False, verify: bool = True) -> Checkpoint:
    """Load a checkpoint folder, or the latest checkpoint of a run folder.

    Args:
        path: checkpoint folder or run folder.
        load_training_state: also load training_state.pt (needed for --resume).
        verify: check sizes and hashes against the manifest first.

    Raises:
        CheckpointNotFound, CheckpointCorrupt (NonFiniteWeights for NaN/inf weights), CheckpointMismatch.
    """
    ckpt_dir = resolve_checkpoint(path)
    manifest = verify_checkpoint(ckpt_dir) if verify else _read_manifest(ckpt_dir)
    try:
        state_dict = load_file(str(ckpt_dir / MODEL_FILE))
        config = json.loads((ckpt_dir / CONFIG_FILE).read_text())
        normalization = json.loads((ckpt_dir / NORM_FILE).read_text())
    except (SafetensorError, json.JSONDecodeError, OSError) as exc:
        raise CheckpointCorrupt(f"{ckpt_dir}: cannot read ({type(exc).__name__}: {exc})") from exc
    bad = non_finite_tensors(state_dict)
    if bad:
        raise NonFiniteWeights(f"{ckpt_dir / MODEL_FILE}: {_describe_non_finite(bad, len(state_dict))}; "
                               "the run that wrote it diverged")
    training_state = None
    if load_training_state:
        if STATE_FILE not in manifest["files"]:
            raise CheckpointMismatch(f"{ckpt_dir}: saved without {STATE_FILE}; cannot resume from it")
        try:
            training_state = torch.load(ckpt_dir / STATE_FILE, map_location="cpu", weights_only=True)
        except (RuntimeError, OSError, EOFError) as exc:
            raise CheckpointCorrupt(f"{ckpt_dir / STATE_FILE}: cannot read ({exc})") from exc
    return Checkpoint(ckpt_dir, config, normalization, state_dict, training_state)


class CheckpointWarning(UserWarning):
    """A checkpoint was skipped (corrupt) or a leftover temporary was removed while preparing a resume."""


def list_checkpoints(run_dir: Path) -> list[Path]:
    """The ``step_*`` checkpoint folders of a run, oldest first (complete or not)."""
    folder = Path(run_dir) / CHECKPOINTS_DIR
    return sorted(p for p in folder.glob("step_*") if p.is_dir()) if folder.is_dir() else []


def remove_stale_temporaries(run_dir: Path) -> list[Path]:
    """Remove what a killed checkpoint write leaves in RUN/checkpoints: ``.tmp-step_*`` and ``.old-step_*``
    folders and ``.latest.*`` temp files. Call only while no other process writes checkpoints there.

    Returns:
        The removed paths.
    """
    folder = Path(run_dir) / CHECKPOINTS_DIR
    if not folder.is_dir():
        return []
    stale = sorted(p for pattern in (".tmp-step_*", ".old-step_*", f".{LATEST_FILE}.*") for p in folder.glob(pattern))
    for path in stale:
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)
    return stale


def load_resumable(run_dir: Path) -> Checkpoint | None:
    """The newest intact checkpoint of run folder `run_dir`, with its training state.

    Tries every ``step_*`` folder from the newest down, whatever `latest` says (a kill between a
    checkpoint's rename and the pointer update leaves `latest` one behind); a corrupt one (incomplete,
    failing its manifest, non-finite weights) is skipped with a `CheckpointWarning` naming it.

    Returns:
        The checkpoint, or None when the run folder holds no intact checkpoint (the run was killed
        before or during its first checkpoint write): the run restarts from step 0.

    Raises:
        CheckpointNotFound: `run_dir` is not a run folder (no ``checkpoints/`` and no ``train_config.json``).
        CheckpointMismatch: the newest intact checkpoint cannot be resumed (no training state, other format).
    """
    run_dir = Path(run_dir)
    folder = run_dir / CHECKPOINTS_DIR
    if not folder.is_dir() and not (run_dir / "train_config.json").is_file():
        raise CheckpointNotFound(f"{run_dir}: not a run folder (no {CHECKPOINTS_DIR}/ and no train_config.json); "
                                 "nothing to resume")
    for ckpt_dir in reversed(list_checkpoints(run_dir)):
        try:
            return load_checkpoint(ckpt_dir, load_training_state=True)
        except (CheckpointCorrupt, CheckpointNotFound) as exc:
            warnings.warn(f"skipping checkpoint {ckpt_dir}: {exc}", CheckpointWarning, stacklevel=2)
    return None


def load_weights_strict(module: torch.nn.Module, state_dict: Mapping[str, torch.Tensor], source: str = "checkpoint") -> None:
    """Load weights, raising `CheckpointMismatch` that names missing, unexpected and mis-shaped keys."""
    own = module.state_dict()
    missing = sorted(set(own) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(own))
    shapes = [f"{k}: model {tuple(own[k].shape)} vs {source} {tuple(state_dict[k].shape)}"
              for k in sorted(set(own) & set(state_dict)) if own[k].shape != state_dict[k].shape]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"missing {len(missing)} keys (e.g. {missing[:3]})")
        if unexpected:
            parts.append(f"unexpected {len(unexpected)} keys (e.g. {unexpected[:3]})")
        if shapes:
            parts.append(f"{len(shapes)} shape mismatches (e.g. {shapes[:3]})")
        raise CheckpointMismatch(f"{source} does not fit the model: " + "; ".join(parts))
    module.load_state_dict(state_dict, strict=True)
