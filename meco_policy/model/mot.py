"""Mixture of transformers: per-expert weights, one joint masked attention per layer.

Each expert (video, action, 4D) owns its residual width, AdaLN modulation, QKV and output projections, norms and
FFN. In every layer the experts' queries, keys and values are concatenated along the sequence (in layout order
X = [X_v, X_a, X_4d]), attended jointly under the expert-level boolean mask of ``mask.py``, and split back:

    Q_e = X_e W_e^Q,  K_e = X_e W_e^K,  V_e = X_e W_e^V,  Y = softmax(Q K^T / sqrt(d) + M) V.

All experts share the number of layers, heads and the head size, so their q/k/v live in one attention space.
AdaLN follows Wan2.2: one conditioning projection per expert (shared by its layers) plus a learned per-layer
offset. Conditioning is per token group: anchors (f0, a0, g0) use flow time r = 0, noisy futures use r, so an
anchor's keys and values never change across denoising steps and can be cached (``prefix_kv``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Union

import torch
import torch.nn.functional as F
from torch import nn

from meco_policy.errors import ShapeError
from meco_policy.model.configuration_meco import TransformerConfig

# Modulation rows of one block: attention (shift, scale, gate), FFN (shift, scale, gate).
_SHIFT1, _SCALE1, _GATE1, _SHIFT2, _SCALE2, _GATE2 = range(6)


def sinusoidal_embedding(timesteps: torch.Tensor, dim: int, max_period: float = 10_000.0) -> torch.Tensor:
    """Sinusoidal features of flow timesteps.

    Args:
        timesteps: (B,) or (B, G) float timesteps in [0, num_train_timesteps].
        dim: Even feature size.

    Returns:
        (*timesteps.shape, dim) features, cos then sin.
    """
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=timesteps.device, dtype=torch.float32) / half)
    angles = timesteps.to(torch.float32).unsqueeze(-1) * freqs
    return torch.cat([torch.cos(angles), torch.sin(angles)], dim=-1)


@dataclass(frozen=True)
class RunModulation:
    """Modulation of an expert whose tokens form contiguous time-group runs (anchors first, then futures).

    It holds one row per run instead of one per token: gathering per token makes a (B, T, 6, width) tensor
    (and its scatter in backward) that cost about a quarter of a ``tiny`` training step on CPU.

    Attributes:
        values: (B, G, 6, width) modulation of each run.
        sizes: Tokens in each run, in sequence order; they sum to the expert's token count.
    """

    values: torch.Tensor
    sizes: tuple[int, ...]

    def __add__(self, offset: torch.Tensor) -> "RunModulation":
        return RunModulation(self.values + offset, self.sizes)

    def runs(self, x: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(run modulation (B, 1, 6, width), run tokens (B, T_g, width)) pairs of ``x`` (B, T, width)."""
        if sum(self.sizes) != x.shape[1]:
            raise ShapeError(f"modulation runs {self.sizes} do not cover {x.shape[1]} tokens")
        parts = x.split(list(self.sizes), dim=1)
        return [(self.values[:, g:g + 1], part) for g, part in enumerate(parts) if part.shape[1]]


Modulation = Union[torch.Tensor, RunModulation]


def _affine(mod: Modulation, x: torch.Tensor, shift: int, scale: int) -> torch.Tensor:
    """x * scale + shift with the modulation rows ``shift`` and ``scale``."""
    if isinstance(mod, RunModulation):
        return torch.cat([torch.addcmul(m[:, :, shift], part, m[:, :, scale]) for m, part in mod.runs(x)], 1)
    return torch.addcmul(mod[:, :, shift], x, mod[:, :, scale])


def _gated(mod: Modulation, x: torch.Tensor, gate: int, update: torch.Tensor) -> torch.Tensor:
    """x + gate * update with the modulation row ``gate``."""
    if isinstance(mod, RunModulation):
        runs = mod.runs(x)
        updates = update.split([part.shape[1] for _, part in runs], dim=1)
        return torch.cat([torch.addcmul(part, m[:, :, gate], u) for (m, part), u in zip(runs, updates)], 1)
    return torch.addcmul(x, mod[:, :, gate], update)


class TimestepEmbedder(nn.Module):
    """Flow time -> conditioning vector: sinusoidal features and a two-layer MLP."""

    def __init__(self, freq_dim: int, cond_dim: int) -> None:
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = nn.Sequential(nn.Linear(freq_dim, cond_dim), nn.SiLU(), nn.Linear(cond_dim, cond_dim))

    def forward(self, timesteps: torch.Tensor) -> torch.Tensor:
        """(B, G) timesteps -> (B, G, cond_dim)."""
        return self.mlp(sinusoidal_embedding(timesteps, self.freq_dim))


