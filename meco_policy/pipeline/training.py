"""The training loop of MECo-WAM: data-parallel setup, optimiser and schedule, checkpoints, resume, metrics.

`train(cfg)` prepares the run's assets (dataset, tokenizer, frame cache: `run_assets`), builds the model and
optimiser, and runs the loop on rank 0 and any other torchrun ranks. Optimiser (the paper's): AdamW, weight decay
0.01, linear warm-up then cosine decay to 0 over `steps` or the time budget, whichever ends first, global grad-norm
clip 1.0, bf16 autocast on CUDA devices that support it (fp32 on CPU). A resumed run restores weights, optimizer,
scheduler, every rank's RNG states, the read-decay step and the sampler position, so without a time budget it
takes exactly the steps the uninterrupted run would have (a budget makes the LR follow the clock).
The command line is `python -m meco_policy.train` (`meco_policy/train.py`), which documents the run folder.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from meco_envs.progress import refresh_interval
from meco_policy.errors import TrainingDiverged
from meco_policy.model.configuration_meco import MecoConfig
from meco_policy.model.localiser import WEIGHTS_FILE as LOCALISER_FILE
from meco_policy.model.modeling_meco import MecoWAM, TrainBatch
from meco_policy.pipeline import checkpoint as ckpt_io
from meco_policy.pipeline import run_assets
from meco_policy.pipeline.atomic import atomic_write_json
from meco_policy.pipeline.configuration_policy import DATASET_FILE, PolicyConfig, TrainConfig, absent_field_values
from meco_policy.pipeline.distributed import (
    DistInfo, agree, barrier, gather_rng_states, mean_logs, most_over_ranks, pack_rng, seed_process, set_rng_state,
    set_threads, setup_distributed, unpack_rng,
)
from meco_policy.pipeline.encoders import TOKENIZER_CONFIG_FILE, TOKENIZER_FILE
from meco_policy.pipeline.frame_cache import CacheError, FrameCache, file_hash
from meco_policy.pipeline.loss_curve import plot_loss_curve
from meco_policy.pipeline.metrics_log import METRICS_FILE, MetricsLog
from meco_policy.pipeline.localiser_training import LOG_FILE as LOCALISER_LOG_FILE
from meco_policy.pipeline.localiser_training import summary_line
from meco_policy.pipeline.normalization import Normalizer
from meco_policy.pipeline.object_inputs import TrainingObjects, training_objects
from meco_policy.pipeline.windows import (
    ShardedSampler, WindowIndex, as_train_batch, split_episodes, window_index, window_tensors,
)

CURVE_FILE = "loss_curve.png"
TRAIN_CONFIG_FILE = "train_config.json"


# ------------------------------------------------------------------------------------------ schedules
def lr_factor(step: int, total: int, warmup: int, budget_fraction: float = 0.0) -> float:
    """LR multiplier: linear warm-up over `warmup` steps, then cosine from 1 to 0.

    The cosine's progress is the larger of the steps done (of `total`) and `budget_fraction`, the share of the
    time budget used, so a budget-stopped run still ends its anneal instead of stopping at a high LR.
    """
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, max((step - warmup) / max(1, total - warmup), budget_fraction))
    return 0.5 * (1.0 + math.cos(math.pi * progress))


@dataclass
class BudgetClock:
    """The share of the time budget used so far (agreed over ranks), which the LR schedule reads."""

    fraction: float = 0.0


def schedule_step(step: int, total: int, clock: BudgetClock) -> int:
    """The step the read-edge decay reads: the steps done, or the budget's share of `total` if that is ahead."""
    return max(step, int(clock.fraction * total))


