"""Localisation from pixels: how exactly the plan needs the cube poses, and how exactly a CNN reads them.

Three measurements on one dataset (held-out seeds from `EVAL_SEED`, disjoint from the data's):

1. the privileged baseline with Gaussian noise of sigma mm added to every cube position it reads, drawn
   afresh each step: the localisation accuracy the demonstrations' plan needs;
2. `meco_policy.model.localiser.CubeLocaliser` (here called PoseNet), a small CNN with a spatial soft-argmax, trained for ``--pose-minutes`` on one core to read
   the cube features (x, y, z, sin / cos of 4 yaw, `meco_policy.model.state_targets`) from the 96x96 front
   image: its error on held-out episodes (mm);
3. the privileged baseline reading PoseNet's poses instead of the simulator's: a pixel policy with a pose
   bottleneck (it sees the image and the joints, never ``environment_state``), SR over the held-out seeds.

It places the pixel gap: if (3) is near the privileged bound, localisation is learnable from these images
on this budget and the world model's recipe is what is missing; if (2) is far above the accuracy (1) needs,
the images (or the localiser) are.

Usage: python benchmarks/pose_from_pixels.py [--data data/pix/stack] [--env MecoStackCubes-v0]
       [--sigmas-mm 0 2 5 10] [--pose-minutes 15] [--eval-episodes 50] [--out benchmarks/results/pose]
       [--train-noise-mm 3] [--posenet benchmarks/results/pose/posenet.safetensors] [--no-pixels]
       python benchmarks/pose_from_pixels.py --table RESULTS.json ... [--readme README.md]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

import meco_envs  # noqa: E402
from meco_envs.collect import CollectConfig, collect  # noqa: E402
from meco_envs.dataset import LowDimEpisode, list_episodes, load_low_dim  # noqa: E402
from meco_policy.model.configuration_meco import LocaliserConfig  # noqa: E402
from meco_policy.model.localiser import CubeLocaliser, load_localiser, save_localiser  # noqa: E402
from meco_policy.model.state_targets import (  # noqa: E402
    CUBE_FIELDS,
    FEATURES_PER_CUBE,
    WORKSPACE_CENTER_M,
    WORKSPACE_SCALE_M,
)
from meco_policy.pipeline.episode_metrics import aggregate  # noqa: E402
from meco_policy.pipeline.evaluation import make_vec_factory, run_rollouts  # noqa: E402
from meco_policy.pipeline.localiser_training import (  # noqa: E402
    evaluate_localiser,
    load_localiser_frames,
    train_localiser,
)
from meco_policy.pipeline.privileged import PrivilegedConfig, train_privileged  # noqa: E402
from meco_policy.report import replace_block  # noqa: E402

POSE_MARKS = ("<!-- meco-pose:start -->", "<!-- meco-pose:end -->")
"""The README block `--table ... --readme README.md` rewrites."""
EVAL_SEED = 1_000_000
"""First held-out seed (as in benchmarks/learnability.py)."""
POSITION_SLICES = [slice(i * CUBE_FIELDS, i * CUBE_FIELDS + 3) for i in range(3)]
"""Where each cube's x, y, z sit in ``environment_state``."""


def add_position_noise(environment_state: np.ndarray, sigma_m: float, rng: np.random.Generator) -> np.ndarray:
    """A float32 copy of ``(..., 24)`` environment_state with Gaussian noise (sigma m) on every cube position."""
    state = np.array(environment_state, dtype=np.float32, copy=True)
    for s in POSITION_SLICES:
        state[..., s] += rng.normal(0.0, sigma_m, state[..., s].shape)
    return state


def features_to_state(features: np.ndarray) -> np.ndarray:
    """(B, 15) PoseNet output -> (B, 24) ``environment_state`` with the same positions and yaws (edge 0)."""
    f = features.reshape(len(features), 3, FEATURES_PER_CUBE)
    pos = f[..., :3] * np.array(WORKSPACE_SCALE_M) + np.array(WORKSPACE_CENTER_M)
    yaw = np.arctan2(f[..., 3], f[..., 4]) / 4.0
    state = np.zeros((len(features), 3, CUBE_FIELDS), dtype=np.float32)
    state[..., :3] = pos
    state[..., 3], state[..., 6] = np.cos(yaw / 2), np.sin(yaw / 2)  # yaw about z
    return state.reshape(len(features), 3 * CUBE_FIELDS)


