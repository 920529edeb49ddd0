"""Token layout X = [X_v, X_a, X_4d] of one training chunk.

With the default keyframes (8, 16, 32) and a 4x4 patch grid::

    slot  expert  tokens  content
    f0    video   16      clean current frame o_0 (tokenizer latent patches)
    f1    video   16      noisy future frame at t+8
    f2    video   16      noisy future frame at t+16
    fh    video   16      noisy future frame at t+32
    a0    action  1       clean proprioceptive anchor (agent_pos)
    a1    action  8       noisy actions of steps 1..8   (one token per step)
    a2    action  8       noisy actions of steps 9..16
    ah    action  16      noisy actions of steps 17..32
    g0    geo     16      clean current-frame geometry (teacher tokens)
    g1    geo     16      noisy future geometry at t+8
    g2    geo     16      noisy future geometry at t+16
    gh    geo     16      noisy future geometry at t+32

Slot 0 of every expert is its clean anchor; slots 1..n are noisy futures; the last future is named ``h``.
"""

from __future__ import annotations

from dataclasses import dataclass

from meco_policy.errors import ConfigError
from meco_policy.model.configuration_meco import MecoConfig

EXPERTS = ("video", "action", "geo")
_PREFIX = {"video": "f", "action": "a", "geo": "g"}


@dataclass(frozen=True)
class Slot:
    """One slot of the joint sequence.

    Attributes:
        name: Paper name (``f0``, ``a1``, ``gh``, ...).
        expert: Owning expert: ``video``, ``action`` or ``geo`` (the 4D expert).
        index: 0 for the clean anchor, k = 1..n for the k-th future keyframe.
        num_tokens: Tokens in the slot.
        start: Offset of its first token in the joint sequence.
    """

    name: str
    expert: str
    index: int
    num_tokens: int
    start: int

    @property
    def is_anchor(self) -> bool:
        """True for f0, a0 and g0."""
        return self.index == 0

    @property
    def stop(self) -> int:
        """Offset one past its last token."""
        return self.start + self.num_tokens


def future_slot_names(prefix: str, num_future: int) -> list[str]:
    """Names of the future slots of one expert: ``[p1, p2, ..., ph]`` (the last is always ``h``)."""
    return [f"{prefix}{k}" for k in range(1, num_future)] + [f"{prefix}h"]


@dataclass(frozen=True)
class SlotLayout:
    """Ordered slots of the joint sequence, with per-expert token ranges.

    Attributes:
        slots: Slots in sequence order (video, then action, then geo).
        experts: Experts present, in sequence order.
    """

    slots: tuple[Slot, ...]
    experts: tuple[str, ...]

    @property
    def num_tokens(self) -> int:
        """Length T of the joint sequence."""
        return self.slots[-1].stop

    @property
    def names(self) -> list[str]:
        """Slot names in order."""
        return [s.name for s in self.slots]

    def slot(self, name: str) -> Slot:
        """Slot called ``name``."""
        for s in self.slots:
            if s.name == name:
                return s
        raise ConfigError(f"slot {name!r} not in layout {self.names}")

    def expert_slots(self, expert: str) -> tuple[Slot, ...]:
        """Slots of one expert, anchor first."""
        return tuple(s for s in self.slots if s.expert == expert)

    def expert_range(self, expert: str) -> tuple[int, int]:
        """(start, stop) token offsets of one expert's block in the joint sequence."""
        own = self.expert_slots(expert)
        if not own:
            raise ConfigError(f"expert {expert!r} not in layout (experts {self.experts})")
        return own[0].start, own[-1].stop

    def expert_num_tokens(self, expert: str) -> int:
        """Tokens owned by one expert."""
        start, stop = self.expert_range(expert)
        return stop - start

    def anchor_tokens(self, expert: str) -> int:
        """Tokens of the expert's anchor slot (they come first in its block)."""
        return self.expert_slots(expert)[0].num_tokens

    def time_runs(self, expert: str) -> tuple[int, int]:
        """Tokens of one expert at flow time 0 (its anchor, first) and at the noisy futures' time r."""
        n_anchor = self.anchor_tokens(expert)
        return n_anchor, self.expert_num_tokens(expert) - n_anchor

    def without(self, expert: str) -> "SlotLayout":
        """Layout with one expert's slots removed (e.g. the deployed graph without ``geo``)."""
        kept = [s for s in self.slots if s.expert != expert]
        return _assign_offsets([(s.name, s.expert, s.index, s.num_tokens) for s in kept])


def _assign_offsets(entries: list[tuple[str, str, int, int]]) -> SlotLayout:
    slots, start = [], 0
    for name, expert, index, n in entries:
        slots.append(Slot(name=name, expert=expert, index=index, num_tokens=n, start=start))
        start += n
    experts = tuple(e for e in EXPERTS if any(s.expert == e for s in slots))
    return SlotLayout(slots=tuple(slots), experts=experts)


def action_segment_bounds(keyframes: tuple[int, ...]) -> list[tuple[int, int]]:
    """Action steps covered by each future action slot, as 1-based inclusive (first, last) pairs.

    Example: keyframes (8, 16, 32) -> [(1, 8), (9, 16), (17, 32)].
    """
    bounds, previous = [], 0
    for k in keyframes:
        bounds.append((previous + 1, k))
        previous = k
    return bounds


def build_layout(config: MecoConfig, include_geo: bool | None = None) -> SlotLayout:
    """Token layout for a configuration.

    Args:
        config: Model configuration.
        include_geo: Include the 4D slots; defaults to ``config.variant.geo_expert``.

    Returns:
        The layout [X_v, X_a, X_4d].
    """
    include_geo = config.variant.geo_expert if include_geo is None else include_geo
    n_patch = config.tokens_per_frame
    n_future = len(config.slots.keyframes)
    entries: list[tuple[str, str, int, int]] = []
    for expert in EXPERTS:
        if expert == "geo" and not include_geo:
            continue
        prefix = _PREFIX[expert]
        names = [f"{prefix}0"] + future_slot_names(prefix, n_future)
        if expert == "action":
            sizes = [1] + [last - first + 1 for first, last in action_segment_bounds(config.slots.keyframes)]
        else:
            sizes = [n_patch] * (n_future + 1)
        entries += [(name, expert, i, n) for i, (name, n) in enumerate(zip(names, sizes))]
    return _assign_offsets(entries)