def build_optimizer(model: torch.nn.Module, cfg: TrainConfig, clock: BudgetClock | None = None):
    """AdamW with no decay on norms, biases and embeddings-free scalars; LambdaLR warm-up + cosine.

    The fused AdamW kernel (one pass over each parameter instead of a dozen elementwise ops) makes a tiny-preset
    step about 6 % cheaper on one CPU thread (`benchmarks/bench_train_step.py --optimizer`)."""
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            (no_decay if p.ndim < 2 else decay).append(p)
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    opt = torch.optim.AdamW(groups, lr=cfg.lr, betas=(0.9, 0.95), fused=True)
    clock = clock or BudgetClock()
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: lr_factor(s, cfg.steps, cfg.warmup_steps, clock.fraction))
    return opt, sched


# ------------------------------------------------------------------------------------------ the loop
@dataclass(frozen=True)
class TrainResult:
    """What a finished (or budget-stopped) run left behind."""

    run_dir: Path
    checkpoint: Path
    steps_done: int
    final_loss: float
    stopped_early: bool
    elapsed_s: float
    model: torch.nn.Module = dataclasses.field(repr=False, compare=False, default=None)
    interrupted: bool = False
    """Stopped by SIGINT/SIGTERM (not by the step count or the time budget)."""
    budget_s: float | None = None
    """The loop's time budget, summed over resumes (`TrainConfig.loop_budget_s`); None: none."""


class _StopFlag:
    """Set by SIGINT/SIGTERM so the loop can checkpoint at the next step boundary."""

    def __init__(self) -> None:
        self.set = False
        self._old = {}

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread (e.g. a test harness); signals stay as they are
                pass
        return self

    def _handle(self, signum, frame) -> None:
        # First signal: finish the step and checkpoint. A second one acts as usual (e.g. KeyboardInterrupt).
        self.set = True
        for sig, handler in self._old.items():
            signal.signal(sig, handler)

    def __exit__(self, *exc) -> None:
        for sig, handler in self._old.items():
            signal.signal(sig, handler)


def _autocast(device: torch.device):
    if device.type == "cuda" and torch.cuda.is_bf16_supported():
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return torch.autocast("cpu", enabled=False)


@dataclass
class _Session:
    """Objects the loop works on, built by `_setup`."""

    cfg: TrainConfig
    info: DistInfo
    run_dir: Path
    assets: "TrainingAssets"
    model: torch.nn.Module
    wrapped: torch.nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    clock: BudgetClock
    sampler: ShardedSampler
    train_index: WindowIndex
    start_step: int
    elapsed_s: float
    ema: torch.nn.Module | None = None
    threads_after_localiser: int | None = None  # the WAM's threads once the localiser's process is done
    started_at: float = 0.0  # when `train` began (time.monotonic s): `deadline_min` counts from it


def _deployable_weights(s: "_Session") -> dict[str, torch.Tensor]:
    """The weights a checkpoint deploys: the EMA copy when EMA is on, else the raw model's."""
    return (s.ema.module if s.ema is not None else s.model).state_dict()


def _save(s: _Session, step: int, elapsed_s: float) -> Path:
    """Checkpoint after `step` steps (collective: every rank must call it).

    Raises:
        TrainingDiverged: the weights hold NaN/inf (identical on every rank, so every rank raises).
    """
    bad = ckpt_io.non_finite_tensors(s.model.state_dict())
    if bad:
        raise TrainingDiverged(f"training diverged by step {step}: {len(bad)} weight tensors hold NaN or inf "
                               f"(e.g. {bad[:3]}); no checkpoint was written. Lower --lr (now {s.cfg.lr})")
    rngs = [pack_rng(r) for r in gather_rng_states(s.info)]
    path = s.run_dir / ckpt_io.CHECKPOINTS_DIR / f"step_{step:06d}"
    if s.info.is_main:
        state = {
            "step": step, "elapsed_s": elapsed_s, "world_size": s.info.world_size, "rng": rngs,
            "optimizer": s.optimizer.state_dict(), "scheduler": s.scheduler.state_dict(),
            "sampler": s.sampler.state_dict(),
        }
        if s.ema is not None:  # model.safetensors holds the EMA weights; resume needs the raw ones too
            state["raw_model"] = {k: v.detach().cpu() for k, v in s.model.state_dict().items()}
            state["ema_updates"] = int(s.ema.n_averaged)
        ckpt_io.save_checkpoint(path, _deployable_weights(s), checkpoint_config(s.assets, s.cfg, step),
                                s.assets.normalizer.to_dict(), training_state=state,
                                extra_files=s.assets.extra_files())
        ckpt_io.set_latest(s.run_dir, path)
        ckpt_io.prune_checkpoints(s.run_dir, s.cfg.keep_checkpoints)
    barrier(s.info)
    return path


