"""Where a trained cube localiser errs: its held-out position error split by what each cube is doing.

Mean error alone hides where it comes from (n3's localiser: mean 3.0 mm, median 1.5, p90 5.8). Each
(frame, cube) of the held-out episodes falls in one class, from the simulator's `environment_state`:

- ``on table``: resting on the table, no carried cube above it;
- ``on a cube``: resting on another cube, no carried cube above it;
- ``under the carried cube``: on the table or a cube, with a carried cube within `ABOVE_XY_M` above it
  (the target while the policy aligns and lowers; the gripper hides part of it from the front camera);
- ``carried``: neither on the table nor on a cube (in the gripper or falling).

Each class is measured on each frame's reading and through each mode of the cube memory
(`meco_policy.pipeline.object_memory`, fed the recorded joints step by step): resting cubes averaged (the
policy's `--cube-memory true`), the grasp followed from its reading (`--follow-grasp true`), and the grasp
anchored on the tcp's axis (`--anchor-grasp true`). An ``image``-frame localiser's
reading is also split into its two parts: the pixel error (px, against the true centre's projection) and the
height error (mm), and the position error its pixels would give lifted at the true height (what a perfect
height would leave).

Each reading also counts its confusions: frames where a cube's reading lies nearer another cube's centre than its
own (`confused`), over all frames, over each episode's first frame (the arm at home, where the policy plans its
first move) and per episode, with the first frame's mean error per cube. ``--split all`` measures a dataset no
localiser trained on, so localisers trained with different seeds meet the same frames.

Usage: python benchmarks/localiser_errors.py --localiser FOLDER_OR_FILE [--dataset data/MecoStackCubes-v0]
       [--seed 0] [--camera front] [--frame FRAME] [--peak-window W] [--split held-out|train|all] [--max-episodes N]
       [--out benchmarks/results/localiser_errors/NAME.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Sequence

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

from meco_envs.dataset import list_episodes, read_episode  # noqa: E402
from meco_policy.model.image_frame import image_to_base  # noqa: E402
from meco_policy.model.localiser import WEIGHTS_FILE, frames_to_input, load_localiser, stored_config  # noqa: E402
from meco_policy.model.state_targets import CUBE_FIELDS, FEATURES_PER_CUBE, WORKSPACE_SCALE_M, state_head_targets  # noqa: E402,E501
from meco_policy.pipeline.localiser_training import position_error_vectors_mm, positions_mm, split_paths  # noqa: E402,E501
from meco_policy.pipeline.object_memory import CubeMemory  # noqa: E402
from robots.arx_r5.kinematics import ArmKinematics  # noqa: E402

RESTING_TOL_M = 0.003
"""A cube rests on a surface when its centre is within this of the height resting there puts it."""
ABOVE_XY_M = 0.04
"""A carried cube this close in xy counts as above a resting cube."""
CLASSES = ("on table", "on a cube", "under the carried cube", "carried")


def cube_classes(environment_state: np.ndarray) -> np.ndarray:
    """(T, 24) environment_state -> (T, 3) indices into `CLASSES`."""
    s = np.asarray(environment_state, dtype=np.float64).reshape(len(environment_state), 3, CUBE_FIELDS)
    pos, half = s[..., :3], s[..., 7] / 2.0
    on_table = np.abs(pos[..., 2] - half) <= RESTING_TOL_M
    on_cube = np.zeros_like(on_table)
    for i in range(3):
        for j in range(3):
            if i == j:
                continue
            xy = np.linalg.norm(pos[:, i, :2] - pos[:, j, :2], axis=-1)
            dz = pos[:, i, 2] - pos[:, j, 2] - half[:, i] - half[:, j]
            on_cube[:, i] |= (xy < half[:, j]) & (np.abs(dz) <= RESTING_TOL_M)
    resting = on_table | on_cube
    carried = ~resting
    under = np.zeros_like(on_table)
    for i in range(3):
        for j in range(3):
            if i != j:
                xy = np.linalg.norm(pos[:, i, :2] - pos[:, j, :2], axis=-1)
                under[:, i] |= resting[:, i] & carried[:, j] & (xy < ABOVE_XY_M) & (pos[:, j, 2] > pos[:, i, 2])
    cls = np.where(on_cube, 1, 0)
    cls = np.where(under, 2, cls)
    return np.where(carried, 3, cls)


def error_vectors_mm(pred: np.ndarray, target_state: np.ndarray) -> np.ndarray:
    """(T, 15) localiser features and (T, 24) environment_state -> (T, 3, 3) position errors (mm, x y z)."""
    return position_error_vectors_mm(pred, state_head_targets(target_state).numpy())


def errors_mm(pred: np.ndarray, target_state: np.ndarray) -> np.ndarray:
    """(T, 15) localiser features and (T, 24) environment_state -> (T, 3) position errors (mm)."""
    return np.linalg.norm(error_vectors_mm(pred, target_state), axis=-1)


def summarise(err: np.ndarray, cls: np.ndarray) -> list[dict]:
    """One row per class: share of (frame, cube) samples, mean, median and p90 error (mm)."""
    rows = []
    for k, name in enumerate(CLASSES + ("all",)):
        e = err if name == "all" else err[cls == k]
        row = {"class": name, "samples": int(e.size), "share": float(e.size / err.size)}
        if e.size:
            row.update(mean=float(e.mean()), median=float(np.median(e)), p90=float(np.percentile(e, 90)))
        rows.append(row)
    return rows


def confusion_summary(per_episode: Sequence[np.ndarray]) -> dict[str, float]:
    """Shares of frames, of first frames and of episodes with a `confused` cube, from each episode's (T, 3)
    flags."""
    any_cube = [w.any(-1) for w in per_episode]
    return {"frames": float(np.concatenate(any_cube).mean()), "first_frames": float(np.mean([a[0] for a in any_cube])),
            "episodes": float(np.mean([a.any() for a in any_cube]))}


MEMORY_MODES = {"each frame": None, "memory, resting cubes": {}, "memory, grasp followed": {"follow_grasp": True},
                "memory, grasp anchored": {"anchor_grasp": True}}
"""Reading name -> `CubeMemory` keyword arguments (None: no memory)."""


def confused(pred: np.ndarray, target_state: np.ndarray) -> np.ndarray:
    """(T, 15) localiser features and (T, 24) environment_state -> (T, 3) bool: the reading of that cube lies
    nearer another cube's true centre than its own (the policy would reach for the wrong cube)."""
    read, true = positions_mm(pred), positions_mm(state_head_targets(target_state).numpy())
    dist = np.linalg.norm(read[:, :, None] - true[:, None], axis=-1)  # (T, read cube, true cube)
    return dist.argmin(-1) != np.arange(3)


