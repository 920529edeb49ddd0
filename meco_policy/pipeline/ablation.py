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
from pathlib import Path

from meco_policy.errors import ConfigError
from meco_policy.pipeline.atomic import atomic_write_json
from meco_policy.pipeline.configuration_policy import AblateConfig, EvalConfig, TrainConfig, variant_slug
from meco_policy.pipeline.evaluation import evaluate
from meco_policy.pipeline.offline_metrics import offline_metrics
from meco_policy.pipeline.report_tables import ablation_markdown
from meco_policy.pipeline.run_assets import ensure_dataset
from meco_policy.pipeline.training import train


RUN_METRICS_FILE = "ablation_metrics.json"
"""A measured run's values, beside the sweep settings they were measured under."""

_NOT_MEASURED = ("variants", "seeds", "out", "archive", "eval_workers", "num_threads")
"""AblateConfig fields that do not change what a run's numbers mean."""


def _measured_under(cfg: AblateConfig) -> dict:
    return {k: v for k, v in dataclasses.asdict(cfg).items() if k not in _NOT_MEASURED}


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
                       time_budget_min=cfg.time_budget_min, out=str(run),
                       model_overrides=cfg.model_overrides, ckpt_every=max(1, cfg.steps // 4),
                       resume=(run / "checkpoints" / "latest").is_file(), num_threads=cfg.num_threads, **extra)


def run_one(cfg: AblateConfig, variant: str, seed: int, quiet: bool = True) -> dict:
    """Train (or finish) one run, then measure it, unless it was measured already; returns its metrics."""
    tcfg = _train_config(cfg, variant, seed)
    saved = _saved_metrics(cfg, variant, seed, Path(tcfg.out))
    if saved is not None:
        return saved
    result = train(tcfg, quiet=quiet)
    metrics = offline_metrics(result.run_dir, Path(tcfg.dataset_dir()), cfg.windows, seed, tcfg.tokenizer_steps)
    for column, env in (("sr_clean", cfg.env), ("sr_random", cfg.random_env_id())):
        res = evaluate(EvalConfig(ckpt=str(result.run_dir), env=env, episodes=cfg.eval_episodes,
                                  workers=cfg.eval_workers, max_steps=cfg.eval_max_steps, videos=1,
                                  label=variant), quiet=quiet)
        metrics[column] = res["success_rate"]["mean"]
    metrics["sr_avg"] = 0.5 * (metrics["sr_clean"] + metrics["sr_random"])
    metrics.update(variant=variant, seed=seed, steps=result.steps_done, train_minutes=result.elapsed_s / 60)
    record = {"measured_under": _measured_under(cfg), "metrics": metrics}
    for path in _metrics_files(cfg, variant, seed, result.run_dir):
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(path, record)
    return metrics


def ablate(cfg: AblateConfig, quiet: bool = True) -> dict:
    """Run the sweep; writes `<out>/ablation.json` and `<out>/ablation.md`; returns the JSON dict."""
    # every variant gets a seed before any gets two
    plan = [(v, s) for s in cfg.seed_list() for v in cfg.variant_list()]
    if plan:  # before any run, which would collect with its own training seed
        first = _train_config(cfg, *plan[0])
        ensure_dataset(Path(first.dataset_dir()), cfg.env, first.episodes, cfg.data_seed, quiet=quiet)
    runs = []
    for i, (variant, seed) in enumerate(plan, 1):
        if not quiet:
            print(f"ablation run {i}/{len(plan)}: {variant} seed {seed}", flush=True)
        runs.append(run_one(cfg, variant, seed, quiet))
    out = {"config": dataclasses.asdict(cfg), "runs": runs, "table_markdown": ablation_markdown(cfg, runs)}
    Path(cfg.out).mkdir(parents=True, exist_ok=True)
    atomic_write_json(Path(cfg.out) / "ablation.json", out)
    (Path(cfg.out) / "ablation.md").write_text(out["table_markdown"] + "\n")
    print(out["table_markdown"])
    return out