class NoisyStatePolicy:
    """The privileged policy reading cube positions with Gaussian noise (sigma m) drawn each step."""

    def __init__(self, inner, sigma_m: float, seed: int = 0) -> None:
        self.inner, self.sigma_m = inner, sigma_m
        self._rng = np.random.default_rng(seed)

    def reset(self) -> None:
        self.inner.reset()

    def select_action(self, obs: dict) -> np.ndarray:
        state = add_position_noise(obs["environment_state"], self.sigma_m, self._rng)
        return self.inner.select_action({**obs, "environment_state": state})


class PoseBottleneckPolicy:
    """Pixels and joints -> PoseNet's cube poses -> the privileged policy (never reads the simulator's state)."""

    def __init__(self, net: CubeLocaliser, inner, camera: str = "front") -> None:
        self.net, self.inner, self.camera = net, inner, camera

    def reset(self) -> None:
        self.inner.reset()

    @torch.no_grad()
    def select_action(self, obs: dict) -> np.ndarray:
        pixels = np.asarray(obs["pixels"][self.camera])
        state = features_to_state(self.net.locate(pixels.reshape(-1, *pixels.shape[-3:])).numpy())
        return self.inner.select_action({"agent_pos": obs["agent_pos"], "environment_state": state,
                                         "task": obs["task"]})


