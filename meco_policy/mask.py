"""Expert-level attention mask of MECo-WAM (True = the query may attend to the key).

The command that prints or draws the slot-level mask; the rules themselves live in ``model/mask.py``.

    python -m meco_policy.mask --variant meco --read on|off --format text|json|png [--out FILE]

Text and PNG mark each (query slot, key slot) cell as always allowed, allowed only while the g0 read edge
gamma_s = 1, or masked; JSON prints the slot names and the 0/1 mask.
"""

from __future__ import annotations

import argparse
import json
import sys

import torch

from meco_policy.model.configuration_meco import VARIANTS, MecoConfig
from meco_policy.model.mask import slot_mask
from meco_policy.model.slots import SlotLayout, build_layout


def _layout_for(variant: str) -> tuple[SlotLayout, MecoConfig]:
    config = MecoConfig.create("tiny", variant)
    return build_layout(config), config


def render_text(layout: SlotLayout, read_edge: bool, future_geo_reads_video_action: bool) -> str:
    """Text table of the slot mask: ``#`` always, ``r`` read edge, ``.`` masked."""
    on = slot_mask(layout, read_edge, future_geo_reads_video_action)
    always = slot_mask(layout, False, future_geo_reads_video_action)
    names = layout.names
    lines = ["q\\k  " + " ".join(f"{n:>3}" for n in names)]
    for i, q in enumerate(names):
        cells = ["  #" if always[i, j] else ("  r" if on[i, j] else "  .") for j in range(len(names))]
        lines.append(f"{q:<4} " + " ".join(cells))
    return "\n".join(lines)


def render_png(layout: SlotLayout, read_edge: bool, future_geo_reads_video_action: bool, path: str) -> None:
    """Draw the slot mask like the paper's figure: filled = may attend, hatched = read edge, white = masked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    on = slot_mask(layout, read_edge, future_geo_reads_video_action)
    always = slot_mask(layout, False, future_geo_reads_video_action)
    names, n = layout.names, len(layout.names)
    colours = {"video": "#4c72b0", "action": "#dd8452", "geo": "#55a868"}
    fig, ax = plt.subplots(figsize=(0.45 * n + 1.5, 0.45 * n + 1.2))
    for i, q in enumerate(layout.slots):
        for j in range(n):
            if always[i, j]:
                ax.add_patch(Rectangle((j, i), 1, 1, color=colours[q.expert]))
            elif on[i, j]:
                ax.add_patch(Rectangle((j, i), 1, 1, fill=False, hatch="///", edgecolor=colours[q.expert]))
    ax.set_xlim(0, n), ax.set_ylim(n, 0)
    ax.set_xticks([x + 0.5 for x in range(n)], names)
    ax.set_yticks([y + 0.5 for y in range(n)], names)
    ax.set_xlabel("key slot"), ax.set_ylabel("query slot")
    ax.set_title(f"read edge {'on' if read_edge else 'off'}")
    ax.grid(False)
    for x in range(n + 1):
        ax.axvline(x, color="#dddddd", lw=0.5), ax.axhline(x, color="#dddddd", lw=0.5)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """Print or draw the slot-level mask (rows = query slots, columns = key slots)."""
    parser = argparse.ArgumentParser(prog="python -m meco_policy.mask", description=__doc__.splitlines()[0])
    parser.add_argument("--variant", choices=VARIANTS, default="meco")
    parser.add_argument("--read", choices=("on", "off"), default="on", help="g0 read edge gamma_s")
    parser.add_argument("--format", choices=("text", "json", "png"), default="text")
    parser.add_argument("--out", default=None, help="PNG path (default mask_<variant>_read-<on|off>.png)")
    args = parser.parse_args(argv)
    layout, config = _layout_for(args.variant)
    read_edge = args.read == "on" and config.variant.read_edge
    reads = config.variant.future_geo_reads_video_action
    if args.format == "json":
        mask = slot_mask(layout, read_edge, reads).to(torch.int64).tolist()
        print(json.dumps({"slots": layout.names, "mask": mask}))
    elif args.format == "text":
        print(render_text(layout, read_edge, reads))
    else:
        path = args.out or f"mask_{args.variant}_read-{args.read}.png"
        render_png(layout, read_edge, reads, path)
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