def _check_finite(s: _Session, step: int, loss: torch.Tensor, grad_norm: torch.Tensor) -> None:
    """Raise `TrainingDiverged` on every rank if any rank's loss or gradient norm at `step` is NaN/inf."""
    loss_f, grad_f = float(loss.detach()), float(grad_norm)
    if agree(not (math.isfinite(loss_f) and math.isfinite(grad_f)), s.info):
        raise TrainingDiverged(
            f"training diverged at step {step} of {s.cfg.steps}: loss {loss_f}, grad norm {grad_f}; no checkpoint "
            f"was written from these weights (checkpoints already in {s.run_dir / ckpt_io.CHECKPOINTS_DIR} are "
            f"kept). Lower --lr (now {s.cfg.lr}) or --grad-clip (now {s.cfg.grad_clip})")


def _run_loop(s: _Session, quiet: bool) -> TrainResult:
    cfg, info = s.cfg, s.info
    metrics = MetricsLog(s.run_dir / METRICS_FILE, s.start_step if cfg.resume else None) if info.is_main else None
    bar = tqdm(total=cfg.steps, initial=s.start_step, disable=quiet or not info.is_main, dynamic_ncols=True,
               mininterval=refresh_interval())
    t_start, window_t, window_logs = time.monotonic(), time.monotonic(), []
    step, loss_value, stopped, path, interrupted = s.start_step, float("nan"), False, None, False
    budget_s = _loop_budget(s, quiet)
    if budget_s is not None:
        s.clock.fraction = s.elapsed_s / budget_s
    with _StopFlag() as flag, bar:  # the bar closes (ends its line) before an error message is printed
        while step < cfg.steps:
            rows = s.sampler.next_rows()
            batch = as_train_batch(window_tensors(s.assets.cache, s.train_index, rows, s.assets.normalizer,
                                                  s.assets.keyframe_offsets, s.assets.horizon, s.assets.objects),
                                   info.device)
            with _autocast(info.device):
                loss, logs = model_step(s.wrapped, batch, schedule_step(step, cfg.steps, s.clock), cfg.action_windows)
            s.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(s.model.parameters(), cfg.grad_clip)
            _check_finite(s, step + 1, loss, grad_norm)  # before the step: the weights are still finite
            s.optimizer.step()
            # every rank takes the longest elapsed time, so the LR and the stop agree
            signalled, elapsed = most_over_ranks([float(flag.set), s.elapsed_s + time.monotonic() - t_start], info)
            if budget_s is not None:
                s.clock.fraction = elapsed / budget_s
            s.scheduler.step()
            if s.ema is not None:
                s.ema.update_parameters(s.model)
            step += 1
            loss_value = float(loss.detach())
            window_logs.append({**logs, "loss": loss_value, "grad_norm": float(grad_norm)})
            stop = bool(signalled) or (budget_s is not None and elapsed >= budget_s)
            if step % cfg.log_every == 0 or step == cfg.steps or stop:
                mean = mean_logs({k: float(np.mean([w[k] for w in window_logs])) for k in window_logs[0]}, info)
                now = time.monotonic()
                record = {"step": step, "lr": s.scheduler.get_last_lr()[0], "elapsed_s": elapsed,
                          "steps_per_s": len(window_logs) / max(1e-9, now - window_t), **mean}
                window_t, window_logs = now, []
                if metrics:
                    metrics.write(record)
                bar.set_postfix({k: f"{v:.3g}" for k, v in mean.items() if k != "grad_norm"}, refresh=False)
            bar.update(1)
            reclaim_localiser_core(s)
            if (step == cfg.steps or stop) and s.assets.localiser_job is not None:
                _finish_localiser(s.assets.localiser_job, interrupted=flag.set, quiet=quiet)
            if step % cfg.ckpt_every == 0 or step == cfg.steps or stop:
                path = _save(s, step, elapsed)
            if stop:
                stopped, interrupted = True, flag.set
                break
    bar.close()
    if path is None:  # nothing left to train (resumed a finished run): point at the latest checkpoint
        path = ckpt_io.resolve_checkpoint(s.run_dir)
    elapsed = s.elapsed_s + time.monotonic() - t_start
    if info.is_main:
        plot_loss_curve(s.run_dir / METRICS_FILE, s.run_dir / CURVE_FILE)
    return TrainResult(s.run_dir, path, step, loss_value, stopped, elapsed,
                       s.ema.module if s.ema is not None else s.model, interrupted, budget_s)


