"""Results tables in markdown, generated from a run's files and never typed by hand.

Each table reads what the commands wrote: `RUN/eval/<env>/results.json` (evaluation), `RUN/train_config.json` +
`RUN/metrics.jsonl` (training budget), `RUN/can_sim/*.json` (`drivers.run_arm --can sim`), the ablation sweep's
runs, and the JSON files of `benchmarks/learnability.py` and `benchmarks/can_replay_parity.py`. `build_report`
joins them into the README's results section; `python -m meco_policy.report` (`meco_policy/report.py`) prints it
and writes it into the README.
"""
from __future__ import annotations

import dataclasses
import json
from collections import Counter
from pathlib import Path
from typing import Iterable, Sequence

from meco_envs import ENV_IDS
from meco_policy.errors import ConfigError
from meco_policy.pipeline.confidence import mean_ci95
from meco_policy.pipeline.configuration_policy import (
    BEFORE_THE_OVERRIDE, DATASET_FILE, EPISODES, AblateConfig, PolicyConfig, absent_field_values, is_randomized_id,
)
from meco_policy.pipeline.episode_metrics import format_table
from meco_policy.pipeline.metrics_log import METRICS_FILE, read_metrics

# Train-config fields that name a run rather than change its recipe.
# "episodes" only sizes a collection; every recipe row reads the same existing dataset.
# deadline_min caps the wall clock; where it cut a run, the wall-minutes and steps columns show it
_NOT_RECIPE = frozenset({"out", "resume", "log_every", "ckpt_every", "keep_checkpoints", "eval_episodes", "device",
                         "episodes", "deadline_min"})
# Eval-config fields that change how a checkpoint is run in closed loop.
_EVAL_RECIPE = ("n_action_steps", "ensemble_decay", "object_source", "noise_scale", "num_inference_steps", "cube_memory",
                "follow_grasp", "anchor_grasp", "env")
# What an unset field meant in results written before the policy's own config was stored beside them.
_EVAL_UNSET = {"noise_scale": 1.0, "n_action_steps": 8, "object_source": "pixels", "num_inference_steps": 10,
               "cube_memory": False, "follow_grasp": False, "anchor_grasp": False}


def eval_recipe(res: dict) -> dict:
    """The closed-loop settings a results.json ran with: the policy's effective config where it was stored,
    else the evaluation's overrides."""
    policy, asked = res.get("policy_config") or {}, res.get("config", {})
    out = {k: policy[k] if k in policy else asked.get(k) for k in _EVAL_RECIPE}
    return {k: _EVAL_UNSET.get(k) if v is None and k in _EVAL_UNSET else v for k, v in out.items()}


def run_summary(run_dir: Path) -> dict:
    """Training budget of a run: variant, preset, steps, wall-clock minutes, final loss."""
    run_dir = Path(run_dir)
    cfg = json.loads((run_dir / "train_config.json").read_text()) if (run_dir / "train_config.json").is_file() else {}
    metrics = read_metrics(run_dir / METRICS_FILE)
    last = metrics[-1] if metrics else {}
    return {
        "run": run_dir.name, "variant": cfg.get("variant"), "preset": cfg.get("preset"), "env": cfg.get("env"),
        "seed": cfg.get("seed"), "threads": cfg.get("num_threads"), "steps": last.get("step"),
        "train_minutes": (last.get("elapsed_s") or 0) / 60.0,
        "final_loss": last.get("loss"),
    }


def collect_eval_results(run_dirs: Sequence[Path]) -> dict[str, dict[str, dict]]:
    """env id -> method label -> results dict, from RUN/eval/*/results.json.

    A label names the variant, the run and its training env, and the evaluation's inputs when they are not the
    pixels or pass through the cube memory, so two runs of one variant, or one run evaluated on the exact cube
    poses or with the memory, each keep their row."""
    table: dict[str, dict[str, dict]] = {}
    for run in run_dirs:
        summary = run_summary(Path(run))
        for res_path in sorted(Path(run).glob("eval/*/results.json")):
            res = json.loads(res_path.read_text())
            label = f"{summary['variant'] or Path(run).name} ({Path(run).name}, train {summary['env']})"
            if ((res.get("config") or {}).get("object_source") or "pixels") != "pixels":
                label += ", exact cube poses"
            if eval_recipe(res).get("cube_memory"):
                recipe = eval_recipe(res)
                label += ", cube memory" + (" anchored by the grasp" if recipe.get("anchor_grasp") else
                                            " following the grasp" if recipe.get("follow_grasp") else "")
            table.setdefault(res["env"], {})[label] = res
    return table


