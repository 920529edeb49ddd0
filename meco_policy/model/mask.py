"""Expert-level attention mask of MECo-WAM (True = the query may attend to the key).

One function per rule of the paper's decayed 4D read-mask section; :func:`slot_mask` ORs them and
:func:`token_mask` expands slots to tokens. Query slots are rows, key slots are columns
(``#`` = always, ``r`` = only while the read edge gamma_s = 1, ``*`` = future-4D reads, a config option, on by
default, ``.`` = never)::

              f0 f1 f2 fh   a0 a1 a2 ah   g0 g1 g2 gh
    f0         #  .  .  .    .  .  .  .    .  .  .  .     anchors: self only
    f1,f2,fh   #  #  #  #    .  .  .  .    r  .  .  .     future video: video branch (+ g0 read)
    a0         .  .  .  .    #  .  .  .    .  .  .  .     anchors: self only
    a1,a2,ah   #  .  .  .    #  #  #  #    r  .  .  .     future action: f0 + action branch (+ g0 read)
    g0         .  .  .  .    .  .  .  .    #  .  .  .     anchors: self only
    g1,g2,gh   *  *  *  *    *  *  *  *    #  #  #  #     future 4D: 4D branch (+ video/action reads)

Consequences the tests check by perturbation: actions never see noisy future video; nothing in the video/action
branches sees g1, g2, gh; with the read edge off the video/action outputs do not depend on any 4D token, so the
4D expert can be deleted at deployment without changing them.

Printed or drawn by ``python -m meco_policy.mask`` (``meco_policy/mask.py``).
"""

from __future__ import annotations

import torch

from meco_policy.model.slots import Slot, SlotLayout


# ------------------------------------------------------------------------------------------------ the rules
def anchor_reads_itself(query: Slot, key: Slot) -> bool:
    """f0, a0 and g0 are self-only: each reads its own tokens and nothing else."""
    return query.is_anchor and query.name == key.name


def future_video_reads_video(query: Slot, key: Slot) -> bool:
    """Future video (f1, f2, fh) reads the whole video branch, never actions."""
    return query.expert == "video" and not query.is_anchor and key.expert == "video"


def future_action_reads_f0_and_actions(query: Slot, key: Slot) -> bool:
    """Future actions read the clean frame f0 and the whole action branch, never noisy future video."""
    if query.expert != "action" or query.is_anchor:
        return False
    return key.expert == "action" or (key.expert == "video" and key.is_anchor)


def g0_read_edge(query: Slot, key: Slot, read_edge: bool) -> bool:
    """While gamma_s = 1, future video and action queries may also read g0 (current-frame geometry only)."""
    future_video_or_action = query.expert in ("video", "action") and not query.is_anchor
    return read_edge and future_video_or_action and key.expert == "geo" and key.is_anchor


def future_geo_reads(query: Slot, key: Slot, reads_video_action: bool) -> bool:
    """Future 4D slots read the 4D branch and, when enabled, every video and action slot."""
    if query.expert != "geo" or query.is_anchor:
        return False
    return key.expert == "geo" or (reads_video_action and key.expert in ("video", "action"))


# ----------------------------------------------------------------------------------------------- the builder
def slot_mask(layout: SlotLayout, read_edge: bool, future_geo_reads_video_action: bool = True) -> torch.Tensor:
    """Slot-level mask, rows = query slots, columns = key slots.

    Args:
        layout: Token layout.
        read_edge: gamma_s, whether the g0 read edges are active.
        future_geo_reads_video_action: Future 4D queries may read video and action slots.

    Returns:
        bool tensor (S, S), True = may attend.
    """
    n = len(layout.slots)
    mask = torch.zeros(n, n, dtype=torch.bool, device="cpu")  # explicit: also under a meta-device context
    for i, q in enumerate(layout.slots):
        for j, k in enumerate(layout.slots):
            mask[i, j] = (
                anchor_reads_itself(q, k)
                or future_video_reads_video(q, k)
                or future_action_reads_f0_and_actions(q, k)
                or g0_read_edge(q, k, read_edge)
                or future_geo_reads(q, k, future_geo_reads_video_action)
            )
    return mask


def token_mask(layout: SlotLayout, read_edge: bool, future_geo_reads_video_action: bool = True) -> torch.Tensor:
    """Token-level mask for ``scaled_dot_product_attention``.

    Returns:
        bool tensor (T, T), True = may attend.
    """
    sizes = torch.tensor([s.num_tokens for s in layout.slots], device="cpu")
    per_slot = slot_mask(layout, read_edge, future_geo_reads_video_action)
    return per_slot.repeat_interleave(sizes, dim=0).repeat_interleave(sizes, dim=1)
