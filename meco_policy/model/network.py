"""The joint network of MECo-WAM: embeddings, conditioning, the mixture of transformers and the velocity heads.

``WAMNetwork.denoise`` is one joint pass over X = [X_v, X_a, X_4d] under the expert-level mask of ``mask.py``.
The training graph (``modeling_meco.MecoWAM``) builds it with the 4D expert; the deployed graph
(``deployed.DeployedMecoWAM``) holds a copy without it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from meco_policy.errors import ShapeError
from meco_policy.model.configuration_meco import MecoConfig
from meco_policy.model.language import LanguageEncoder
from meco_policy.model.mask import token_mask
from meco_policy.model.mot import MixtureOfTransformers, TimestepEmbedder
from meco_policy.model.slots import SlotLayout, build_layout


@dataclass
class NetworkInputs:
    """Inputs of one joint denoising pass (noisy futures already built).

    Attributes:
        video: (B, F, N_patch, D_lat): f0 clean, f1..fh noisy.
        state: (B, anchor_dim) clean a0: normalised agent_pos (+ cube features with the localiser).
        actions: (B, H, action_dim) noisy a1..ah.
        instruction_ids: (B, L) int64.
        r: (B,) flow time of the noisy slots.
        geometry: (B, F, N_patch, D_geo): g0 clean, g1..gh noisy; None without the 4D expert.
        r_action: (B,) flow time of the noisy actions when it differs from ``r`` (``flow.action_shift``).
    """

    video: torch.Tensor
    state: torch.Tensor
    actions: torch.Tensor
    instruction_ids: torch.Tensor
    r: torch.Tensor
    geometry: torch.Tensor | None = None
    r_action: torch.Tensor | None = None


@dataclass
class NetworkOutputs:
    """Velocities of the future slots and the final-layer tokens.

    Attributes:
        video_velocity: (B, F - 1, N_patch, D_lat).
        action_velocity: (B, H, action_dim).
        geo_velocity: (B, F - 1, N_patch, D_geo), or None.
        tokens: Expert -> (B, T_e, width_e) final-layer tokens (anchor first).
        hidden: Per layer, expert -> (B, T_e, width_e); None unless requested.
        kv: Per layer, (keys, values) of the whole sequence, each (B, heads, T, head_dim); None unless
            requested.
        language: (B, cond_dim) pooled instruction conditioning.
    """

    video_velocity: torch.Tensor
    action_velocity: torch.Tensor
    geo_velocity: torch.Tensor | None
    tokens: dict[str, torch.Tensor]
    hidden: tuple[dict[str, torch.Tensor], ...] | None
    kv: tuple[tuple[torch.Tensor, torch.Tensor], ...] | None = None
    language: torch.Tensor | None = None


class OutputHead(nn.Module):
    """Final AdaLN (shift, scale from the noisy-time conditioning) and a linear velocity read-out."""

    def __init__(self, width: int, out_dim: int, cond_dim: int, eps: float) -> None:
        super().__init__()
        self.width = width
        self.norm = nn.LayerNorm(width, elementwise_affine=False, eps=eps)
        self.adaln = nn.Sequential(nn.SiLU(), nn.Linear(cond_dim, 2 * width))
        offset = torch.randn(2, width) / width**0.5
        offset[1] += 1.0  # row 1 is the multiplicative scale itself (1 + learned)
        self.modulation = nn.Parameter(offset)
        self.proj = nn.Linear(width, out_dim)

    def head_modulation(self, cond: torch.Tensor) -> torch.Tensor:
        """(B, G, cond_dim) conditioning -> (B, G, 2, width) shift/scale."""
        return self.adaln(cond).view(cond.shape[0], cond.shape[1], 2, self.width) + self.modulation

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None = None, mod: torch.Tensor | None = None) -> torch.Tensor:
        """(B, T, width) future tokens and either (B, cond_dim) noisy-time conditioning or a precomputed
        (B, 1, 2, width) modulation -> (B, T, out_dim)."""
        mod = self.head_modulation(cond.unsqueeze(1)) if mod is None else mod
        return self.proj(torch.addcmul(mod[:, :, 0], self.norm(x), mod[:, :, 1]))


def _param(*shape: int) -> nn.Parameter:
    return nn.Parameter(torch.randn(*shape) * 0.02)


class WAMNetwork(nn.Module):
    """Embeddings, conditioning, the mixture of transformers and the velocity heads.

    Args:
        config: Model configuration.
        include_geo: Build the 4D expert (training graph) or not (fastwam / deployed graph).
    """

    def __init__(self, config: MecoConfig, include_geo: bool) -> None:
        super().__init__()
        self.config, self.include_geo = config, include_geo
        self.layout: SlotLayout = build_layout(config, include_geo)
        t, s = config.transformer, config.slots
        n_frames, n_patch = 1 + len(s.keyframes), config.tokens_per_frame
        widths = {"video": t.video_width, "action": t.action_width}
        if include_geo:
            widths["geo"] = t.geo_width
        self.time_embed = TimestepEmbedder(t.time_freq_dim, t.cond_dim)
        self.language = LanguageEncoder(config.language, t.cond_dim)
        self.video_in = nn.Linear(config.latent_token_dim, t.video_width)
        self.video_frame_pos, self.video_patch_pos = _param(n_frames, t.video_width), _param(n_patch, t.video_width)
        self.state_in = nn.Linear(config.anchor_dim, t.action_width)
        self.action_in = nn.Linear(s.action_dim, t.action_width)
        self.action_step_pos = _param(s.horizon + 1, t.action_width)  # step 0 = a0
        self.mot = MixtureOfTransformers(t, widths)
        self.video_head = OutputHead(t.video_width, config.latent_token_dim, t.cond_dim, t.norm_eps)
        self.action_head = OutputHead(t.action_width, s.action_dim, t.cond_dim, t.norm_eps)
        if include_geo:
            self.geo_in = nn.Linear(config.teacher.geometry_dim, t.geo_width)
            self.geo_frame_pos, self.geo_patch_pos = _param(n_frames, t.geo_width), _param(n_patch, t.geo_width)
            self.geo_head = OutputHead(t.geo_width, config.teacher.geometry_dim, t.cond_dim, t.norm_eps)
        reads = config.variant.future_geo_reads_video_action
        self.register_buffer("mask_read_off", token_mask(self.layout, False, reads), persistent=False)
        self.register_buffer("mask_read_on", token_mask(self.layout, True, reads), persistent=False)

    # -------------------------------------------------------------------------------------- embeddings
    def embed_video(self, latents: torch.Tensor, first_frame: int) -> torch.Tensor:
        """(B, F', N, D_lat) tokens of frames first_frame.. -> (B, F' N, d_v)."""
        frames = latents.shape[1]
        x = self.video_in(latents) + self.video_frame_pos[first_frame:first_frame + frames, None]
        return (x + self.video_patch_pos).flatten(1, 2)

    def embed_geo(self, tokens: torch.Tensor, first_frame: int) -> torch.Tensor:
        """(B, F', N, D_geo) -> (B, F' N, d_4d)."""
        frames = tokens.shape[1]
        x = self.geo_in(tokens) + self.geo_frame_pos[first_frame:first_frame + frames, None]
        return (x + self.geo_patch_pos).flatten(1, 2)

    def embed_state(self, state: torch.Tensor) -> torch.Tensor:
        """(B, anchor_dim) -> (B, 1, d_a), the a0 token."""
        return (self.state_in(state) + self.action_step_pos[0]).unsqueeze(1)

    def embed_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """(B, H, action_dim) noisy steps 1..H -> (B, H, d_a)."""
        return self.action_in(actions) + self.action_step_pos[1:]

    def flow_condition(self, r: torch.Tensor, language: torch.Tensor | None) -> torch.Tensor:
        """Conditioning of time r (B,) or (B, G), plus pooled language (B, cond) when given -> (B, G, cond)."""
        r = r.view(r.shape[0], -1)
        cond = self.time_embed(r * self.config.flow.num_train_timesteps)
        return cond if language is None else cond + language.unsqueeze(1)

    # --------------------------------------------------------------------------------- joint denoising
    def denoise(self, inputs: NetworkInputs, read_edge: bool, return_hidden: bool = False,
                return_kv: bool = False) -> NetworkOutputs:
        """One joint pass over X = [X_v, X_a, X_4d] (training graph; also the uncached reference).

        Args:
            inputs: Clean anchors and noisy futures.
            read_edge: gamma_s, whether future video/action queries may read g0.
            return_hidden: Also return every layer's tokens.
            return_kv: Also return every layer's keys and values.

        Returns:
            :class:`NetworkOutputs`.
        """
        if self.include_geo and inputs.geometry is None:
            raise ShapeError("geometry: required when the 4D expert is present")
        language = self.language(inputs.instruction_ids)  # (B, cond)
        zero = torch.zeros_like(inputs.r)
        times = torch.stack([zero, inputs.r], dim=1)  # (B, 2): group 0 anchors (clean), group 1 noisy futures
        cond_va, cond_geo = self.flow_condition(times, language), self.flow_condition(times, None)
        tokens = {"video": self.embed_video(inputs.video, 0),
                  "action": torch.cat([self.embed_state(inputs.state), self.embed_actions(inputs.actions)], 1)}
        cond_a = cond_va
        if inputs.r_action is not None:
            cond_a = self.flow_condition(torch.stack([zero, inputs.r_action], dim=1), language)
        conds = {"video": cond_va, "action": cond_a}
        if self.include_geo:
            tokens["geo"], conds["geo"] = self.embed_geo(inputs.geometry, 0), cond_geo
        runs = {e: self.layout.time_runs(e) for e in tokens}
        mods = {e: self.mot.run_modulation(e, conds[e], runs[e]) for e in tokens}
        mask = self.mask_read_on if read_edge else self.mask_read_off
        out = self.mot(tokens, mods, mask, return_hidden=return_hidden, return_kv=return_kv)
        heads = self._heads(out.tokens, cond_va[:, 1], cond_a[:, 1], cond_geo[:, 1], inputs, out.hidden)
        heads.kv, heads.language = out.kv, language
        return heads

    def action_context(self, kv: tuple[tuple[torch.Tensor, torch.Tensor], ...],
                       read_edge: bool) -> tuple[tuple[torch.Tensor, torch.Tensor], ...]:
        """Per-layer keys/values of the slots future actions read besides their own: f0, a0 and, with the
        read edge, g0 (sliced from a joint pass's ``kv``)."""
        names = ["f0", "a0"] + (["g0"] if read_edge and self.include_geo else [])
        index = torch.cat([torch.arange(self.layout.slot(n).start, self.layout.slot(n).stop) for n in names])
        index = index.to(kv[0][0].device)
        return tuple((k.index_select(2, index), v.index_select(2, index)) for k, v in kv)

    def action_velocity_from_context(self, context: tuple[tuple[torch.Tensor, torch.Tensor], ...],
                                     noisy_actions: torch.Tensor, r: torch.Tensor,
                                     language: torch.Tensor) -> torch.Tensor:
        """Velocity (B, H, action_dim) of noisy actions at time r (B,), given the keys/values of what they
        read (`action_context`) and the pooled language (B, cond_dim)."""
        cond = self.flow_condition(r, language)  # (B, 1, cond)
        mods = {"action": self.mot.modulation("action", cond, None)}
        out = self.mot({"action": self.embed_actions(noisy_actions)}, mods, None, prefix_kv=context)
        return self.action_head(out.tokens["action"], cond[:, 0])

    def _heads(self, tokens, cond_noisy, cond_action, cond_geo_noisy, inputs: NetworkInputs, hidden) -> NetworkOutputs:
        n_patch = self.config.tokens_per_frame
        b, frames = inputs.video.shape[:2]
        video_v = self.video_head(tokens["video"][:, n_patch:], cond_noisy).view(b, frames - 1, n_patch, -1)
        action_v = self.action_head(tokens["action"][:, 1:], cond_action)
        geo_v = None
        if self.include_geo:
            geo_v = self.geo_head(tokens["geo"][:, n_patch:], cond_geo_noisy).view(b, frames - 1, n_patch, -1)
        return NetworkOutputs(video_velocity=video_v, action_velocity=action_v, geo_velocity=geo_v,
                              tokens=tokens, hidden=hidden)

