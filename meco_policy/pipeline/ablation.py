"""The paper's ablation sweep: train every variant on the same data and budget over seeds, then measure each run.

Per (variant, seed) run: video PSNR / SSIM and action MSE (x10) on held-out windows (`offline_metrics`), and
closed-loop success on the clean env and its randomized twin (`evaluation`). `ablate` writes `<out>/ablation.json`
(per-run values too) and `<out>/ablation.md` (mean ± 95% CI over seeds, `report_tables.ablation_markdown`).
Each measured run also keeps its values in `<run>/ablation_metrics.json`, and with `archive` set a copy in
`<archive>/<variant>-s<seed>.json`: the same command, run again after a stop, finishes the interrupted run from its
checkpoint and measures each run once, and with the archive it goes on where the run folders are gone. The
command line is `python -m meco_policy.ablate`.
"""
from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import signal
import sys
import time
from pathlib import Path

from meco_policy.errors import ConfigError, SweepRunFailed
from meco_policy.pipeline.atomic import atomic_write_json
from meco_policy.pipeline.configuration_policy import AblateConfig, EvalConfig, TrainConfig, variant_slug
from meco_policy.pipeline.distributed import setup_distributed
from meco_policy.pipeline.evaluation import evaluate
from meco_policy.pipeline.frame_cache import CacheError
from meco_policy.pipeline.offline_metrics import offline_metrics
from meco_policy.pipeline.report_tables import ablation_markdown
from meco_policy.pipeline.run_assets import LocaliserJob, ensure_dataset
from meco_policy.pipeline.side_by_side import Task, run_side_by_side
from meco_policy.pipeline.training import prepare_assets, train


RUN_METRICS_FILE = "ablation_metrics.json"
"""A measured run's values, beside the sweep settings they were measured under."""

LOG_DIR = "logs"
"""Where, under the sweep folder, each run trained in its own process writes its output."""

_NOT_MEASURED = ("variants", "seeds", "out", "archive", "eval_workers", "num_threads", "jobs")
"""AblateConfig fields that do not change what a run's numbers mean (the threads each run trains on do)."""


def _measured_under(cfg: AblateConfig) -> dict:
    measured = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in _NOT_MEASURED}
    measured["threads_per_run"] = cfg.threads_per_run()
    return measured


def _metrics_files(cfg: AblateConfig, variant: str, seed: int, run: Path) -> list[Path]:
    """Where a run's values are kept: the archive copy first (when the sweep has one), then the run folder."""
    own = run / RUN_METRICS_FILE
    return [Path(cfg.archive) / f"{variant_slug(variant)}-s{seed}.json", own] if cfg.archive else [own]


def _saved_metrics(cfg: AblateConfig, variant: str, seed: int, run: Path) -> dict | None:
    """The run's saved values when it was measured under this sweep's settings; None when not measured yet."""
    path = next((p for p in _metrics_files(cfg, variant, seed, run) if p.is_file()), None)
    if path is None:
        return None
    try:
        saved = json.loads(path.read_text())
        measured_under, metrics = saved["measured_under"], saved["metrics"]
    except (ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"{path} is unreadable ({exc}); delete it to measure the run again") from exc
    changed = sorted(k for k, v in _measured_under(cfg).items() if measured_under.get(k) != v)
    if changed:
        raise ConfigError(f"{path} was measured with other {', '.join(changed)}; use another --out (and --archive) "
                          f"for these settings, or delete {path} to measure the run again")
    return metrics