def _loop_budget(s: _Session, quiet: bool) -> float | None:
    """The loop's budget (s), the same on every rank (the slowest rank's setup counts); says when the deadline
    cuts it below `time_budget_min`."""
    cfg = s.cfg
    setup_s = most_over_ranks([time.monotonic() - s.started_at], s.info)[0]
    budget_s = cfg.loop_budget_s(setup_s, s.elapsed_s)
    full_s = None if cfg.time_budget_min is None else 60.0 * cfg.time_budget_min
    if budget_s is not None and budget_s != full_s and s.info.is_main and not quiet:
        print(f"deadline {cfg.deadline_min:g} min: {setup_s / 60:.1f} min of setup and a "
              f"{cfg.eval_reserve_s() / 60:.1f} min evaluation reserve leave the optimisation "
              f"{(budget_s - s.elapsed_s) / 60:.1f} min" + (f" (time budget {cfg.time_budget_min:g})" if full_s else ""))
    return budget_s


def reclaim_localiser_core(s: _Session) -> bool:
    """Give the WAM back the thread it lent the localiser's process once that process is done."""
    if not s.threads_after_localiser or s.assets.localiser_job.running:
        return False
    torch.set_num_threads(s.threads_after_localiser)
    s.threads_after_localiser = None
    return True


def _finish_localiser(job: run_assets.LocaliserJob, interrupted: bool, quiet: bool) -> None:
    """Before the final checkpoint: wait for the localiser trained beside the WAM (stop it on a signal)."""
    if interrupted:
        if job.running and not quiet:
            print("localiser: stopped unfinished (the next run trains it again)")
        job.stop()
        return
    if job.running and not quiet:
        print("waiting for the localiser, training beside the WAM, to finish its budget")
    elif job.trained_by is not None and not quiet:
        print(f"waiting for the localiser another run is training (pid {job.trained_by})")
    folder = job.wait()
    log = json.loads((folder / LOCALISER_LOG_FILE).read_text())
    if not quiet and log.get("held_out_mm"):
        print(summary_line(log))


# ------------------------------------------------------------------------------------------ setup
@dataclass
class TrainingAssets:
    """Data-side objects shared by all ranks: the frame cache, splits, stats and encoder files."""

    model_config: MecoConfig
    cache: FrameCache
    normalizer: Normalizer
    train_episodes: list[int]
    held_episodes: list[int]
    tokenizer_dir: Path
    tokenizer_hash: str
    camera: str
    localiser_dir: Path | None = None
    objects: TrainingObjects | None = None
    localiser_job: run_assets.LocaliserJob | None = None

    @property
    def keyframe_offsets(self) -> tuple[int, ...]:
        return (0, *self.model_config.slots.keyframes)

    @property
    def horizon(self) -> int:
        return self.model_config.slots.horizon

    def extra_files(self) -> dict[str, Path]:
        """The frozen tokenizer's (and localiser's) files, copied into every checkpoint so it is self-contained."""
        files = {name: self.tokenizer_dir / name for name in (TOKENIZER_FILE, TOKENIZER_CONFIG_FILE)}
        if self.localiser_dir is not None and (self.localiser_dir / LOCALISER_FILE).is_file():
            files.update({name: self.localiser_dir / name for name in (LOCALISER_FILE, LOCALISER_LOG_FILE)})
        return files


