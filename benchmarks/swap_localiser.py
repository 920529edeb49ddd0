"""A trained run with its cube localiser replaced by one in another frame or config: a localiser A/B on one frozen WAM.

    python benchmarks/swap_localiser.py runs/r2-meco-rand-camframe --frame image --out runs/r3-r2-image-localiser
    python benchmarks/swap_localiser.py runs/r4-meco-rand-default --set augment=true --out runs/r5-r4-augment
    python benchmarks/swap_localiser.py runs/r4-meco-rand-default --dataset data/rand3k --out runs/r6-r4-loc-3k
    python benchmarks/swap_localiser.py runs/s2-sort-meco --localiser-from runs/s1-sort-meco --out runs/s2-sort-meco-loc-s1

The WAM trains on the simulator's cube features and reads the localiser only at deployment, so swapping the
localiser changes nothing else. The new localiser is trained as a run trains it (`ensure_localiser`: the run's
dataset, seed and localiser config with `--frame` and each `--set field=value`, its own time budget on
`--threads` threads) unless the dataset's cache already holds it. `--dataset` trains it on another dataset of the
same env instead (e.g. the run's topped up with more demonstrations: it is split into training and held-out
episodes by the run's seed, as a run splits its own). `--localiser-from` takes another run's trained localiser
instead, with no training: the two runs' localiser configs must be equal. The new run's checkpoint is the old one's
weights, normalisation and tokenizer with the new localiser and config; `provenance.json` in the new run says
where each part came from. Evaluate it with
`python -m meco_policy.evaluate --ckpt OUT`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
from pathlib import Path

import torch

from meco_policy.errors import ConfigError
from meco_policy.model.configuration_meco import LOCALISER_FRAMES, MecoConfig
from meco_policy.model.localiser import WEIGHTS_FILE
from meco_policy.pipeline.checkpoint import Checkpoint, CheckpointError, load_checkpoint, resolve_checkpoint, save_checkpoint, set_latest
from meco_policy.pipeline.localiser_training import LOG_FILE, summary_line
from meco_policy.pipeline.run_assets import ensure_localiser

RUN_FILES = ("dataset.json", "metrics.jsonl", "loss_curve.png")
"""Run-level files copied as they are (what evaluation and the report read besides the checkpoint); the
train_config.json is copied with the new frame in its model overrides, so report rows name it."""


def swap(run: Path, frame: str | None, out: Path, threads: int = 1, changes: dict | None = None,
         dataset: Path | None = None, localiser_from: Path | None = None) -> Path:
    """Write `out`: `run`'s newest checkpoint with a localiser in `frame` (None: the run's) and the `changes` to its
    localiser config (trained on `dataset`, None: the run's, if not cached), or with the trained localiser of
    run `localiser_from`; the new checkpoint.

    Raises:
        CheckpointError: `run` or `localiser_from` has no loadable checkpoint.
        FileExistsError: `out` exists.
        FileNotFoundError: `dataset` is not a folder.
        ConfigError: a change names no localiser field or gives it a bad value; `localiser_from` is combined with
            a frame, change or dataset, or its localiser config or camera differs from `run`'s.
    """
    if out.exists():
        raise FileExistsError(f"{out}: exists; choose a new folder")
    ckpt = load_checkpoint(resolve_checkpoint(run))
    if localiser_from is not None:
        if frame or changes or dataset:
            raise ConfigError("--localiser-from takes the other run's localiser as it is: no --frame, --set or --dataset")
        return _write_swapped(run, ckpt, out, _trained_localiser(ckpt, localiser_from), {}, threads=None)
    model_cfg = MecoConfig.from_dict(ckpt.config["model"])
    changes = {**(changes or {}), **({"frame": frame} if frame else {})}
    unknown = set(changes) - {f.name for f in dataclasses.fields(model_cfg.localiser)}
    if unknown:
        raise ConfigError(f"--set: no localiser field {sorted(unknown)}")
    try:
        localiser = dataclasses.replace(model_cfg.localiser, **changes)
    except TypeError as exc:  # a value of the wrong type fails the config's checks before they can name it
        raise ConfigError(f"--set: {changes}: {exc}") from exc
    model_cfg = dataclasses.replace(model_cfg, localiser=localiser)
    frame = model_cfg.localiser.frame
    dataset = dataset or Path(json.loads((run / "dataset.json").read_text())["dataset"])
    if not dataset.is_dir():
        raise FileNotFoundError(f"--dataset: {dataset} is not a folder")
    camera, seed = ckpt.config["policy"]["camera"], int(ckpt.config["train"]["seed"])
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        folder = ensure_localiser(dataset, model_cfg, camera, seed)
    finally:
        torch.set_num_threads(before)
    print(summary_line(json.loads((folder / LOG_FILE).read_text())))
    return _write_swapped(run, ckpt, out, (folder, model_cfg, dataset), changes, threads)


def _trained_localiser(ckpt: Checkpoint, other_run: Path) -> tuple[Path, MecoConfig, Path]:
    """(folder, model config, dataset) of `other_run`'s localiser, checked to read cubes as `ckpt`'s does."""
    other = load_checkpoint(resolve_checkpoint(other_run))
    mine, theirs = ckpt.config["model"]["localiser"], other.config["model"]["localiser"]
    differ = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
    if differ:
        raise ConfigError(f"--localiser-from {other_run}: its localiser config differs in {differ}")
    if ckpt.config["policy"]["camera"] != other.config["policy"]["camera"]:
        raise ConfigError(f"--localiser-from {other_run}: it reads camera {other.config['policy']['camera']!r}")
    if not (other.path / WEIGHTS_FILE).is_file():
        raise ConfigError(f"--localiser-from {other_run}: its checkpoint holds no {WEIGHTS_FILE}")
    dataset = Path(json.loads((other_run / "dataset.json").read_text())["dataset"])
    return other.path, MecoConfig.from_dict(ckpt.config["model"]), dataset


def _write_swapped(run: Path, ckpt: Checkpoint, out: Path, localiser: tuple[Path, MecoConfig, Path], changes: dict,
                   threads: int | None) -> Path:
    """Save `ckpt`'s WAM with the localiser in `localiser`'s folder to run folder `out`; the new checkpoint.
    `threads` is what the localiser trained on here (None: trained elsewhere)."""
    folder, model_cfg, dataset = localiser
    frame = model_cfg.localiser.frame
    config = {**ckpt.config, "model": model_cfg.to_dict()}
    extra = {p.name: p for p in sorted(ckpt.path.iterdir()) if p.name.startswith("tokenizer")}
    extra.update({WEIGHTS_FILE: folder / WEIGHTS_FILE, LOG_FILE: folder / LOG_FILE})
    new = save_checkpoint(out / "checkpoints" / ckpt.path.name, ckpt.state_dict, config, ckpt.normalization,
                          extra_files=extra)
    set_latest(out, new)
    for name in RUN_FILES:
        if (run / name).is_file():
            shutil.copyfile(run / name, out / name)
    train_cfg = json.loads((run / "train_config.json").read_text())
    overrides = {**json.loads(train_cfg.get("model_overrides") or "{}"),
                 **{f"localiser.{k}": v for k, v in changes.items()}}
    train_cfg.update(model_overrides=json.dumps(overrides), out=str(out))
    (out / "train_config.json").write_text(json.dumps(train_cfg, indent=2, sort_keys=True) + "\n")
    (out / "provenance.json").write_text(json.dumps(
        {"wam_from": str(ckpt.path), "localiser_from": str(folder), "localiser_frame": frame,
         "localiser_changes": changes, "localiser_threads": threads, "localiser_dataset": str(dataset)},
        indent=2) + "\n")
    return new


def _parse_change(text: str) -> tuple[str, object]:
    """'field=json' -> (field, value); a value that is not JSON stays a string."""
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise ConfigError(f"--set {text!r}: expected FIELD=VALUE")
    try:
        return name, json.loads(value)
    except json.JSONDecodeError:
        return name, value


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a finished run folder")
    parser.add_argument("--frame", default=None, choices=[f for f in LOCALISER_FRAMES if f != "auto"],
                        help="the new localiser's frame (default: the run's)")
    parser.add_argument("--set", dest="changes", action="append", default=[], metavar="FIELD=JSON",
                        help="a LocaliserConfig field and its JSON value, e.g. augment=true (repeatable)")
    parser.add_argument("--out", type=Path, required=True, help="the new run folder (must not exist)")
    parser.add_argument("--dataset", type=Path, default=None,
                        help="train the localiser on this dataset folder (default: the run's)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads for the localiser (a run gives it 1)")
    parser.add_argument("--localiser-from", type=Path, default=None, metavar="RUN",
                        help="take this finished run's trained localiser instead of training one")
    args = parser.parse_args(argv)
    try:
        changes = dict(_parse_change(c) for c in args.changes)
        new = swap(args.run, args.frame, args.out, args.threads, changes, args.dataset, args.localiser_from)
    except (CheckpointError, ConfigError, FileExistsError, FileNotFoundError) as err:
        parser.exit(2, f"swap_localiser: {err}\n")
    print(f"wrote {new}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