def _train_config(cfg: AblateConfig, variant: str, seed: int) -> TrainConfig:
    extra = {k: v for k, v in (("lr", cfg.lr), ("tokenizer_steps", cfg.tokenizer_steps)) if v is not None}
    run = Path(cfg.out) / variant_slug(variant) / f"s{seed}"
    return TrainConfig(env=cfg.env, dataset=cfg.dataset, variant=variant, seed=seed, steps=cfg.steps,
                       batch_size=cfg.batch_size, action_windows=cfg.action_windows,
                       time_budget_min=cfg.time_budget_min, deadline_min=None, out=str(run),  # the same budget each
                       model_overrides=cfg.model_overrides, ckpt_every=max(1, cfg.steps // 4),
                       resume=(run / "checkpoints" / "latest").is_file(), num_threads=cfg.threads_per_run(), **extra)


def run_one(cfg: AblateConfig, variant: str, seed: int, quiet: bool = True) -> dict:
    """Train (or finish) one run, then measure it, unless it was measured already; returns its metrics."""
    tcfg = _train_config(cfg, variant, seed)
    saved = _saved_metrics(cfg, variant, seed, Path(tcfg.out))
    if saved is not None:
        return saved
    result = train(tcfg, quiet=quiet)
    if result.interrupted:  # measured only once it has had its whole budget
        raise SweepRunFailed(f"{variant} seed {seed} was stopped at step {result.steps_done}, before the end of its "
                             f"budget; the same command resumes it from {result.checkpoint}")
    metrics = offline_metrics(result.run_dir, Path(tcfg.dataset_dir()), cfg.windows, seed, tcfg.tokenizer_steps)
    for column, env in (("sr_clean", cfg.env), ("sr_random", cfg.random_env_id())):
        res = evaluate(EvalConfig(ckpt=str(result.run_dir), env=env, episodes=cfg.eval_episodes,
                                  workers=cfg.eval_workers_per_run(), max_steps=cfg.eval_max_steps, videos=1,
                                  label=variant), quiet=quiet)
        metrics[column] = res["success_rate"]["mean"]
    metrics["sr_avg"] = 0.5 * (metrics["sr_clean"] + metrics["sr_random"])
    metrics.update(variant=variant, seed=seed, steps=result.steps_done, train_minutes=result.elapsed_s / 60)
    record = {"measured_under": _measured_under(cfg), "metrics": metrics}
    for path in _metrics_files(cfg, variant, seed, result.run_dir):
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(path, record)
    return metrics


def _start_localiser(cfg: AblateConfig, variant: str, seed: int, quiet: bool) -> LocaliserJob | None:
    """Seed `seed`'s localiser, started as a run starts it (its own one-thread process) unless it is there; the
    first call also builds the tokenizer and frame cache that every run reads."""
    tcfg = _train_config(cfg, variant, seed)
    return prepare_assets(tcfg, setup_distributed(tcfg.device), quiet=quiet).localiser_job


def _run_in_own_process(cfg_dict: dict, variant: str, seed: int, log: str) -> None:
    """A side-by-side job: one run, with everything it prints (C libraries' output too) appended to `log`."""
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    sys.stdout.reconfigure(line_buffering=True)
    run_one(AblateConfig(**cfg_dict), variant, seed, quiet=False)


_THREAD_VARIABLES = ("OMP_NUM_THREADS", "LP_NUM_THREADS")
"""OpenMP's and Mesa's llvmpipe renderer's thread counts, which a process reads when it starts."""


class _LocaliserTask:
    def __init__(self, job: LocaliserJob | None) -> None:
        self.job = job

    @property
    def busy(self) -> bool:
        return self.job is not None and self.job.busy

    def finish(self) -> bool:
        try:
            if self.job is not None:
                self.job.wait()
        except CacheError as exc:
            print(f"localiser failed: {exc}", flush=True)
            return False
        return True

    def stop(self) -> None:
        if self.job is not None:
            self.job.stop()


class _RunTask:
    def __init__(self, cfg: AblateConfig, variant: str, seed: int, log: Path) -> None:
        log.parent.mkdir(parents=True, exist_ok=True)
        saved = {k: os.environ.get(k) for k in _THREAD_VARIABLES}
        try:  # read when the child starts: keep each job to its own cores
            if cfg.threads_per_run():
                os.environ.update(dict.fromkeys(_THREAD_VARIABLES, str(cfg.threads_per_run())))
            self.process = multiprocessing.get_context("spawn").Process(
                target=_run_in_own_process, args=(dataclasses.asdict(cfg), variant, seed, str(log)),
                name=f"meco-ablate-{variant_slug(variant)}-s{seed}")
            self.process.start()
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v

    @property
    def busy(self) -> bool:
        return self.process.is_alive()

    def finish(self) -> bool:
        self.process.join()
        return self.process.exitcode == 0

    def stop(self) -> None:
        if self.process.is_alive():
            os.kill(self.process.pid, signal.SIGINT)  # training checkpoints at its next step, then exits
            self.process.join(timeout=300)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join()


def _sweep_side_by_side(cfg: AblateConfig, pending: list[tuple[str, int]], quiet: bool) -> None:
    """Train and measure `pending` runs `cfg.jobs` at a time, each seed's localiser first; the values go to the
    runs' files. Raises SweepRunFailed naming the runs that failed, after the others are done."""
    tasks = []
    for seed in dict.fromkeys(s for _, s in pending):
        variants = [v for v, s in pending if s == seed]
        tasks.append(Task(f"localiser seed {seed}", lambda v=variants[0], s=seed: _LocaliserTask(
            _start_localiser(cfg, v, s, quiet))))
        for v in variants:
            log = Path(cfg.out) / LOG_DIR / f"{variant_slug(v)}-s{seed}.log"
            tasks.append(Task(f"{v} seed {seed} (log {log})", lambda v=v, s=seed, log=log: _RunTask(cfg, v, s, log)))
    failed = run_side_by_side(tasks, cfg.jobs)
    if failed:
        raise SweepRunFailed(f"{len(failed)} of the sweep's jobs failed: {'; '.join(failed)}; the others are "
                             "measured and saved, and the same command retries the failed ones")


def ablate(cfg: AblateConfig, quiet: bool = True) -> dict:
    """Run the sweep; writes `<out>/ablation.json` and `<out>/ablation.md`; returns the JSON dict."""
    # every variant gets a seed before any gets two
    plan = [(v, s) for s in cfg.seed_list() for v in cfg.variant_list()]
    if plan:  # before any run, which would collect with its own training seed
        first = _train_config(cfg, *plan[0])
        ensure_dataset(Path(first.dataset_dir()), cfg.env, first.episodes, cfg.data_seed, quiet=quiet)
    pending = [(v, s) for v, s in plan if _saved_metrics(cfg, v, s, Path(_train_config(cfg, v, s).out)) is None]
    if cfg.jobs > 1 and pending:
        _sweep_side_by_side(cfg, pending, quiet)
        pending = []  # each run's values are saved now, and read below
    localised = set()
    runs = []
    for i, (variant, seed) in enumerate(plan, 1):
        if not quiet:
            print(f"ablation run {i}/{len(plan)}: {variant} seed {seed}", flush=True)
        if (variant, seed) in pending and seed not in localised:  # before the seed's first run, which would
            job = _start_localiser(cfg, variant, seed, quiet)  # train it beside its WAM on half the cores
            if job is not None:
                job.wait()
            localised.add(seed)
        runs.append(run_one(cfg, variant, seed, quiet))
    out = {"config": dataclasses.asdict(cfg), "runs": runs, "table_markdown": ablation_markdown(cfg, runs)}
    Path(cfg.out).mkdir(parents=True, exist_ok=True)
    atomic_write_json(Path(cfg.out) / "ablation.json", out)
    (Path(cfg.out) / "ablation.md").write_text(out["table_markdown"] + "\n")
    print(out["table_markdown"])
    return out