class QKNorm(nn.Module):
    """RMS norm of queries and keys per head (separate learned gains), in one pass over both."""

    def __init__(self, head_dim: int, eps: float) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(2, 1, head_dim))  # rows: query gain, key gain

    def forward(self, qk: torch.Tensor) -> torch.Tensor:
        """(B, T, 2, heads, head_dim) stacked q and k -> normalised, same shape."""
        return qk * torch.rsqrt(qk.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight


class ExpertBlock(nn.Module):
    """One expert's share of a MoT layer: AdaLN -> QKV -> (joint attention) -> out proj -> AdaLN -> FFN."""

    def __init__(self, width: int, config: TransformerConfig) -> None:
        super().__init__()
        self.num_heads, self.head_dim = config.num_heads, config.head_dim
        attn_dim = config.attn_dim
        # Per-layer offset added to the expert's shared conditioning projection (Wan2.2 style). The scale rows
        # hold the multiplicative factor itself (1 + learned), which saves an add per use at inference.
        offset = torch.randn(6, width) / math.sqrt(width)
        offset[[_SCALE1, _SCALE2]] += 1.0
        self.modulation = nn.Parameter(offset)
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=config.norm_eps)
        self.qkv = nn.Linear(width, 3 * attn_dim)
        self.qk_norm = QKNorm(config.head_dim, config.norm_eps) if config.qk_norm else nn.Identity()
        self.out = nn.Linear(attn_dim, width)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=config.norm_eps)
        hidden = int(round(width * config.ffn_ratio))
        self.ffn = nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Linear(hidden, width))

    def project_qkv(self, x: torch.Tensor, mod: Modulation) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Queries, keys and values of this expert's tokens.

        Args:
            x: (B, T_e, width) residual stream.
            mod: (B, T_e or 1, 6, width) modulation, or a `RunModulation`.

        Returns:
            q, k, v, each (B, heads, T_e, head_dim).
        """
        batch, tokens, _ = x.shape
        h = _affine(mod, self.norm1(x), _SHIFT1, _SCALE1)
        qkv = self.qkv(h).view(batch, tokens, 3, self.num_heads, self.head_dim)  # (B, T, 3, H, hd)
        q, k = self.qk_norm(qkv[:, :, :2]).unbind(2)
        v = qkv[:, :, 2]
        return q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)

    def finish(self, x: torch.Tensor, attended: torch.Tensor, mod: Modulation) -> torch.Tensor:
        """Gated residual updates from the attention output and the FFN.

        Args:
            x: (B, T_e, width) residual stream entering the layer.
            attended: (B, T_e, heads * head_dim) joint-attention output for this expert's queries.
            mod: (B, T_e or 1, 6, width) modulation, or a `RunModulation`.

        Returns:
            (B, T_e, width) residual stream leaving the layer.
        """
        x = _gated(mod, x, _GATE1, self.out(attended))
        h = _affine(mod, self.norm2(x), _SHIFT2, _SCALE2)
        return _gated(mod, x, _GATE2, self.ffn(h))


class MoTLayer(nn.Module):
    """One layer: every expert's block around a single joint masked attention call."""

    def __init__(self, widths: dict[str, int], config: TransformerConfig) -> None:
        super().__init__()
        self.blocks = nn.ModuleDict({name: ExpertBlock(width, config) for name, width in widths.items()})

    def forward(
        self,
        tokens: dict[str, torch.Tensor],
        mods: dict[str, Modulation],
        mask: torch.Tensor | None,
        prefix_kv: tuple[torch.Tensor, torch.Tensor] | None = None,
        offset_included: bool = False,
    ) -> tuple[dict[str, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]:
        """Run the layer.

        Args:
            tokens: Expert name -> (B, T_e, width_e), in sequence order.
            mods: Expert name -> (B, T_e or 1, 6, width_e) conditioning.
            offset_included: ``mods`` already contain this layer's learned offset (see ``layer_modulations``).
            mask: (T_q, T_prefix + T_q) bool, True = may attend; None = full attention.
            prefix_kv: Cached (keys, values), each (B, heads, T_prefix, head_dim), placed before the new keys.

        Returns:
            (new tokens per expert, this layer's (keys, values) of the new tokens).
        """
        qs, ks, vs, layer_mods = [], [], [], {}
        for name, x in tokens.items():
            block = self.blocks[name]
            layer_mods[name] = mods[name] if offset_included else mods[name] + block.modulation
            q, k, v = block.project_qkv(x, layer_mods[name])
            qs.append(q), ks.append(k), vs.append(v)
        if len(qs) == 1:  # one expert (cached inference steps): no concatenation needed
            q, k, v = qs[0], ks[0], vs[0]
        else:
            q, k, v = torch.cat(qs, dim=2), torch.cat(ks, dim=2), torch.cat(vs, dim=2)  # (B, H, T_q, hd)
        if prefix_kv is not None:
            keys, values = torch.cat([prefix_kv[0], k], dim=2), torch.cat([prefix_kv[1], v], dim=2)
        else:
            keys, values = k, v
        attended = F.scaled_dot_product_attention(q, keys, values, attn_mask=mask)  # (B, H, T_q, hd)
        batch, heads, t_q, head_dim = attended.shape
        attended = attended.transpose(1, 2).reshape(batch, t_q, heads * head_dim)  # (B, T_q, H * hd)
        out, start = {}, 0
        for name, x in tokens.items():
            stop = start + x.shape[1]
            out[name] = self.blocks[name].finish(x, attended[:, start:stop], layer_mods[name])
            start = stop
        return out, (k, v)


@dataclass(frozen=True)
class MoTOutput:
    """Result of :meth:`MixtureOfTransformers.forward`.

    Attributes:
        tokens: Expert name -> (B, T_e, width_e) final-layer tokens.
        hidden: Per layer, expert name -> (B, T_e, width_e) output tokens; None unless requested.
        kv: Per layer, (keys, values) of the processed tokens, each (B, heads, T, head_dim); None unless
            requested.
    """

    tokens: dict[str, torch.Tensor]
    hidden: tuple[dict[str, torch.Tensor], ...] | None
    kv: tuple[tuple[torch.Tensor, torch.Tensor], ...] | None


class MixtureOfTransformers(nn.Module):
    """Stack of MoT layers plus each expert's AdaLN conditioning projection.

    Args:
        config: Shared depth, heads and head size.
        widths: Expert name -> residual width, in sequence order.
    """

    def __init__(self, config: TransformerConfig, widths: dict[str, int]) -> None:
        super().__init__()
        self.widths = dict(widths)
        self.adaln = nn.ModuleDict(
            {name: nn.Sequential(nn.SiLU(), nn.Linear(config.cond_dim, 6 * w)) for name, w in widths.items()}
        )
        self.layers = nn.ModuleList(MoTLayer(self.widths, config) for _ in range(config.num_layers))

    def modulation(self, name: str, cond: torch.Tensor, groups: torch.Tensor | None) -> torch.Tensor:
        """Expert conditioning per token.

        Args:
            name: Expert name.
            cond: (B, G, cond_dim) one conditioning vector per time group (e.g. G=2: anchor r=0, futures r).
            groups: (T_e,) int64 group of each token, or None when G == 1 (broadcast over tokens).

        Returns:
            (B, T_e or 1, 6, width) modulation.
        """
        batch, n_groups, _ = cond.shape
        mod = self.adaln[name](cond).view(batch, n_groups, 6, self.widths[name])
        if groups is None:
            if n_groups != 1:
                raise ShapeError(f"cond[{name!r}]: expected 1 group without a group index, got {n_groups}")
            return mod
        return mod[:, groups]  # (B, T_e, 6, width)

    def run_modulation(self, name: str, cond: torch.Tensor, sizes: tuple[int, ...]) -> RunModulation:
        """Expert conditioning of contiguous token runs, run g conditioned on ``cond[:, g]``.

        Args:
            name: Expert name.
            cond: (B, G, cond_dim) one conditioning vector per run.
            sizes: Tokens in each of the G runs.

        Returns:
            The `RunModulation`; the same result as :meth:`modulation` with each run's group index repeated.
        """
        batch, n_groups, _ = cond.shape
        if len(sizes) != n_groups:
            raise ShapeError(f"cond[{name!r}]: {n_groups} groups for {len(sizes)} runs {tuple(sizes)}")
        values = self.adaln[name](cond).view(batch, n_groups, 6, self.widths[name])
        return RunModulation(values, tuple(int(n) for n in sizes))

    def layer_modulations(self, mods: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], ...]:
        """Per-layer modulations (shared conditioning + each layer's offset), e.g. precomputed for all Euler
        steps at once; pass the result to :meth:`forward` as ``mods``."""
        return tuple({name: m + layer.blocks[name].modulation for name, m in mods.items()} for layer in self.layers)

    def forward(
        self,
        tokens: dict[str, torch.Tensor],
        mods: dict[str, Modulation] | tuple[dict[str, Modulation], ...],
        mask: torch.Tensor | None,
        prefix_kv: tuple[tuple[torch.Tensor, torch.Tensor], ...] | None = None,
        return_hidden: bool = False,
        return_kv: bool = False,
    ) -> MoTOutput:
        """Run all layers.

        Args:
            tokens: Expert name -> (B, T_e, width_e) input tokens, in sequence order.
            mods: Expert name -> modulation from :meth:`modulation` (shared by all layers), or a per-layer
                tuple from :meth:`layer_modulations`.
            mask: (T_q, T_prefix + T_q) bool attention mask or None.
            prefix_kv: Per-layer cached (keys, values) of earlier tokens (e.g. the f0/a0 prefill).
            return_hidden: Also return every layer's output tokens.
            return_kv: Also return every layer's keys and values of ``tokens``.

        Returns:
            :class:`MoTOutput`.
        """
        if prefix_kv is not None and len(prefix_kv) != len(self.layers):
            raise ShapeError(f"prefix_kv: expected {len(self.layers)} layers, got {len(prefix_kv)}")
        hidden, kv = [], []
        per_layer = isinstance(mods, tuple)
        for i, layer in enumerate(self.layers):
            layer_mods = mods[i] if per_layer else mods
            tokens, layer_kv = layer(tokens, layer_mods, mask, None if prefix_kv is None else prefix_kv[i],
                                     offset_included=per_layer)
            if return_hidden:
                hidden.append(tokens)
            if return_kv:
                kv.append(layer_kv)
        return MoTOutput(tokens=tokens, hidden=tuple(hidden) if return_hidden else None,
                         kv=tuple(kv) if return_kv else None)
