"""The loss curve of a run: every loss component of its metrics.jsonl against step, as a PNG."""
from __future__ import annotations

from pathlib import Path

from meco_policy.pipeline.metrics_log import read_metrics


def plot_loss_curve(metrics_path: Path, png_path: Path) -> Path | None:
    """Plot every loss component of a metrics.jsonl against step (log y) into a PNG."""
    import matplotlib  # here: slow to import, and only rank 0 plots, once at the end of a run

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = read_metrics(metrics_path)
    if not records:
        return None
    steps = [r["step"] for r in records]
    keys = sorted(k for k in records[0] if k == "loss" or k.startswith("loss_") or k.startswith("l_"))
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for k in keys:
        vals = [r.get(k) for r in records]
        if all(v is not None and v > 0 for v in vals):
            axes[0].plot(steps, vals, label=k, lw=1.5 if k == "loss" else 1.0)
    axes[0].set_yscale("log")
    axes[0].set_xlabel("step")
    axes[0].set_ylabel("loss")
    axes[0].legend(fontsize=7)
    for k in ("read_prob", "lr"):
        if k in records[0]:
            vals = [r[k] for r in records]
            top = max(vals) or 1.0
            axes[1].plot(steps, [v / top for v in vals], label=f"{k} (max {top:.3g})")
    axes[1].set_xlabel("step")
    axes[1].set_ylabel("relative value")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    png_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png_path, dpi=110)
    plt.close(fig)
    return png_path