def with_position_noise(episodes: list[LowDimEpisode], sigma_m: float, copies: int, seed: int) -> list[LowDimEpisode]:
    """`copies` versions of every episode with Gaussian noise (sigma m) on each step's cube positions."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(copies):
        for ep in episodes:
            out.append(ep._replace(environment_state=add_position_noise(ep.environment_state, sigma_m, rng)))
    return out


def _summary(results) -> dict:
    m = aggregate(results)
    return {k: m[k]["mean"] for k in ("success_rate", "progress_rate", "corrections", "completion_time")}


def results_table(paths: list[Path]) -> str:
    """Markdown table of the rows of several pose_from_pixels.json files."""
    lines = ["| env | privileged MLP trained on | it reads | PoseNet training | PoseNet error mean / p90 (mm) | SR % | PR % |",
             "|---|---|---|---|---|---|---|"]
    for path in paths:
        res = json.loads(Path(path).read_text())
        noise = res.get("privileged_train", {}).get("position_noise_mm", 0.0)
        trained = "exact poses" if not noise else f"poses + {noise:g} mm noise"
        pose = res.get("posenet", {})
        err = pose.get("val_mm")
        for name, row in res["rows"].items():
            reads = name.replace("privileged, position noise", "exact poses + noise")
            via_net = "PoseNet" in name
            e = f"{err['mean']:.1f} / {err['p90']:.1f}" if err and via_net else ""
            how = ""
            if via_net:
                how = f"{pose['train_s'] / 60:.0f} min, {pose['steps']} steps" if pose.get("train_s") else \
                    f"reused ({Path(pose['from']).parent.name})"
            lines.append(f"| {res['env_id']} | {trained} | {reads} | {how} | {e} | {row['success_rate']:.0f} | {row['progress_rate']:.0f} |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--table", nargs="*", default=None,
                   help="print the markdown table of these pose_from_pixels.json files and exit")
    p.add_argument("--readme", default=None, help="with --table: write the table into this file's pose block")
    p.add_argument("--data", default="data/pix/stack",
                   help="dataset folder with front pixels and environment_state; collected when it holds too few")
    p.add_argument("--workers", type=int, default=2, help="collection workers")
    p.add_argument("--env", default="MecoStackCubes-v0", help="env id of the evaluation")
    p.add_argument("--demos", type=int, default=1000, help="episodes of the dataset to use")
    p.add_argument("--val-episodes", type=int, default=50, help="last episodes held out for PoseNet's error")
    p.add_argument("--sigmas-mm", type=float, nargs="*", default=[0.0, 2.0, 5.0, 10.0])
    p.add_argument("--pose-minutes", type=float, default=15.0, help="PoseNet training wall time (min)")
    p.add_argument("--frame-every", type=int, default=2, help="train PoseNet on every n-th step")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--privileged-steps", type=int, default=PrivilegedConfig.steps)
    p.add_argument("--train-noise-mm", type=float, default=0.0,
                   help="train the privileged policy on copies of the data with this position noise (mm)")
    p.add_argument("--train-noise-copies", type=int, default=4, help="noisy copies of each episode")
    p.add_argument("--no-pixels", action="store_true", help="only the noise rows (no PoseNet)")
    p.add_argument("--posenet", default=None, help="a posenet.safetensors from an earlier run: reuse it instead of training")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="benchmarks/results/pose", help="results folder")
    args = p.parse_args()
    if args.table is not None:
        table = results_table([Path(t) for t in args.table])
        print(table)
        if args.readme:
            readme = Path(args.readme)
            readme.write_text(replace_block(readme.read_text(), table, POSE_MARKS))
        return
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    task = meco_envs.ENV_IDS[args.env]["task"]
    seeds = list(range(EVAL_SEED, EVAL_SEED + args.eval_episodes))
    result: dict = {"env_id": args.env, "dataset": args.data, "eval_seeds": [seeds[0], seeds[-1]], "rows": {}}

    def save() -> None:
        (out / "pose_from_pixels.json").write_text(json.dumps(result, indent=2))

    if not Path(args.data).exists() or len(list_episodes(args.data)) < args.demos:
        collect(CollectConfig(env_id=args.env, episodes=args.demos, out=args.data, workers=args.workers,
                              image_size=96, resume=Path(args.data).exists()))
    episodes = load_low_dim(args.data, limit=args.demos)
    if args.train_noise_mm > 0:
        episodes = with_position_noise(episodes, args.train_noise_mm / 1000.0, args.train_noise_copies, args.seed)
    policy, log = train_privileged(episodes, task, PrivilegedConfig(steps=args.privileged_steps, seed=args.seed))
    result["privileged_train"] = {**{k: log[k] for k in ("steps", "train_s", "loss", "episodes")},
                                  "position_noise_mm": args.train_noise_mm}
    state_env = make_vec_factory(args.env, None, "front", obs_type="state")
    for sigma_mm in args.sigmas_mm:
        results, _ = run_rollouts(state_env, NoisyStatePolicy(policy, sigma_mm / 1000.0, args.seed), seeds,
                                  workers=1, max_steps=10_000)
        result["rows"][f"privileged, position noise {sigma_mm:g} mm"] = _summary(results)
        print(f"noise {sigma_mm:g} mm: {result['rows'][f'privileged, position noise {sigma_mm:g} mm']}", flush=True)
        save()

    if args.no_pixels:
        return
    paths = list_episodes(args.data)[:args.demos]
    val = load_localiser_frames(paths[-args.val_episodes:], "front", 5)
    if args.posenet:
        net = load_localiser(Path(args.posenet), LocaliserConfig())
        pose_log = {"steps": None, "train_s": None, "from": args.posenet, "val_mm": evaluate_localiser(net, val)}
        result["posenet"] = {**pose_log, "val_frames": len(val[0])}
    else:
        train = load_localiser_frames(paths[:-args.val_episodes], "front", args.frame_every)
        cfg = LocaliserConfig(train_minutes=args.pose_minutes, batch_size=args.batch_size)
        net, pose_log = train_localiser(train, val, cfg, args.seed)
        pose_log["val_mm"] = pose_log.pop("held_out_mm")
        save_localiser(net, out / "posenet.safetensors")
        result["posenet"] = {**pose_log, "train_frames": len(train[0]), "val_frames": len(val[0])}
    print(f"posenet: {pose_log['steps']} steps, held-out error {pose_log['val_mm']} mm", flush=True)
    save()
    pixel_env = make_vec_factory(args.env, None, "front", obs_type="pixels_agent_pos")
    results, _ = run_rollouts(pixel_env, PoseBottleneckPolicy(net, policy), seeds, workers=1, max_steps=10_000)
    result["rows"]["pixels -> PoseNet -> privileged"] = _summary(results)
    print(f"pose bottleneck: {result['rows']['pixels -> PoseNet -> privileged']}", flush=True)
    save()



if __name__ == "__main__":
    main()