def model_config_for(cfg: TrainConfig) -> MecoConfig:
    """The model config of a run: preset + variant + overrides; S_decay defaults to half the steps."""
    overrides = cfg.overrides
    if not any(k == "read" or k.startswith("read.") for k in overrides):
        # the paper's "first half of training"; under a time budget, half the budget (schedule_step)
        overrides["read.decay_steps"] = max(1, cfg.steps // 2)
    return MecoConfig.create(cfg.preset, cfg.variant, **overrides)


def prepare_assets(cfg: TrainConfig, info: DistInfo, quiet: bool = False,
                   localiser_end_by: float | None = None) -> TrainingAssets:
    """Dataset, tokenizer and frame cache, built on rank 0 when missing and loaded on every rank; a localiser
    trained beside the WAM ends by `localiser_end_by` (a `time.time()` instant; None: its own budget)."""
    model_cfg = model_config_for(cfg)
    source = Path(cfg.dataset_dir())
    dataset = run_assets.episode_dir(source)  # a LeRobot v3 dataset trains from its converted copy
    camera = PolicyConfig().camera
    if info.is_main:
        run_assets.ensure_dataset(source, cfg.env, cfg.episodes, cfg.seed, quiet=quiet, place_noise_m=cfg.place_noise_m)
        model_cfg = run_assets.resolve_localiser_frame(model_cfg, dataset, camera)
        run_assets.check_teacher_input(dataset, model_cfg, camera)  # before the tokenizer is trained
        run_assets.ensure_tokenizer(dataset, model_cfg, camera, cfg.tokenizer_steps, cfg.seed,
                                    cfg.tokenizer_batch_size, quiet=quiet)
        run_assets.dataset_cache(dataset, model_cfg, camera, cfg.tokenizer_steps)
        if model_cfg.localiser.enabled and not model_cfg.localiser.train_beside_wam:
            run_assets.ensure_localiser(dataset, model_cfg, camera, cfg.seed, quiet=quiet)
    barrier(info)
    model_cfg = run_assets.resolve_localiser_frame(model_cfg, dataset, camera)  # every rank reads the same files
    tok_dir = run_assets.tokenizer_dir(dataset, model_cfg, cfg.tokenizer_steps)
    cache = run_assets.dataset_cache(dataset, model_cfg, camera, cfg.tokenizer_steps)
    if (model_cfg.loss.state > 0 or model_cfg.localiser.enabled) and cache.cube_targets.shape[1] == 0:
        raise CacheError(
            f"{dataset}: the state head (loss.state > 0) and the localiser need obs/environment_state, which some "
            "episodes lack; re-collect with `python -m meco_envs.collect` or set loss.state to 0 and "
            "localiser.enabled to false")
    train_eps, held_eps = split_episodes(cache.num_episodes, cfg.holdout_episodes, cfg.seed)
    rows = np.concatenate([np.arange(cache.episode_start[e], cache.episode_start[e] + cache.episode_length[e])
                           for e in train_eps])
    normalizer = Normalizer.fit(cache.agent_pos[rows].numpy(), cache.action[rows].numpy())
    loc_dir, job = None, None
    if model_cfg.localiser.enabled:
        loc_dir = run_assets.localiser_dir(dataset, model_cfg, cfg.seed)
        if info.is_main:  # trained beside the WAM when missing; already there otherwise
            job = run_assets.LocaliserJob(dataset, model_cfg, camera, cfg.seed, end_by=localiser_end_by)
    return TrainingAssets(model_cfg, cache, normalizer, train_eps, held_eps, tok_dir,
                          file_hash(tok_dir / TOKENIZER_FILE), camera, loc_dir, training_objects(model_cfg, cache.tasks),
                          job)


def checkpoint_config(assets: TrainingAssets, cfg: TrainConfig, step: int) -> dict:
    """config.json of a checkpoint: enough to rebuild the model, tokenizer and policy."""
    return {
        "model": assets.model_config.to_dict(),
        "policy": dataclasses.asdict(PolicyConfig(camera=assets.camera)),
        "tokenizer_file": TOKENIZER_FILE, "tokenizer_hash": assets.tokenizer_hash,
        "tasks": sorted(set(assets.cache.tasks)), "env": cfg.env, "variant": cfg.variant, "preset": cfg.preset,
        "step": step, "train": dataclasses.asdict(cfg),
        "held_out_episode_index": [assets.cache.episode_index[e] for e in assets.held_episodes],
    }


def model_step(model: torch.nn.Module, batch: TrainBatch, step: int,
               action_only: int = 0) -> tuple[torch.Tensor, dict[str, float]]:
    """One forward pass: the total loss and the scalars to log (loss components, read probability).

    The batch's last `action_only` windows train only the action path."""
    out = model(batch, step, action_only=action_only) if action_only else model(batch, step)
    return out.loss, {k: float(v) for k, v in out.components.items()}


def _check_resume_compatible(saved: dict, cfg: TrainConfig) -> None:
    fixed = ("preset", "variant", "model_overrides", "batch_size", "seed", "dataset", "env", "lr", "ema_decay",
             "weight_decay", "warmup_steps", "holdout_episodes", "place_noise_m", "action_windows")
    saved = absent_field_values() | saved  # a run that predates a field trained as the code did then
    changed = [f"{k}: checkpoint {saved[k]!r} vs now {getattr(cfg, k)!r}" for k in fixed if saved[k] != getattr(cfg, k)]
    if changed:
        raise ckpt_io.CheckpointMismatch("cannot resume with a different setup: " + "; ".join(changed))


def _localiser_end_by(cfg: TrainConfig, started_at: float) -> float | None:
    """The `time.time()` instant by which a localiser trained beside the WAM must end so the closing evaluation
    still fits `deadline_min`: the WAM waits for it before its final checkpoint."""
    end_s = cfg.training_end_s()
    return None if end_s is None else time.time() + started_at + end_s - time.monotonic()


def _setup(cfg: TrainConfig, info: DistInfo, quiet: bool, started_at: float) -> _Session:
    run_dir = Path(cfg.out_dir())
    if info.is_main:  # what a kill during a checkpoint write leaves behind
        for stale in ckpt_io.remove_stale_temporaries(run_dir):
            warnings.warn(f"removed {stale}, left by a checkpoint write that did not finish",
                          ckpt_io.CheckpointWarning, stacklevel=2)
    barrier(info)
    resume = ckpt_io.load_resumable(run_dir) if cfg.resume else None
    if cfg.resume and resume is None:
        warnings.warn(f"{run_dir} holds no intact checkpoint; --resume starts from step 0",
                      ckpt_io.CheckpointWarning, stacklevel=2)
    if not cfg.resume and ckpt_io.list_checkpoints(run_dir):
        raise ckpt_io.CheckpointMismatch(f"{run_dir} already holds checkpoints; pass --resume or another --out")
    if resume is not None:
        _check_resume_compatible(resume.config["train"], cfg)
    assets = prepare_assets(cfg, info, quiet, _localiser_end_by(cfg, started_at))
    torch.manual_seed(cfg.seed)  # identical initial weights on every rank
    model = MecoWAM(assets.model_config).to(info.device)
    clock = BudgetClock()
    optimizer, scheduler = build_optimizer(model, cfg, clock)
    train_index = window_index(assets.cache, assets.train_episodes)
    sampler = ShardedSampler(len(train_index), cfg.batch_size + cfg.action_windows, cfg.seed, info.rank,
                             info.world_size)
    seed_process(cfg.seed, info.rank)
    start_step, elapsed = 0, 0.0
    ema = None
    if cfg.ema_decay > 0:
        ema = torch.optim.swa_utils.AveragedModel(
            model, multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(cfg.ema_decay), use_buffers=True)
    if resume is not None:
        ts = resume.training_state
        if ema is not None:
            if "raw_model" not in ts:
                raise ckpt_io.CheckpointMismatch(f"{resume.path}: saved without EMA; resume with --ema-decay 0")
            ckpt_io.load_weights_strict(ema.module, resume.state_dict, str(resume.path))
            ema.n_averaged.fill_(int(ts["ema_updates"]))
            ckpt_io.load_weights_strict(model, ts["raw_model"], f"{resume.path} (raw weights)")
        else:
            ckpt_io.load_weights_strict(model, resume.state_dict, str(resume.path))
        optimizer.load_state_dict(ts["optimizer"])
        scheduler.load_state_dict(ts["scheduler"])
        sampler.load_state_dict(ts["sampler"])
        if ts["world_size"] != info.world_size:
            raise ckpt_io.CheckpointMismatch(f"saved with {ts['world_size']} processes, now {info.world_size}")
        set_rng_state(unpack_rng(ts["rng"][info.rank]))
        start_step, elapsed = int(ts["step"]), float(ts["elapsed_s"])
        assets.normalizer = Normalizer.from_dict(resume.normalization)  # exactly the stats trained with
    wrapped = model
    if info.world_size > 1:
        wrapped = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[info.device.index] if info.device.type == "cuda" else None,
            find_unused_parameters=True)  # e.g. the read-edge path is idle on steps with gamma_s = 0
    if info.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_json(run_dir / TRAIN_CONFIG_FILE, train_record(cfg, assets.model_config))
        episodes = run_assets.episode_dir(Path(cfg.dataset_dir()))
        atomic_write_json(run_dir / DATASET_FILE, run_assets.dataset_record(episodes))
    return _Session(cfg, info, run_dir, assets, model, wrapped, optimizer, scheduler, clock, sampler, train_index,
                    start_step, elapsed, ema, started_at=started_at)


