"""The paper's ablation sweep: train every variant on the same data and budget over seeds, then measure each run.

Per (variant, seed) run: video PSNR / SSIM and action MSE (x10) on held-out windows (`offline_metrics`), and
closed-loop success on the clean env and its randomized twin (`evaluation`). `ablate` writes `<out>/ablation.json`
(per-run values too) and `<out>/ablation.md` (mean ± 95% CI over seeds, `report_tables.ablation_markdown`).
The command line is `python -m meco_policy.ablate`.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

from meco_policy.pipeline.atomic import atomic_write_json
from meco_policy.pipeline.configuration_policy import AblateConfig, EvalConfig, TrainConfig
from meco_policy.pipeline.evaluation import evaluate
from meco_policy.pipeline.offline_metrics import offline_metrics
from meco_policy.pipeline.report_tables import ablation_markdown
from meco_policy.pipeline.training import train


def _train_config(cfg: AblateConfig, variant: str, seed: int) -> TrainConfig:
    extra = {k: v for k, v in (("lr", cfg.lr), ("tokenizer_steps", cfg.tokenizer_steps)) if v is not None}
    run = Path(cfg.out) / variant.replace("+", "plus") / f"s{seed}"
    return TrainConfig(env=cfg.env, dataset=cfg.dataset, variant=variant, seed=seed, steps=cfg.steps,
                       batch_size=cfg.batch_size, action_windows=cfg.action_windows,
                       time_budget_min=cfg.time_budget_min, out=str(run),
                       model_overrides=cfg.model_overrides, ckpt_every=max(1, cfg.steps // 4),
                       resume=(run / "checkpoints" / "latest").is_file(), num_threads=cfg.num_threads, **extra)


def run_one(cfg: AblateConfig, variant: str, seed: int, quiet: bool = True) -> dict:
    """Train (or finish) one run, then measure it; returns its metrics."""
    tcfg = _train_config(cfg, variant, seed)
    result = train(tcfg, quiet=quiet)
    metrics = offline_metrics(result.run_dir, Path(tcfg.dataset_dir()), cfg.windows, seed, tcfg.tokenizer_steps)
    for column, env in (("sr_clean", cfg.env), ("sr_random", cfg.random_env_id())):
        res = evaluate(EvalConfig(ckpt=str(result.run_dir), env=env, episodes=cfg.eval_episodes,
                                  workers=cfg.eval_workers, max_steps=cfg.eval_max_steps, videos=1,
                                  label=variant), quiet=quiet)
        metrics[column] = res["success_rate"]["mean"]
    metrics["sr_avg"] = 0.5 * (metrics["sr_clean"] + metrics["sr_random"])
    metrics.update(variant=variant, seed=seed, steps=result.steps_done, train_minutes=result.elapsed_s / 60)
    return metrics


def ablate(cfg: AblateConfig, quiet: bool = True) -> dict:
    """Run the sweep; writes `<out>/ablation.json` and `<out>/ablation.md`; returns the JSON dict."""
    runs = [run_one(cfg, v, s, quiet) for v in cfg.variant_list() for s in cfg.seed_list()]
    out = {"config": dataclasses.asdict(cfg), "runs": runs, "table_markdown": ablation_markdown(cfg, runs)}
    Path(cfg.out).mkdir(parents=True, exist_ok=True)
    atomic_write_json(Path(cfg.out) / "ablation.json", out)
    (Path(cfg.out) / "ablation.md").write_text(out["table_markdown"] + "\n")
    print(out["table_markdown"])
    return out