def summary_table(table: dict[str, dict[str, dict]]) -> str:
    """Compact markdown: one row per (env, method) with SR/PR/CR/CT means and episode count."""
    lines = ["| Eval env | Method | Episodes | SR (%) | PR (%) | CR (#) | CT (s) |", "|---|---|---|---|---|---|---|"]
    for env, rows in table.items():
        for label, res in rows.items():
            n = len(res["success_rate"]["per_episode"])
            ct = res["completion_time"]["mean"]
            lines.append(f"| {env} | {label} | {n} | {res['success_rate']['mean']:.1f} | "
                         f"{res['progress_rate']['mean']:.1f} | {res['corrections']['mean']:.2f} | "
                         f"{'--' if ct is None else f'{ct:.2f}'} |")
    return "\n".join(lines)


def budget_table(run_dirs: Sequence[Path]) -> str:
    """Markdown: the training budget behind each run."""
    lines = ["| Run | Variant | Preset | Train env | Steps | Torch threads | Wall minutes | Final loss |",
             "|---|---|---|---|---|---|---|---|"]
    for run in run_dirs:
        s = run_summary(Path(run))
        loss = "--" if s["final_loss"] is None else f"{s['final_loss']:.4f}"
        threads = "all cores" if not s["threads"] else s["threads"]
        lines.append(f"| {s['run']} | {s['variant']} | {s['preset']} | {s['env']} | {s['steps']} | {threads} | "
                     f"{s['train_minutes']:.1f} | {loss} |")
    return "\n".join(lines)


def _env_id(task: str, randomized: bool) -> str:
    """The registered env id of a task variant (from the registration table, not a rebuilt name)."""
    return next(env for env, kw in ENV_IDS.items() if kw == {"task": task, "randomized": randomized})


def _ended_by(reasons: Iterable[object]) -> str:
    """How episodes ended, most common first ("9x max-seconds, 1x task success"); details after " for " dropped."""
    counts = Counter(str(reason).split(" for ")[0] for reason in reasons)
    return ", ".join(f"{n}x {why}" for why, n in counts.most_common())


def _loop_summary(episodes: Sequence[dict]) -> str:
    """Control-loop figures over a CAN-path run's episodes: mean rate, worst p99 period error, missed feedback."""
    loops = [e for e in episodes if e.get("loop_cycles")]
    if not loops:
        return "--"
    hz = sum(e["loop_hz"] for e in loops) / len(loops)
    p99 = max(e["loop_p99_period_error_ms"] for e in loops)
    missed = sum(e["missed_feedback_cycles"] for e in loops)
    cycles = sum(e["loop_cycles"] for e in loops)
    return f"{hz:.0f} Hz, p99 error <= {p99:.2f} ms, missed feedback {missed} of {cycles} cycles"


def _gym_on_can_seeds(gym: dict | None, can: dict) -> tuple[float | None, str, int | str]:
    """Gym SR, PR (text) and episode count over the CAN-path run's seeds when the Gym run covers them, else
    over all Gym episodes; (None, "--", "--") without a Gym run."""
    if gym is None:
        return None, "--", "--"
    sr, pr = gym["success_rate"]["per_episode"], gym["progress_rate"]["per_episode"]
    first = gym.get("config", {}).get("seed")
    if first is not None and can.get("seed") is not None:
        start = can["seed"] - first
        if 0 <= start and start + len(can["episodes"]) <= len(sr):
            picked = slice(start, start + len(can["episodes"]))
            sr, pr = sr[picked], pr[picked]
            return sum(sr) / len(sr), f"{sum(pr) / len(pr):.1f}", len(sr)
    return gym["success_rate"]["mean"], f"{gym['progress_rate']['mean']:.1f}", len(sr)