def train_record(cfg: TrainConfig, model_cfg: MecoConfig) -> dict:
    """What `train_config.json` holds: `cfg`, with a ``localiser.frame='auto'`` override replaced by the frame it
    resolved to on this run's data, so the record names the frame the run used."""
    record = dataclasses.asdict(cfg)
    overrides = json.loads(cfg.model_overrides or "{}")
    if overrides.get("localiser.frame") == "auto":
        overrides["localiser.frame"] = model_cfg.localiser.frame
        record["model_overrides"] = json.dumps(overrides)
    return record


def train(cfg: TrainConfig, quiet: bool = False) -> TrainResult:
    """Run (or resume) training as configured; returns where the final checkpoint is."""
    started_at = time.monotonic()
    info = setup_distributed(cfg.device)
    set_threads(cfg.num_threads, int(os.environ.get("LOCAL_WORLD_SIZE", info.world_size)))
    session = _setup(cfg, info, quiet, started_at)
    job = session.assets.localiser_job
    if job is not None and job.running and cfg.num_threads == 0 and torch.get_num_threads() > 1:
        session.threads_after_localiser = torch.get_num_threads()
        torch.set_num_threads(torch.get_num_threads() - 1)  # the localiser's process has the other core
    try:
        result = _run_loop(session, quiet)
    finally:
        if job is not None:
            job.stop()  # no-op once joined; an error in the loop must not leave it running
    if info.is_main and not quiet:
        why = "time budget / signal" if result.stopped_early else "done"
        print(f"{why}: {result.steps_done} steps in {result.elapsed_s / 60:.1f} min, "
              f"loss {result.final_loss:.4f}, checkpoint {result.checkpoint}")
    return result