def located_errors(net, ep: Path, camera: str, frame: str, fk=None, memory: dict | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(T, 3, 3) error vectors (mm) of the localiser's readings of one episode, through `CubeMemory(**memory)` when
    `memory` is given (`fk`: the tcp pose of the recorded joints, fed frame by frame as the policy feeds it), the
    (T, 3) classes and the (T, 3) `confused` flags."""
    calibration = {"world": (), "camera": ("extrinsics",), "image": ("extrinsics", "intrinsics")}[frame]
    a = read_episode(ep, ("pixels", "environment_state", "agent_pos", "action") + calibration, camera)
    located = net.locate(a["pixels"], a.get("extrinsics"), a.get("intrinsics"))
    if memory is not None:
        mem = CubeMemory(lambda q: fk(q[:6]), **memory)
        # As the policy feeds it: each frame with the gripper width commanded by the step before.
        commands = [None] + [a["action"][t - 1:t, 6] for t in range(1, len(located))]
        located = torch.cat([mem(located[t:t + 1], a["agent_pos"][t:t + 1], commands[t])
                             for t in range(len(located))])
    read, state = located.numpy(), a["environment_state"]
    return error_vectors_mm(read, state), cube_classes(state), confused(read, state)


def image_reading_errors(net, ep: Path, camera: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """An ``image``-frame localiser on one episode: (T, 3) pixel errors (px) of each cube's centre against its
    true projection, (T, 3) height errors (mm), (T, 3) position errors (mm) of its pixels lifted at the true
    height, and the (T, 3) classes."""
    a = read_episode(ep, ("pixels", "environment_state", "extrinsics", "intrinsics"), camera)
    features = net.eval()(frames_to_input(a["pixels"]))
    read = features.numpy().reshape(-1, 3, FEATURES_PER_CUBE)
    h, w = a["pixels"].shape[1:3]
    read_px = np.stack([(read[..., 0] + 1) * (w - 1) / 2, (read[..., 1] + 1) * (h - 1) / 2], axis=-1)
    true = np.asarray(a["environment_state"], dtype=np.float64).reshape(-1, 3, CUBE_FIELDS)[..., :3]
    true_px = np.empty_like(read_px)
    for t, pose in enumerate(np.asarray(a["extrinsics"], dtype=np.float64)):
        to_cam = np.linalg.inv(pose)
        pix, _ = cv2.projectPoints(np.ascontiguousarray(true[t]), cv2.Rodrigues(to_cam[:3, :3])[0], to_cam[:3, 3],
                                   np.asarray(a["intrinsics"], dtype=np.float64), None)
        true_px[t] = pix.reshape(3, 2)
    target_z = state_head_targets(a["environment_state"]).numpy().reshape(-1, 3, FEATURES_PER_CUBE)[..., 2]
    z_mm = (read[..., 2] - target_z) * WORKSPACE_SCALE_M[2] * 1000.0
    at_true_z = read.copy()
    at_true_z[..., 2] = target_z
    lifted = image_to_base(torch.from_numpy(at_true_z.reshape(len(read), -1)),
                           torch.from_numpy(np.asarray(a["intrinsics"], dtype=np.float64)).expand(len(read), 3, 3),
                           torch.from_numpy(np.asarray(a["extrinsics"], dtype=np.float64)), (h, w))
    at_true_z_mm = np.linalg.norm(error_vectors_mm(lifted.float().numpy(), a["environment_state"]), axis=-1)
    return np.linalg.norm(read_px - true_px, axis=-1), z_mm, at_true_z_mm, cube_classes(a["environment_state"])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--localiser", required=True, help="localiser.safetensors or a folder holding it")
    parser.add_argument("--dataset", default="data/MecoStackCubes-v0")
    parser.add_argument("--seed", type=int, default=0, help="the seed of the held-out split the localiser used")
    parser.add_argument("--camera", default="front")
    parser.add_argument("--frame", choices=("world", "camera", "image"), default=None,
                        help="the localiser's frame (default: from its file; needed for image-frame files written "
                             "before the frame was stored)")
    parser.add_argument("--peak-window", type=int, default=None,
                        help="read with this `LocaliserConfig.peak_window` instead of the file's (0: whole map)")
    parser.add_argument("--split", choices=("held-out", "train", "all"), default="held-out",
                        help="measure on the held-out episodes, or on training episodes (their gap says whether the "
                             "localiser overfits its episodes' looks or underfits), or on every episode of a "
                             "dataset no localiser trained on (one set that compares localisers of any seed)")
    parser.add_argument("--max-episodes", type=int, default=None, help="at most this many episodes of the split")
    parser.add_argument("--out", default=None, help="write the rows as JSON here")
    args = parser.parse_args(argv)
    if args.max_episodes is not None and args.max_episodes < 1:
        parser.error(f"--max-episodes: expected >= 1, got {args.max_episodes}")
    path = Path(args.localiser)
    path = path / WEIGHTS_FILE if path.is_dir() else path
    if not path.is_file():
        parser.error(f"--localiser: no {WEIGHTS_FILE} at {path}")
    episodes = list_episodes(args.dataset)
    if not episodes:
        parser.error(f"--dataset: no episodes in {args.dataset}")
    try:
        config = stored_config(path)
    except Exception as exc:  # safetensors raises its own error type for a file that is not one
        parser.error(f"--localiser: {path} is not a safetensors file ({exc})")
    changes = {"frame": args.frame} if args.frame else {}
    if args.peak_window is not None:
        if args.peak_window < 0:
            parser.error(f"--peak-window: expected >= 0, got {args.peak_window}")
        changes["peak_window"] = args.peak_window
    config = dataclasses.replace(config, **changes)
    frame = config.frame
    net = load_localiser(path, config)
    train, held = split_paths(episodes, args.seed)
    held = {"held-out": held, "train": train, "all": episodes}[args.split][:args.max_episodes]
    doc = {"localiser": str(path), "frame": frame, "peak_window": config.peak_window,
           "cube_keypoints": config.cube_keypoints, "dataset": args.dataset, "split": args.split,
           f"{args.split.replace('-', '_')}_episodes": len(held)}
    print(f"{path} ({frame} frame, peak window {config.peak_window}) on {len(held)} {args.split} episodes of "
          f"{args.dataset}, every step")
    print("| reading | class | share % | mean mm | median mm | p90 mm |\n|---|---|---|---|---|---|")
    with torch.no_grad():
        fk = ArmKinematics().fk_tcp
        for reading, memory in MEMORY_MODES.items():
            errs, classes, wrong = zip(*(located_errors(net, ep, args.camera, frame, fk, memory)
                                         for ep in tqdm(held, desc=reading, unit="ep", mininterval=5)))
            vectors = np.concatenate(errs)
            doc[reading] = summarise(np.linalg.norm(vectors, axis=-1), np.concatenate(classes))
            doc[reading + " confused"] = confusion_summary(wrong)
            doc[reading + " first frame"] = {"mean_mm_per_cube": np.mean([np.linalg.norm(e[0], axis=-1) for e in errs],
                                                                        axis=0).tolist()}
            doc[reading + " per axis"] = {"mean_abs_xyz_mm": np.abs(vectors).mean((0, 1)).tolist(),
                                          "mean_xyz_mm": vectors.mean((0, 1)).tolist()}
            for r in doc[reading]:
                if r["samples"]:
                    print(f"| {reading} | {r['class']} | {100 * r['share']:.1f} | {r['mean']:.2f} | "
                          f"{r['median']:.2f} | {r['p90']:.2f} |")
    if frame == "image":
        with torch.no_grad():
            px, z_mm, true_z_mm, classes = (
                np.concatenate(x) for x in zip(*(image_reading_errors(net, ep, args.camera)
                                                 for ep in tqdm(held, desc="pixels", unit="ep", mininterval=5))))
        doc["pixel error px"] = summarise(px, classes)
        doc["height error mm"] = summarise(np.abs(z_mm), classes)
        doc["position error at the true height mm"] = summarise(true_z_mm, classes)
        print("| part | class | share % | mean | median | p90 |\n|---|---|---|---|---|---|")
        for part in ("pixel error px", "height error mm", "position error at the true height mm"):
            for r in doc[part]:
                if r["samples"]:
                    print(f"| {part} | {r['class']} | {100 * r['share']:.1f} | {r['mean']:.2f} | {r['median']:.2f} | "
                          f"{r['p90']:.2f} |")
    for reading in MEMORY_MODES:
        axes = doc[reading + " per axis"]["mean_abs_xyz_mm"]
        c = doc[reading + " confused"]
        print(f"{reading}: mean |error| per axis x {axes[0]:.2f}, y {axes[1]:.2f}, z {axes[2]:.2f} mm; a cube read "
              f"nearer another cube in {100 * c['frames']:.2f} % of frames, {100 * c['first_frames']:.0f} % of "
              f"first frames, {100 * c['episodes']:.0f} % of episodes; first-frame error per cube "
              + ", ".join(f"{e:.1f}" for e in doc[reading + " first frame"]["mean_mm_per_cube"]) + " mm")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