def can_path_table(run_dirs: Sequence[Path]) -> str | None:
    """Markdown: SR and PR through drivers.run_arm on the virtual arm next to the Gym ones (on the same seeds
    when the Gym evaluation ran them), or None without data."""
    lines = ["| Run | Task env | Gym episodes | Gym SR (%) | Gym PR (%) | CAN-path episodes | CAN-path SR (%) | "
             "CAN-path PR (%) | SR gap (points) | CAN-path episodes ended by | Control loop |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for run in run_dirs:
        for path in sorted(Path(run).glob("can_sim/*.json")):
            doc = json.loads(path.read_text())
            env = _env_id(doc["task"], bool(doc["randomized"]))
            gym_path = Path(run) / "eval" / env / "results.json"
            gym = json.loads(gym_path.read_text()) if gym_path.is_file() else None
            gym_sr, gym_pr, gym_n = _gym_on_can_seeds(gym, doc)
            gap = "--" if gym_sr is None else f"{doc['success_rate'] - gym_sr:+.1f}"
            progress = [e["progress"] for e in doc["episodes"] if e.get("progress") is not None]
            can_pr = f"{100.0 * sum(progress) / len(progress):.1f}" if progress else "--"
            ended = _ended_by(e.get("end", "?") for e in doc["episodes"])
            lines.append(f"| {Path(run).name} | {env} | {gym_n} | {'--' if gym_sr is None else f'{gym_sr:.1f}'} | "
                         f"{gym_pr} | {len(doc['episodes'])} | {doc['success_rate']:.1f} | {can_pr} | {gap} | {ended} | "
                         f"{_loop_summary(doc['episodes'])} |")
    return "\n".join(lines) if len(lines) > 2 else None


def can_replay_table(docs: Sequence[dict]) -> str:
    """Markdown: Gym and CAN-path success of open-loop demonstration replays (benchmarks/can_replay_parity.py)."""
    lines = ["| Demonstrations | Episodes | Gym replay SR (%) | CAN-path replay SR (%) | Gap (points) | "
             "CAN-path episodes ended by |", "|---|---|---|---|---|---|"]
    for doc in docs:
        ended = _ended_by(e["can_end"] for e in doc["episodes"])
        gap = doc["can_success_rate"] - doc["gym_success_rate"]
        lines.append(f"| {doc['env_id']} | {len(doc['episodes'])} | {doc['gym_success_rate']:.0f} | "
                     f"{doc['can_success_rate']:.0f} | {gap:+.0f} | {ended} |")
    return "\n".join(lines)


ABLATION_COLUMNS = (("steps", "Steps", 0), ("video_psnr", "PSNR ↑", 2), ("video_ssim", "SSIM ↑", 3),
                    ("action_mse_x10", "MSE (x10) ↓", 3),
                    ("sr_clean", "SR clean (%) ↑", 1), ("sr_random", "SR random (%) ↑", 1), ("sr_avg", "SR avg (%) ↑", 1))


def ablation_table(runs: Sequence[dict], variants: Sequence[str]) -> str:
    """Markdown table: one row per variant, mean ± 95% CI over its seeds for every column."""
    lines = ["| Variant | Seeds | " + " | ".join(c[1] for c in ABLATION_COLUMNS) + " |",
             "|---|---|" + "---|" * len(ABLATION_COLUMNS)]
    for v in variants:
        mine = [r for r in runs if r["variant"] == v]
        if not mine:
            continue
        cells = []
        for key, _, digits in ABLATION_COLUMNS:
            m, h = mean_ci95([r[key] for r in mine])
            # One seed has no interval: show the value alone rather than a misleading "± 0".
            cells.append(f"{m:.{digits}f}" if len(mine) == 1 else f"{m:.{digits}f} ± {h:.{digits}f}")
        lines.append(f"| {v} | {len(mine)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def ablation_markdown(cfg: AblateConfig, runs: Sequence[dict]) -> str:
    """The ablation section: the budget behind the runs, then the table."""
    budget = (f"Budget per run: {cfg.steps} steps x batch {cfg.batch_size}"
              + (f", at most {cfg.time_budget_min} min" if cfg.time_budget_min else "")
              + f" on {cfg.threads_per_run() or 'all'} torch thread(s), one localiser per seed"
              + f"; SR over {cfg.eval_episodes} episodes on {cfg.env} / {cfg.random_env_id()}; "
              f"video/action metrics on {cfg.windows} held-out windows; ± is the 95% CI over seeds"
              + (" (one seed: no interval)." if len(cfg.seed_list()) == 1 else "."))
    return "### Ablation\n\n" + budget + "\n\n" + ablation_table(runs, cfg.variant_list())


def read_sweep(path: Path) -> tuple[AblateConfig, list[dict]]:
    """An ablation sweep's settings and runs: from `ablate`'s ablation.json, or from its `--archive` folder (the
    runs done so far, one file each)."""
    path = Path(path)
    if not path.is_dir():
        sweep = json.loads(path.read_text())
        return AblateConfig(**sweep["config"]), sweep["runs"]
    records = [json.loads(p.read_text()) for p in sorted(path.glob("*.json"))]
    if not records:
        raise ConfigError(f"{path}: no archived ablation runs (*.json)")
    settings = [r["measured_under"] for r in records]
    if any(s != settings[0] for s in settings):
        raise ConfigError(f"{path}: the archived runs were measured under different settings")
    runs = [r["metrics"] for r in records]
    fields = {f.name for f in dataclasses.fields(AblateConfig)}
    order = AblateConfig().variant_list()
    variants = sorted({r["variant"] for r in runs}, key=lambda v: (order.index(v) if v in order else len(order), v))
    threads = settings[0].get("threads_per_run", 0)
    cfg = AblateConfig(**{k: v for k, v in settings[0].items() if k in fields},
                       variants=",".join(variants), seeds=",".join(str(s) for s in sorted({r["seed"] for r in runs})),
                       num_threads=threads, jobs=1)  # one job: threads_per_run() is num_threads as recorded
    return cfg, sorted(runs, key=lambda r: (r["seed"], variants.index(r["variant"])))


def build_report(run_dirs: Sequence[Path], ablation: Path | None = None, depth_probe: Path | None = None,
                 can_replay: Sequence[Path] = ()) -> str:
    """The full markdown results section."""
    table = collect_eval_results(run_dirs)
    parts = ["### Closed-loop results (generated by `python -m meco_policy.report`)", "", summary_table(table), ""]
    for env, rows in table.items():
        n = min(len(r["success_rate"]["per_episode"]) for r in rows.values())
        parts += [format_table(rows, task=env), "",
                  f"T1-T3 are the first three evaluation episodes, as the paper lists its tests; Avg is over all {n}.", ""]
    parts += ["Training budgets:", "", budget_table(run_dirs), ""]
    can = can_path_table(run_dirs)
    if can is not None:
        parts += ["Same policies through the CAN stack (`drivers.run_arm --can sim`, virtual arm on python-can; "
                  "the Gym columns are over the CAN-path episodes' seeds where the Gym evaluation ran them):", "",
                  can, ""]
    if can_replay:
        parts += ["The CAN path itself, without a policy: demonstrations replayed open loop from their seeds' start "
                  "poses (`benchmarks/can_replay_parity.py`):", "",
                  can_replay_table([json.loads(Path(p).read_text()) for p in can_replay]), ""]
    if ablation is not None:
        parts += [ablation_markdown(*read_sweep(Path(ablation))), ""]
    if depth_probe is not None:
        parts += [json.loads(Path(depth_probe).read_text())["table_markdown"], ""]
    return "\n".join(parts)


def _doc_expert_version(doc: dict) -> int:
    """The expert version of a `benchmarks/learnability.py` file (1 for files from before it was recorded)."""
    return doc.get("expert_version", 1)


def learnability_table(docs: Sequence[dict]) -> str:
    """The ladder of `benchmarks/learnability.py`: expert and privileged baseline per env id and data size."""
    lines = ["| env id | policy | expert version | demos | data noise | SR % | PR % | CR | train steps | train min |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for doc in docs:
        version = _doc_expert_version(doc)
        for name, row in doc["rows"].items():
            policy = "expert" if name == "expert" else "privileged MLP"
            steps = "--" if row.get("train_steps") is None else str(row["train_steps"])
            minutes = "--" if row.get("train_s") is None else f"{row['train_s'] / 60:.1f}"
            demos = "--" if row.get("demos") is None else str(row["demos"])
            noise = "--" if name == "expert" else f"{row.get('noise', 0.0):g}"
            lines.append(f"| {doc['env_id']} | {policy} | {version} | {demos} | {noise} | {row['success_rate']:.0f} | "
                         f"{row['progress_rate']:.0f} | {row['corrections']:.2f} | {steps} | {minutes} |")
    n = sorted({doc["episodes"] for doc in docs})
    seeds = sorted({tuple(doc["eval_seeds"]) for doc in docs})
    lines += ["", f"{'/'.join(map(str, n))} held-out episodes per row, seeds {seeds[0][0]}..{seeds[0][1]} "
              "(the data's seeds start at 0)."]
    return "\n".join(lines)


def camera_moves_in(env_id: str) -> bool:
    """Whether an env id's front camera pose differs between episodes (the randomized ids jitter it)."""
    return is_randomized_id(env_id)


def recorded_frame(frame: str | None, env_id: str) -> str:
    """The localiser frame a run's recorded ``localiser.frame`` override stands for. Runs resolve ``auto``
    before they record it (`training.train_record`), so a recorded ``auto`` is from before: it meant ``camera``
    under a moving camera. No override meant ``world``, the field's own default."""
    if frame == "auto":
        return "camera" if camera_moves_in(env_id) else "world"
    return frame or "world"


def todays_frame(env_id: str) -> str:
    """The frame today's ``auto`` default resolves to for an env id (`run_assets.resolve_localiser_frame`)."""
    return "image" if camera_moves_in(env_id) else "world"


def recipe_changes(base: dict, cfg: dict, ignore: frozenset[str] = frozenset()) -> str:
    """The `key=value` pairs where `cfg` differs from `base`, model overrides unpacked ("baseline" if none).

    A `TrainConfig` field missing from a run's config (the run predates it) counts as what the code did before
    it (`absent_field_values`), and so does a model override the run does not name (`BEFORE_THE_OVERRIDE`);
    `ignore` names more fields to leave out besides the bookkeeping ones."""
    later = absent_field_values()
    skip = _NOT_RECIPE | ignore

    def flat(c: dict) -> dict:
        full = later | c
        out = {k: v for k, v in full.items() if k not in skip and k != "model_overrides"}
        out.update(BEFORE_THE_OVERRIDE | json.loads(full["model_overrides"] or "{}"))
        out["localiser.frame"] = recorded_frame(out.get("localiser.frame"), str(full.get("env")))
        return out
    a, b = flat(base), flat(cfg)
    diffs = [f"{k}={b.get(k)}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
    return ", ".join(diffs) or "baseline"


def run_expert_version(run_dir: Path) -> int | None:
    """The scripted expert's version that collected a run's data, from its `dataset.json` (None: no scripted
    expert made the data); 1 for a run from before the file was written."""
    record = Path(run_dir) / DATASET_FILE
    return json.loads(record.read_text()).get("expert_version") if record.is_file() else 1


def run_dataset_episodes(run_dir: Path) -> int:
    """How many demonstrations a run trained on, from its `dataset.json`; `EPISODES` (every run's count then)
    for a run from before the file was written."""
    record = Path(run_dir) / DATASET_FILE
    return int(json.loads(record.read_text()).get("episodes", EPISODES)) if record.is_file() else EPISODES


def _data_label(run_dir: Path) -> str:
    version = run_expert_version(run_dir)
    label = ", recorded data" if version is None else f", expert v{version}"
    episodes = run_dataset_episodes(run_dir)
    return label if episodes == EPISODES else f"{label}, {episodes} demos"


def recipe_table(run_dirs: Sequence[Path]) -> str:
    """One row per (run, evaluation): what differs from the first row's recipe, the budget, and SR / PR / CR.

    The "change" column is computed from `train_config.json` and the evaluation's config, so the table says
    exactly which lever each row moved.
    """
    rows: list[tuple[dict, dict, dict, dict]] = []
    for run in run_dirs:
        run = Path(run)
        cfg, summary = json.loads((run / "train_config.json").read_text()), run_summary(run)
        cfg["expert_version"] = run_expert_version(run)
        cfg["demos"] = run_dataset_episodes(run)  # what it trained on (`episodes` only sizes a collection)
        for res_path in sorted(run.glob("eval/*/results.json")):
            res = json.loads(res_path.read_text())
            ecfg = eval_recipe(res)
            rows.append((cfg, ecfg, res, summary))
    if not rows:
        return "(no evaluated runs)"
    base_cfg, base_eval, _, _ = rows[0]
    lines = ["| run | change vs first row | steps | train min | eval episodes | SR % | PR % | CR |",
             "|---|---|---|---|---|---|---|---|"]
    for cfg, ecfg, res, s in rows:
        change = recipe_changes(base_cfg | base_eval, cfg | ecfg)
        n = len(res["success_rate"]["per_episode"])
        lines.append(f"| {s['run']} | {change} | {s['steps']} | {s['train_minutes']:.1f} | {n} | "
                     f"{res['success_rate']['mean']:.0f} | {res['progress_rate']['mean']:.0f} | "
                     f"{res['corrections']['mean']:.2f} |")
    return "\n".join(lines)


_RUNG = {"expert": 0, "privileged MLP": 1, "fastwam": 2, "meco": 3}


def _off_default(ecfg: dict) -> str:
    """The label suffix ", k=v" for each closed-loop setting of an evaluation off `PolicyConfig`'s default."""
    default = PolicyConfig()
    return "".join(f", {k}={v}" for k, v in ecfg.items()
                   if k not in ("env", "object_source") and v != getattr(default, k))


def ladder_table(learnability_docs: Sequence[dict], run_dirs: Sequence[Path]) -> str:
    """The ladder in one table, per env id: the scripted expert, the privileged MLP (1000 demonstrations, clean
    data) from `benchmarks/learnability.py`, then each WAM run's evaluations (from pixels, and on the simulator's
    cube poses where it was evaluated so). Each row names its held-out seeds, which differ between the two
    sources."""
    rows: list[tuple[str, int, str, str, str, str, float, float]] = []
    seen: set[tuple[str, str]] = set()
    for doc in learnability_docs:
        seeds = f"{doc['eval_seeds'][0]}..{doc['eval_seeds'][1]}"
        for name, row in doc["rows"].items():
            if name != "expert" and (row.get("demos") != 1000 or row.get("noise", 0.0) != 0.0):
                continue
            policy = "expert" if name == "expert" else "privileged MLP"
            version = _doc_expert_version(doc)
            if (doc["env_id"], policy, version) in seen:  # another file of the same data (e.g. the DART one)
                continue
            seen.add((doc["env_id"], policy, version))
            inputs = "simulator state" if name == "expert" else "exact cube poses + joints"
            budget = (f"expert v{version}" if row.get("train_s") is None
                      else f"{row['train_steps']} steps, {row['train_s'] / 60:.0f} min, expert v{version}")
            rows.append((doc["env_id"], _RUNG[policy], policy, inputs, budget, seeds,
                         row["success_rate"], row["progress_rate"]))
    for run in run_dirs:
        run, s = Path(run), run_summary(Path(run))
        log = run / "localiser_log.json"
        loc = json.loads(log.read_text()) if log.is_file() else None
        for res_path in sorted(run.glob("eval/*/results.json")):
            res = json.loads(res_path.read_text())
            ecfg = eval_recipe(res)
            inputs = "pixels + joints" if ecfg["object_source"] == "pixels" else "exact cube poses + pixels + joints"
            if loc is not None and ecfg["object_source"] == "pixels":
                inputs += f" (localiser {loc['train_s'] / 60:.0f} min, {loc['held_out_mm']['mean']:.1f} mm)"
            seed = res.get("config", {}).get("seed")
            n = len(res["success_rate"]["per_episode"])
            seeds = "--" if seed is None else f"{seed}..{seed + n - 1}"
            rows.append((res["env"], _RUNG.get(s["variant"], 4), f"{s['variant']} ({s['run']}{_off_default(ecfg)})",
                         inputs,
                         f"{s['steps']} steps, {s['train_minutes']:.0f} min{_data_label(run)}",
                         seeds,
                         res["success_rate"]["mean"], res["progress_rate"]["mean"]))
    if not rows:
        return "(no ladder rows)"
    lines = ["| env id | policy | reads | training | eval seeds | SR % | PR % |", "|---|---|---|---|---|---|---|"]
    for env, _, policy, inputs, budget, seeds, sr, pr in sorted(rows, key=lambda r: (r[0], r[1])):
        lines.append(f"| {env} | {policy} | {inputs} | {budget} | {seeds} | {sr:.0f} | {pr:.0f} |")
    lines += ["", "50 held-out episodes per row. The WAM rows are the `tiny` preset on 1000 demonstrations where "
              "the training column names no other count, one training seed each."]
    return "\n".join(lines)
