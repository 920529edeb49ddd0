"""Configs of the policy wrapper, training, evaluation and the ablation sweep. Every default lives here, once.

The CLIs (`python -m meco_policy.train`, `.evaluate`) build their argparse options from these
dataclasses (`meco_policy.cli.add_dataclass_args`), so a default is never repeated on the command line side.
Invalid values raise `ConfigError`.
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from typing import Any

from meco_policy.errors import ConfigError


def _require(name: str, ok: bool, expected: str, got: Any) -> None:
    """Raise `ConfigError` naming field `name`, the `expected` range and the value `got` unless `ok`."""
    if not ok:
        raise ConfigError(f"{name}: expected {expected}, got {got!r}")


DATASET_FILE = "dataset.json"
"""Written into a run folder beside its config: the episode folder trained on and the expert version that
collected it (`run_assets.dataset_record`)."""


@dataclass
class PolicyConfig:
    """How the deployed model is run as a closed-loop policy.

    Attributes:
        n_action_steps: actions executed from each predicted chunk before re-planning
            (8 steps = 0.8 s at the 10 Hz control rate); must not exceed the chunk horizon.
        num_inference_steps: Euler steps of the action flow at inference.
        camera: the camera whose image is the visual context f0.
        device: torch device for inference.
        traced: sample chunks from a traced TorchScript graph of the deployed model (same numbers, far less
            Python overhead per op on a CPU; each new batch size costs a few seconds of tracing once).
            False runs the eager graph.
        ensemble_decay: ACT-style temporal ensembling: predict a chunk at every step and execute the
            weighted mean of every live chunk's action for this step, weights exp(-decay * i) with the
            oldest chunk at i = 0; None executes `n_action_steps` of each chunk instead. The default 0.02
            is the measured best (README recipe rows p1, p2; the privileged MLP: 70 % -> 93 %).
        object_source: where a model with the localiser gets the cube features of a0: ``pixels`` (its
            localiser, on the policy camera's image) or ``privileged`` (the simulator's
            ``obs["environment_state"]``; a diagnostic upper bound, not a pixel policy).
        noise_scale: std of the initial noise of the action flow. 1 samples the learned distribution; 0
            starts every chunk from the noise mean, so the same observation always gives the same chunk
            (temporal ensembling then averages chunks of one mode, not samples of several).
        cube_memory: with ``object_source='pixels'``, give the WAM each resting cube's running-mean localiser
            reading since it last moved instead of this frame's (`meco_policy.pipeline.object_memory`; grasped
            cubes are read as seen: following them with the tcp cost 6 SR points over 100 seeds). Off: over
            100 seeds it gave 82 % SR against 81 % without (f3, README).
        follow_grasp: with `cube_memory`, also fix a grasped cube in the tcp frame until the gripper opens
            (`CubeMemory(follow_grasp=True)`), so a carried cube is placed by the joints, not the image. Off: on
            the randomized stack it gave 24-36 % SR over the grasp rules tried, the memory alone 36 (r4, README).
        anchor_grasp: with `cube_memory`, fix a grasped cube on the tcp's approach axis (only its depth along
            it as read at the grasp) and keep a released cube where the tcp left it until it is read far away
            (`CubeMemory(anchor_grasp=True)`): the joints place the carried cube and the one it was put on. Off:
            32-36 % SR on the randomized stack over the grasp rules tried, the memory alone 36 (r4, README).
    """

    n_action_steps: int = 8
    num_inference_steps: int = 10
    camera: str = "front"
    device: str = "cpu"
    traced: bool = True
    ensemble_decay: float | None = 0.02
    object_source: str = "pixels"
    noise_scale: float = 1.0
    cube_memory: bool = False
    follow_grasp: bool = False
    anchor_grasp: bool = False

    def __post_init__(self) -> None:
        for name in ("follow_grasp", "anchor_grasp"):
            if getattr(self, name) and not self.cube_memory:
                raise ConfigError(f"{name}: the grasp is followed by the cube memory; set cube_memory too")
        if not (math.isfinite(self.noise_scale) and self.noise_scale >= 0):
            raise ConfigError(f"noise_scale: expected a finite value >= 0, got {self.noise_scale}")
        if self.object_source not in ("pixels", "privileged"):
            raise ConfigError(f"object_source: expected 'pixels' or 'privileged', got {self.object_source!r}")
        if self.n_action_steps < 1:
            raise ConfigError(f"n_action_steps: expected >= 1, got {self.n_action_steps}")
        if self.num_inference_steps < 1:
            raise ConfigError(f"num_inference_steps: expected >= 1, got {self.num_inference_steps}")
        if self.ensemble_decay is not None and not (math.isfinite(self.ensemble_decay) and self.ensemble_decay >= 0):
            raise ConfigError(f"ensemble_decay: expected None or a finite value >= 0, got {self.ensemble_decay}")


CPU_RECIPE: dict[str, Any] = {"slots.patch_size": 6, "slots.horizon": 16, "slots.keyframes": [4, 8, 16],
                               "tokenizer.kind": "pixels", "tokenizer.latent_channels": 48, "localiser.frame": "auto",
                               "localiser.start_share": 0.1}
"""Default model overrides of `TrainConfig`: 2x2 tokens a frame and 16-step chunks halve a ``tiny`` step's cost,
and steps per minute decide SR at this budget (README recipe rows p9 and p13: 24 % -> 44 % SR on exact poses
in the same 30 minutes). The pixels tokenizer has nothing to train and caches 1000 episodes in about 2 min
instead of 15 for the conv autoencoder, at the same SR (rows p19 and p16: 50 % and 52 % from pixels), so those
minutes go to the WAM. The localiser's frame is picked from the data (``auto``): the base frame under a fixed
camera, the image frame under a moving one (README recipe rows r2 and r3: 10 % -> 48 % SR on the randomized
stack with the same WAM weights). A tenth of each localiser batch comes from the episodes' first steps, where the
arm is at home (README, sort seed 2: 4 % -> 78 % SR with the same WAM weights)."""

RANDOMIZED_LOCALISER: dict[str, Any] = {"localiser.train_minutes": 40, "localiser.relit_copies": 1,
                                        "localiser.cube_keypoints": True, "localiser.map_loss": 0.03}
"""Localiser overrides added to `CPU_RECIPE` on the randomized ids (`default_overrides`): 40 minutes instead of 30,
and one more copy of every training frame re-rendered under a fresh scene draw. Swapped under t3-rand-meco's WAM
they gave 65.3 % SR over 150 held-out layouts against its own localiser's 50.0 % (exact McNemar p 4e-4), and
under t3-rand-fastwam's 66 % against 52 % over 100 (README, runs s48-t3m-loc40-relit and s48-t3f-loc40-relit);
timed from nothing: README, runs s49-t4-rand-meco and s49-t4-rand-fastwam. Then the cube keypoints with their map
loss (`LocaliserConfig.map_loss`): under s50-t5-rand-meco's WAM, 61.3 % over 150 layouts against 48.7 % for the
same 37-minute localiser without them (p 0.007; README, runs s51-loc-maploss and s51-loc-ctl); not yet timed from
nothing."""

BEFORE_THE_OVERRIDE: dict[str, Any] = {"localiser.start_share": 0.0, "localiser.train_minutes": 30.0,
                                       "localiser.relit_copies": 0, "localiser.cube_keypoints": False,
                                       "localiser.map_loss": 0.0}
"""Default overrides (`CPU_RECIPE`, `RANDOMIZED_LOCALISER`) added after runs were recorded, with the value a run
that does not name them had."""


@dataclass
class TrainConfig:
    """Everything `python -m meco_policy.train` needs. With no arguments it is the embedded default.

    The defaults are the issue's 60-minute budget on 2 CPU cores: 1000 demonstrations (about 2 min to
    collect; 2000 on the randomized ids, about 7), the frame cache (about 2 min with the pixels tokenizer of
    `CPU_RECIPE`; 3 for 2000), then 45 min of optimisation with the localiser training beside the WAM for its
    first 30 (on the randomized ids 40 after relighting its frames, `RANDOMIZED_LOCALISER`, cut to end by the
    deadline), then the 50-episode evaluation (about 4 min on 2 workers).

    Attributes:
        env: env id; demonstrations are collected from it when the dataset is missing.
        dataset: dataset folder; default `data/<env id>`, or `data/<env id>-place<mm>mm` with placement noise.
        episodes: demonstrations to collect when the dataset is missing; None: `default_episodes(env)`, 1000, or
            2000 on the randomized ids, whose localiser needs the layouts (README, run r8: 28 -> 50 % SR on the
            randomized stack against 1000, 56.5 min to the final checkpoint).
        place_noise_m: std (m) of the expert's placement offset when the demonstrations are collected
            (recovery data, `meco_envs.expert`); used only when the dataset is missing.
        preset: model preset (tiny / base / paper).
        variant: model variant (fastwam, +4d, +read, +geo, +tem, full-uniform, meco).
        model_overrides: JSON object of config overrides applied on top of the preset (tests shrink
            the model with it), e.g. '{"transformer.num_layers": 2}'. None: `default_overrides(env)`, the
            recipe's best on 2 CPU cores (`CPU_RECIPE`, plus `RANDOMIZED_LOCALISER` on the randomized ids); a
            value given replaces it (merge it in to keep it).
        steps: optimisation steps at most; the cosine schedule spans this many, or the time budget if that
            ends first. On 2 CPU cores the default budget ends first (recipe row p19: 13000 steps at batch
            16 took 26 min on one core), so the 45 minutes, not this cap, set the run's length there.
        batch_size: windows per step per process (the global batch is batch_size x world size). At a fixed
            time budget on CPU, 16 beat 32 (recipe rows p16 and p15: more, cheaper steps).
        action_windows: windows per step per process, beyond `batch_size`, that train only the action path,
            through the deployed graph (f0 and a0, then the chunk; `MecoWAM.action_only_velocity`). With no
            future video or 4D tokens, each costs roughly half a joint window at `CPU_RECIPE`'s 4 tokens a frame
            (`benchmarks/bench_train_step.py --action-windows`). They are skipped on steps where meco's g0 read
            edge is on. Not in the paper. At the default budget 48 raised stacking SR from 50 and 40 % to 72 and
            72 % (meco seeds 0 and 1, recipe rows a1 and a2) and fastwam's from 56 to 68 % (seed 0, a3).
        lr: peak AdamW learning rate. The paper trains with 1e-4 from a pretrained video prior; the
            tiny preset trains from scratch on CPU for a few thousand steps, where 1e-4 barely moves
            the loss, so the default is 1e-3 (a standard small-transformer rate).
        weight_decay: AdamW weight decay (the paper's 0.01).
        warmup_steps: linear warm-up before the cosine decay.
        grad_clip: max global gradient norm (the paper's 1.0).
        ema_decay: decay of an exponential moving average of the weights, which checkpoints deploy and
            evaluation uses (the raw weights travel in training_state.pt for --resume); 0 turns EMA off.
        seed: seeds data order, noise and parameter init.
        out: run folder; default `runs/<env>-<variant>-<preset>-s<seed>`.
        resume: continue the run in `out` from its latest checkpoint.
        time_budget_min: stop after this many wall-clock minutes of the optimisation loop (summed
            over resumes; collection, tokenizer training and caching are not counted) and
            checkpoint; None means no budget. The cosine decays over the budget too (the larger progress of
            steps and minutes wins), so a budget-stopped run ends at LR 0.
        deadline_min: wall-clock minutes for the whole command, from the start of `train` through the
            closing evaluation (collection, tokenizer and caches included). When what came before the loop and an
            evaluation reserve (`EVAL_RESERVE_S` per `eval_episodes`) leave less than `time_budget_min`, the
            loop's budget shrinks to fit, fixed as the loop starts so the cosine still ends at LR 0; None: no
            deadline. A localiser trained beside the WAM, which the WAM waits for, gets the same end: its budget is
            cut, as its training starts, to end by the deadline less the reserve. A run resumed counts from its own
            start. The default holds the issue's 60 minutes on a machine that collects slowly; on one that does
            not, 45 minutes of optimisation fit and it changes nothing.
        log_every: steps between metrics lines.
        ckpt_every: steps between checkpoints (one is always written at the end).
        keep_checkpoints: how many step checkpoints to keep on disk.
        holdout_episodes: fraction of episodes held out for validation (action MSE, video PSNR).
        tokenizer_steps: tokenizer training steps when the tokenizer is missing (about 0.2 s each at
            batch 16 on 2 idle cores for the tiny tokenizer, so the default costs ~2 min once per dataset;
            its reconstruction MSE on [-1, 1] pixels is below 0.01 after ~100 steps).
        tokenizer_batch_size: frames per tokenizer step.
        device: "auto" (CUDA if available), "cpu" or "cuda".
        num_threads: torch CPU threads per process; 0 means cores / processes.
        eval_episodes: closed-loop episodes the command line evaluates after training (seeds from
            `EvalConfig.seed`, disjoint from the collection seeds); 0 skips it.
    """

    env: str = "MecoStackCubes-v0"
    dataset: str | None = None
    episodes: int | None = None
    place_noise_m: float = 0.0
    preset: str = "tiny"
    variant: str = "meco"
    model_overrides: str | None = None
    steps: int = 40000
    batch_size: int = 16
    action_windows: int = 48
    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup_steps: int = 100
    grad_clip: float = 1.0
    ema_decay: float = 0.0
    seed: int = 0
    out: str | None = None
    resume: bool = False
    time_budget_min: float | None = 45.0
    deadline_min: float | None = 60.0
    log_every: int = 10
    ckpt_every: int = 500
    keep_checkpoints: int = 2
    holdout_episodes: float = 0.1
    tokenizer_steps: int = 500
    tokenizer_batch_size: int = 16
    device: str = "auto"
    num_threads: int = 0
    eval_episodes: int = 50

    def __post_init__(self) -> None:
        if self.episodes is None:
            self.episodes = default_episodes(self.env)
        if self.model_overrides is None:
            self.model_overrides = json.dumps(default_overrides(self.env))
        for name in ("steps", "batch_size", "log_every", "ckpt_every", "keep_checkpoints", "episodes",
                     "tokenizer_batch_size"):
            _require(name, getattr(self, name) >= 1, ">= 1", getattr(self, name))
        for name in ("eval_episodes", "warmup_steps", "num_threads", "tokenizer_steps", "action_windows"):
            _require(name, getattr(self, name) >= 0, ">= 0", getattr(self, name))
        for name in ("lr", "grad_clip"):  # nan and inf fail these comparisons or the isfinite
            _require(name, math.isfinite(getattr(self, name)) and getattr(self, name) > 0, "finite and > 0",
                     getattr(self, name))
        _require("weight_decay", math.isfinite(self.weight_decay) and self.weight_decay >= 0, "finite and >= 0",
                 self.weight_decay)
        _require("place_noise_m", math.isfinite(self.place_noise_m) and self.place_noise_m >= 0, "finite and >= 0",
                 self.place_noise_m)
        _require("ema_decay", 0.0 <= self.ema_decay < 1.0, "in [0, 1)", self.ema_decay)
        _require("holdout_episodes", 0.0 <= self.holdout_episodes < 1.0, "in [0, 1)", self.holdout_episodes)
        _require("time_budget_min", self.time_budget_min is None
                 or (math.isfinite(self.time_budget_min) and self.time_budget_min > 0),
                 "finite and > 0, or None", self.time_budget_min)
        _require("deadline_min", self.deadline_min is None
                 or (math.isfinite(self.deadline_min) and self.deadline_min > 0),
                 "finite and > 0, or None", self.deadline_min)
        _require("device", self.device in ("auto", "cpu", "cuda"), "auto, cpu or cuda", self.device)
        try:
            overrides = json.loads(self.model_overrides)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"model_overrides: expected a JSON object, got {self.model_overrides!r} ({exc})") from exc
        _require("model_overrides", isinstance(overrides, dict), "a JSON object", self.model_overrides)

    @property
    def overrides(self) -> dict[str, Any]:
        return json.loads(self.model_overrides)

    def loop_budget_s(self, setup_s: float, elapsed_before_s: float = 0.0) -> float | None:
        """The optimisation loop's time budget (s, summed over resumes like `time_budget_min`) once `setup_s`
        seconds of this command have gone before it and `elapsed_before_s` of optimisation before this start;
        None: no budget."""
        budget = None if self.time_budget_min is None else 60.0 * self.time_budget_min
        end_s = self.training_end_s()
        if end_s is None:
            return budget
        room = elapsed_before_s + end_s - setup_s
        room = max(room, elapsed_before_s + 1.0)  # past the deadline already: one step, then the checkpoint
        return room if budget is None else min(budget, room)

    def training_end_s(self) -> float | None:
        """Seconds from the command's start by which training, the loop and a localiser beside it, must end:
        `deadline_min` less the closing evaluation's reserve; None: no deadline."""
        if self.deadline_min is None:
            return None
        return 60.0 * self.deadline_min - self.eval_reserve_s()

    def eval_reserve_s(self) -> float:
        """Seconds kept back before the deadline for the closing evaluation."""
        return EVAL_RESERVE_S * self.eval_episodes

    def dataset_dir(self) -> str:
        if self.dataset:
            return self.dataset
        return f"data/{self.env}-place{self.place_noise_m * 1000:g}mm" if self.place_noise_m else f"data/{self.env}"

    def out_dir(self) -> str:
        slug = variant_slug(self.variant)
        return self.out or f"runs/{self.env}-{slug}-{self.preset}-s{self.seed}"


# What a field meant in a run made before it existed, where that differs from today's default.
_BEFORE_THE_FIELD: dict[str, Any] = {"action_windows": 0, "deadline_min": None}

EVAL_RESERVE_S = 6.0
"""Seconds per closing-evaluation episode that `TrainConfig.deadline_min` keeps free: 50 episodes on 2 workers
took 4.7 min on the slowest machine measured (t3-rand-meco) and 2.0 on the fastest (r11)."""


EPISODES = 1000
RANDOMIZED_EPISODES = 2000


def variant_slug(variant: str) -> str:
    """The variant's name as it goes into folder names (`+4d` -> `plus4d`)."""
    return variant.replace("+", "plus")


def is_randomized_id(env: str) -> bool:
    """Whether `env` is one of the randomized task ids (visual randomization and camera jitter)."""
    return "Randomized" in env


def default_episodes(env: str) -> int:
    """Demonstrations a run of `env` collects by default: `RANDOMIZED_EPISODES` on a randomized id, whose
    localiser learns from the layouts' variety, else `EPISODES`."""
    return RANDOMIZED_EPISODES if is_randomized_id(env) else EPISODES


def default_overrides(env: str) -> dict[str, Any]:
    """The model overrides a run of `env` trains with by default: `CPU_RECIPE`, and on a randomized id also
    `RANDOMIZED_LOCALISER`, whose localiser reads the layouts under changing light and camera."""
    return CPU_RECIPE | RANDOMIZED_LOCALISER if is_randomized_id(env) else dict(CPU_RECIPE)


def default_values(env: str | None = None) -> dict[str, Any]:
    """Today's default of every `TrainConfig` field, for a run of `env` (None: the default env)."""
    values = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
    env = env or values["env"]
    return values | {"episodes": default_episodes(env), "model_overrides": json.dumps(default_overrides(env))}


def absent_field_values() -> dict[str, Any]:
    """The value of every `TrainConfig` field for a run whose config predates it: what the code did before
    the field existed, which is not today's default for a field whose default has changed since."""
    return default_values() | _BEFORE_THE_FIELD


@dataclass
class EvalConfig:
    """What `python -m meco_policy.evaluate` runs.

    Attributes:
        ckpt: run folder or checkpoint folder.
        env: env id to evaluate in.
        episodes: number of evaluation episodes; episode i uses seed `seed + i`.
        seed: first env seed (disjoint from the collection seeds by default).
        workers: parallel envs (gymnasium async vector env when > 1).
        max_steps: per-episode step cap; None uses the env's registered limit.
        videos: how many rollouts to save as mp4.
        out: output folder; default `<ckpt>/eval/<env>`, or `<ckpt>/eval/<env>-priv` on the exact poses, so that
            the two evaluations of a run never overwrite each other.
        n_action_steps: override the checkpoint's re-planning interval.
        ensemble_decay: temporal ensembling of the executed actions (see `PolicyConfig.ensemble_decay`);
            None keeps the checkpoint's setting.
        chunked: execute `n_action_steps` of each chunk without temporal ensembling.
        object_source: for a model with the localiser, ``pixels`` (default) or ``privileged`` (the
            simulator's cube poses; see `PolicyConfig.object_source`).
        noise_scale: initial-noise std of the action flow (see `PolicyConfig.noise_scale`); None keeps the
            checkpoint's setting.
        num_inference_steps: Euler steps of the action flow (see `PolicyConfig.num_inference_steps`); None
            keeps the checkpoint's setting.
        cube_memory: see `PolicyConfig.cube_memory`; None keeps the checkpoint's setting.
        follow_grasp: see `PolicyConfig.follow_grasp`; None keeps the checkpoint's setting.
        anchor_grasp: see `PolicyConfig.anchor_grasp`; None keeps the checkpoint's setting.
        label: method name in the printed table.
    """

    ckpt: str = ""
    env: str = "MecoStackCubes-v0"
    episodes: int = 20
    seed: int = 100_000
    workers: int = 1
    max_steps: int | None = None
    videos: int = 3
    out: str | None = None
    n_action_steps: int | None = None
    ensemble_decay: float | None = None
    chunked: bool = False
    object_source: str | None = None
    noise_scale: float | None = None
    num_inference_steps: int | None = None
    cube_memory: bool | None = None
    follow_grasp: bool | None = None
    anchor_grasp: bool | None = None
    label: str | None = None

    def __post_init__(self) -> None:
        if self.chunked and self.ensemble_decay is not None:
            raise ConfigError("chunked and ensemble_decay: pick one (chunked turns temporal ensembling off)")
        if self.episodes < 1 or self.workers < 1:
            raise ConfigError(f"episodes and workers must be >= 1, got {self.episodes}, {self.workers}")
        if self.videos < 0:
            raise ConfigError(f"videos: expected >= 0, got {self.videos}")
        if self.num_inference_steps is not None and self.num_inference_steps < 1:
            raise ConfigError(f"num_inference_steps: expected None or >= 1, got {self.num_inference_steps}")


@dataclass
class AblateConfig:
    """One ablation sweep. Each run trains at `TrainConfig`'s budget (45 min of optimisation); the paper's budget is
    far larger. Every run at a seed reads one localiser, trained once per seed before or beside the runs, so the
    variants differ in the WAM alone and each gets the same cores. With the default 2 jobs on 2 cores, two runs
    (or a run and a localiser) go side by side on one thread each: 7 variants x 3 seeds take about 11 hours.

    Attributes:
        variants: comma-separated variant names.
        seeds: comma-separated training seeds.
        env: clean env id (training data and the "Clean" column).
        random_env: randomized env id for the "Random" column; "" derives `<env minus -v0>Randomized-v0`.
        dataset: dataset folder (collected when missing); default `data/<env>`.
        data_seed: collection seed of a missing dataset, fixed so that every run, on any machine, trains on the
            same demonstrations whichever seed comes first.
        steps, batch_size, action_windows, time_budget_min, lr, model_overrides, tokenizer_steps: training
            budget, identical for every run (see TrainConfig).
        eval_episodes: closed-loop episodes per env per run.
        eval_workers: parallel envs during evaluation.
        eval_max_steps: per-episode step cap; None = the env's limit.
        windows: held-out windows for the video/action metrics.
        num_threads: torch CPU threads of each training run; 0 means all cores with one job, one thread with more.
        jobs: runs (and localisers) trained side by side, each in its own process with its log in `<out>/logs/`;
            1 runs them in this process, one after another.
        out: sweep folder; runs go to `<out>/<variant>/s<seed>`.
        archive: folder that keeps a copy of each measured run's values as `<variant>-s<seed>.json`, read
            before the run folder, so a sweep can go on elsewhere after `out` is lost; "" keeps none.
    """

    variants: str = "fastwam,+4d,+read,+geo,+tem,full-uniform,meco"
    seeds: str = "0,1,2"
    env: str = "MecoStackCubes-v0"
    random_env: str = ""
    dataset: str | None = None
    data_seed: int = 0
    steps: int = TrainConfig.steps
    batch_size: int = TrainConfig.batch_size
    action_windows: int = TrainConfig.action_windows
    time_budget_min: float | None = TrainConfig.time_budget_min
    lr: float | None = None
    model_overrides: str | None = TrainConfig.model_overrides
    tokenizer_steps: int | None = None
    eval_episodes: int = TrainConfig.eval_episodes
    eval_workers: int = 2
    eval_max_steps: int | None = None
    windows: int = 64
    num_threads: int = 0
    jobs: int = 2
    out: str = "runs/ablation"
    archive: str = ""

    def __post_init__(self) -> None:
        for name in ("jobs", "eval_workers", "eval_episodes"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name}: expected >= 1, got {getattr(self, name)}")
        if self.num_threads < 0:
            raise ConfigError(f"num_threads: expected >= 0, got {self.num_threads}")

    def threads_per_run(self) -> int:
        """torch threads of each training run (0: all cores)."""
        return self.num_threads or (1 if self.jobs > 1 else 0)

    def eval_workers_per_run(self) -> int:
        """Evaluation envs of each run, so that side-by-side jobs do not take each other's cores."""
        return max(1, self.eval_workers // self.jobs)

    def variant_list(self) -> list[str]:
        return [v.strip() for v in self.variants.split(",") if v.strip()]

    def seed_list(self) -> list[int]:
        return [int(s) for s in self.seeds.split(",") if s.strip()]

    def random_env_id(self) -> str:
        return self.random_env or self.env.replace("-v0", "Randomized-v0")
