"""MECo-WAM: video, action and training-only 4D experts over one masked joint attention.

Data flow of a training step (paper section 3):

1. ``TrainBatch`` -> clean targets: future video latents Y_v, actions Y_a, future teacher geometry Y_g.
2. One flow time r per sample; noisy futures (1 - r) Y + r eps; anchors f0, a0, g0 stay clean (time 0).
3. ``WAMNetwork.denoise``: embed X = [X_v, X_a, X_4d], run the mixture of transformers under the mask of
   ``mask.py`` (g0 read edge gamma_s ~ Bernoulli(p(s))), predict velocities of the future slots.
4. Losses: L_video, L_action (flow matching, futures only), L_4d = alpha_geo L_geo + alpha_tem L_tem
   (+ the 4D expert's own denoising term), total = lambda_v L_video + lambda_a L_action + lambda_4d L_4d.

``MecoWAM.deploy()`` copies the video/action part into ``DeployedMecoWAM``: no 4D expert, teacher or alignment
modules. Since f0 and a0 are self-only and clean, their per-layer keys/values are computed once (``prefill``)
and each of the N Euler steps runs the action tokens only (``action_velocity``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import nn

from meco_policy.configuration_meco import MecoConfig
from meco_policy.errors import ShapeError, expect_shape
from meco_policy.flow_matching import FlowMatching, flow_matching_loss
from meco_policy.language import LanguageEncoder
from meco_policy.losses import RelationalDistillation, total_loss
from meco_policy.mask import token_mask
from meco_policy.mot import MixtureOfTransformers, TimestepEmbedder
from meco_policy.read_schedule import read_prob, sample_read_edge
from meco_policy.slots import SlotLayout, action_segment_bounds, build_layout
from meco_policy.state_targets import CUBE_FEATURE_DIM
from meco_policy.tokenizer import patchify


# ------------------------------------------------------------------------------------------------ batches
@dataclass
class TrainBatch:
    """One batch of training chunks (F = 1 + number of keyframes, frames at offsets 0, k1, k2, ..., kh).

    Attributes:
        video_latents: (B, F, N_patch, D_lat) frozen-tokenizer latent tokens.
        geometry_tokens: (B, F, N_patch, D_geo) frozen-teacher tokens; may be None for ``fastwam``.
        geometry_valid: (B, F, N_patch) bool teacher validity; may be None for ``fastwam``.
        state: (B, state_dim) normalised proprioception at step 0 (agent_pos).
        actions: (B, H, action_dim) normalised actions of steps 1..H.
        instruction_ids: (B, L) int64 word ids (``language.WordHashTokenizer``).
        cube_targets: (B, 15) privileged cube features of frame f0 (`state_targets.state_head_targets`),
            the state head's targets; None when the head is off.
    """

    video_latents: torch.Tensor
    geometry_tokens: torch.Tensor | None
    geometry_valid: torch.Tensor | None
    state: torch.Tensor
    actions: torch.Tensor
    instruction_ids: torch.Tensor
    cube_targets: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        """B."""
        return self.video_latents.shape[0]

    def to(self, device: torch.device | str) -> "TrainBatch":
        """Copy of the batch on ``device``."""
        return TrainBatch(**{f.name: None if getattr(self, f.name) is None else getattr(self, f.name).to(device)
                             for f in dataclasses.fields(self)})


def validate_batch(batch: TrainBatch, config: MecoConfig) -> None:
    """Raise ShapeError unless ``batch`` matches the configured layout."""
    b, f = batch.batch_size, 1 + len(config.slots.keyframes)
    n = config.tokens_per_frame
    expect_shape("video_latents", tuple(batch.video_latents.shape), (b, f, n, config.latent_token_dim))
    expect_shape("state", tuple(batch.state.shape), (b, config.slots.state_dim))
    expect_shape("actions", tuple(batch.actions.shape), (b, config.slots.horizon, config.slots.action_dim))
    expect_shape("instruction_ids", tuple(batch.instruction_ids.shape), (b, None))
    if config.loss.state > 0:
        if batch.cube_targets is None:
            raise ShapeError("cube_targets: required when loss.state > 0 (the state head is on)")
        expect_shape("cube_targets", tuple(batch.cube_targets.shape), (b, CUBE_FEATURE_DIM))
    if config.variant.geo_expert:
        if batch.geometry_tokens is None or batch.geometry_valid is None:
            raise ShapeError(f"geometry_tokens/geometry_valid: required by variant {config.variant.name!r}")
        expect_shape("geometry_tokens", tuple(batch.geometry_tokens.shape), (b, f, n, config.teacher.geometry_dim))
        expect_shape("geometry_valid", tuple(batch.geometry_valid.shape), (b, f, n))
        if batch.geometry_valid.dtype != torch.bool:
            raise ShapeError(f"geometry_valid: expected dtype bool, got {batch.geometry_valid.dtype}")


@dataclass
class NetworkInputs:
    """Inputs of one joint denoising pass (noisy futures already built).

    Attributes:
        video: (B, F, N_patch, D_lat): f0 clean, f1..fh noisy.
        state: (B, state_dim) clean a0.
        actions: (B, H, action_dim) noisy a1..ah.
        instruction_ids: (B, L) int64.
        r: (B,) flow time of the noisy slots.
        geometry: (B, F, N_patch, D_geo): g0 clean, g1..gh noisy; None without the 4D expert.
    """

    video: torch.Tensor
    state: torch.Tensor
    actions: torch.Tensor
    instruction_ids: torch.Tensor
    r: torch.Tensor
    geometry: torch.Tensor | None = None


@dataclass
class NetworkOutputs:
    """Velocities of the future slots and the final-layer tokens.

    Attributes:
        video_velocity: (B, F - 1, N_patch, D_lat).
        action_velocity: (B, H, action_dim).
        geo_velocity: (B, F - 1, N_patch, D_geo), or None.
        tokens: Expert -> (B, T_e, width_e) final-layer tokens (anchor first).
        hidden: Per layer, expert -> (B, T_e, width_e); None unless requested.
    """

    video_velocity: torch.Tensor
    action_velocity: torch.Tensor
    geo_velocity: torch.Tensor | None
    tokens: dict[str, torch.Tensor]
    hidden: tuple[dict[str, torch.Tensor], ...] | None


@dataclass
class MecoOutput:
    """Training forward result.

    Attributes:
        loss: Scalar L_total (differentiable).
        components: Detached scalars to log: loss_video, loss_action, loss_4d, loss_geo, loss_tem,
            loss_geo_denoise, read_edge (gamma_s as 0/1), read_prob (p(s)), flow_time_mean.
    """

    loss: torch.Tensor
    components: dict[str, torch.Tensor]


# ------------------------------------------------------------------------------------------------ network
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


class StateHead(nn.Module):
    """Training-only read-out: final-layer f0 video tokens (B, N, d_v) -> cube features (B, 15)."""

    def __init__(self, n_patch: int, width: int, hidden: int, eps: float) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width, eps=eps)
        self.mlp = nn.Sequential(nn.Linear(n_patch * width, hidden), nn.GELU(), nn.Linear(hidden, CUBE_FEATURE_DIM))

    def forward(self, f0_tokens: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.norm(f0_tokens).flatten(1))  # (B, N * d_v) -> (B, 15)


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
        self.state_in = nn.Linear(s.state_dim, t.action_width)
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
        for name in self.layout.experts:
            self.register_buffer(f"groups_{name}", self.layout.time_groups(name), persistent=False)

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
        """(B, state_dim) -> (B, 1, d_a), the a0 token."""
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
    def denoise(self, inputs: NetworkInputs, read_edge: bool, return_hidden: bool = False) -> NetworkOutputs:
        """One joint pass over X = [X_v, X_a, X_4d] (training graph; also the uncached reference).

        Args:
            inputs: Clean anchors and noisy futures.
            read_edge: gamma_s, whether future video/action queries may read g0.
            return_hidden: Also return every layer's tokens.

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
        conds = {"video": cond_va, "action": cond_va}
        if self.include_geo:
            tokens["geo"], conds["geo"] = self.embed_geo(inputs.geometry, 0), cond_geo
        mods = {e: self.mot.modulation(e, conds[e], getattr(self, f"groups_{e}")) for e in tokens}
        mask = self.mask_read_on if read_edge else self.mask_read_off
        out = self.mot(tokens, mods, mask, return_hidden=return_hidden)
        return self._heads(out.tokens, cond_va[:, 1], cond_geo[:, 1], inputs, out.hidden)

    def _heads(self, tokens, cond_noisy, cond_geo_noisy, inputs: NetworkInputs, hidden) -> NetworkOutputs:
        n_patch = self.config.tokens_per_frame
        b, frames = inputs.video.shape[:2]
        video_v = self.video_head(tokens["video"][:, n_patch:], cond_noisy).view(b, frames - 1, n_patch, -1)
        action_v = self.action_head(tokens["action"][:, 1:], cond_noisy)
        geo_v = None
        if self.include_geo:
            geo_v = self.geo_head(tokens["geo"][:, n_patch:], cond_geo_noisy).view(b, frames - 1, n_patch, -1)
        return NetworkOutputs(video_velocity=video_v, action_velocity=action_v, geo_velocity=geo_v,
                              tokens=tokens, hidden=hidden)


# ---------------------------------------------------------------------------------------- training model
def _noise_like(x: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    if generator is None or generator.device == x.device:
        return torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
    return torch.randn(x.shape, generator=generator, device=generator.device, dtype=x.dtype).to(x.device)


class MecoWAM(nn.Module):
    """Training model: the network (with the 4D expert unless ``fastwam``) plus the alignment modules.

    Args:
        config: Model configuration.
    """

    def __init__(self, config: MecoConfig) -> None:
        super().__init__()
        self.config = config
        self.network = WAMNetwork(config, include_geo=config.variant.geo_expert)
        self.flow = FlowMatching(config.flow)
        v, t = config.variant, config.transformer
        self.distill = None
        if v.geo_expert and (v.geo_loss or v.tem_loss):
            self.distill = RelationalDistillation(config.distill, t.geo_width, t.video_width, t.action_width,
                                                  v.action_aware, config.eta_effective)
        self.state_head = None
        if config.loss.state > 0:
            self.state_head = StateHead(config.tokens_per_frame, t.video_width, config.state_head.hidden, t.norm_eps)

    @property
    def layout(self) -> SlotLayout:
        """Token layout of the training graph."""
        return self.network.layout

    @property
    def tokenizer_latent_shape(self) -> tuple[int, int, int]:
        """(C, h, w) latent map the tokenizer must produce for one frame."""
        return self.config.latent_shape

    def read_edge_for_step(self, step: int, generator: torch.Generator | None = None) -> bool:
        """gamma_s for optimisation step ``step`` (always False without the read-edge variant flag)."""
        return self.config.variant.read_edge and sample_read_edge(step, self.config.read, generator)

    def forward(self, batch: TrainBatch, step: int = 0, generator: torch.Generator | None = None,
                read_edge: bool | None = None) -> MecoOutput:
        """Training loss of one batch.

        Args:
            batch: The batch (see :class:`TrainBatch`).
            step: Optimisation step s (drives the read schedule p(s)).
            generator: Source of r, eps and gamma_s (CPU or on the batch's device); None = global RNG.
            read_edge: Force gamma_s instead of sampling it (tests, analysis).

        Returns:
            :class:`MecoOutput` with the total loss and its components.
        """
        validate_batch(batch, self.config)
        gamma = self.read_edge_for_step(step, generator) if read_edge is None else bool(read_edge)
        r = self.flow.sample_times(batch.batch_size, batch.video_latents.device, generator)
        clean_video, clean_actions = batch.video_latents[:, 1:], batch.actions
        eps_video, eps_actions = _noise_like(clean_video, generator), _noise_like(clean_actions, generator)
        video = torch.cat([batch.video_latents[:, :1], self.flow.interpolate(clean_video, eps_video, r)], 1)
        inputs = NetworkInputs(video=video, state=batch.state, instruction_ids=batch.instruction_ids, r=r,
                               actions=self.flow.interpolate(clean_actions, eps_actions, r))
        eps_geo = None
        if self.network.include_geo:
            clean_geo = batch.geometry_tokens[:, 1:]
            eps_geo = _noise_like(clean_geo, generator)
            inputs.geometry = torch.cat([batch.geometry_tokens[:, :1], self.flow.interpolate(clean_geo, eps_geo, r)], 1)
        out = self.network.denoise(inputs, gamma)
        l_video = flow_matching_loss(out.video_velocity, self.flow.target(clean_video, eps_video))
        l_action = flow_matching_loss(out.action_velocity, self.flow.target(clean_actions, eps_actions))
        parts = self._four_d_terms(batch, out, eps_geo)
        loss = total_loss(l_video, l_action, parts["loss_4d"], self.config.loss)
        if self.state_head is not None:
            pred = self.state_head(out.tokens["video"][:, :self.config.tokens_per_frame])
            parts["loss_state"] = (pred - batch.cube_targets).abs().mean()
            loss = loss + self.config.loss.state * parts["loss_state"]
        p = read_prob(step, self.config.read) if self.config.variant.read_edge else 0.0
        components = {"loss_video": l_video, "loss_action": l_action, **parts,
                      "read_edge": torch.tensor(float(gamma)), "read_prob": torch.tensor(p), "flow_time_mean": r.mean()}
        return MecoOutput(loss=loss, components={k: v.detach() for k, v in components.items()})

    def _four_d_terms(self, batch: TrainBatch, out: NetworkOutputs, eps_geo: torch.Tensor | None) -> dict:
        zero = out.action_velocity.new_zeros(())
        terms = {"loss_geo": zero, "loss_tem": zero, "loss_geo_denoise": zero, "loss_4d": zero}
        if not self.network.include_geo:
            return terms
        w, v = self.config.loss, self.config.variant
        valid = batch.geometry_valid[:, 1:].unsqueeze(-1).to(out.geo_velocity.dtype)  # (B, F-1, N, 1)
        target = self.flow.target(batch.geometry_tokens[:, 1:], eps_geo)
        sq = ((out.geo_velocity - target) ** 2 * valid).sum()
        terms["loss_geo_denoise"] = sq / (valid.sum() * target.shape[-1]).clamp_min(1.0)
        if self.distill is not None:
            d = self.distill(*self._distill_inputs(batch, out.tokens), use_geo=v.geo_loss, use_tem=v.tem_loss)
            terms["loss_geo"], terms["loss_tem"] = d.geo, d.tem
        terms["loss_4d"] = w.geo * terms["loss_geo"] + w.tem * terms["loss_tem"] + w.geo_denoise * terms["loss_geo_denoise"]
        return terms

    def _distill_inputs(self, batch: TrainBatch, tokens: dict[str, torch.Tensor]) -> tuple[torch.Tensor, ...]:
        """Selected keyframes' (g_pk, g_bar_k, valid, video v^k, pooled action a_bar_k)."""
        ks = list(self.config.distill.keyframes)  # 1-based future slot indices
        b, frames, n = batch.video_latents.shape[:3]
        geo = tokens["geo"].view(b, frames, n, -1)[:, ks]  # (B, K, N, d_4d)
        video = tokens["video"].view(b, frames, n, -1)[:, ks]  # (B, K, N, d_v)
        bounds = action_segment_bounds(self.config.slots.keyframes)
        # Action tokens are [a0, step 1, ..., step H]; segment k covers steps first..last.
        action = torch.stack([tokens["action"][:, bounds[k - 1][0]:bounds[k - 1][1] + 1].mean(1) for k in ks], 1)
        return geo, batch.geometry_tokens[:, ks], batch.geometry_valid[:, ks], video, action

    def deploy(self) -> "DeployedMecoWAM":
        """Inference graph: a copy of the video and action experts only (no 4D expert, teacher or alignment)."""
        network = WAMNetwork(self.config, include_geo=False)
        source = self.network.state_dict()
        network.load_state_dict({k: source[k] for k in network.state_dict()}, strict=True)
        device = next(self.parameters()).device
        return DeployedMecoWAM(self.config, network).to(device).eval()


# ---------------------------------------------------------------------------------------- deployed model
@dataclass(frozen=True)
class PrefillCache:
    """Per-layer keys/values of the clean anchors f0 and a0, fixed for a whole denoising solve.

    Attributes:
        keys: Per layer (B, heads, N_patch + 1, head_dim).
        values: Per layer (B, heads, N_patch + 1, head_dim).
        language: (B, cond_dim) pooled instruction conditioning.
        hidden: Per layer, expert -> (B, T_anchor, width) anchor tokens; None unless requested.
    """

    keys: tuple[torch.Tensor, ...]
    values: tuple[torch.Tensor, ...]
    language: torch.Tensor
    hidden: tuple[dict[str, torch.Tensor], ...] | None = None


class DeployedMecoWAM(nn.Module):
    """Observation -> action chunk: video and action experts, anchors cached, Euler steps on actions only.

    Args:
        config: Model configuration (the 4D parts are ignored).
        network: A ``WAMNetwork`` built without the 4D expert.
    """

    def __init__(self, config: MecoConfig, network: WAMNetwork) -> None:
        super().__init__()
        if network.include_geo:
            raise ShapeError("network: the deployed graph must not contain the 4D expert")
        self.config, self.network = config, network
        self.flow = FlowMatching(config.flow)
        lay = network.layout
        full = token_mask(lay, read_edge=False)
        v0, a0 = lay.slot("f0"), lay.slot("a0")
        v_stop, a_stop = lay.expert_range("video")[1], lay.expert_range("action")[1]
        context = list(range(v0.start, v0.stop)) + [a0.start]
        action_q, video_q = list(range(a0.stop, a_stop)), list(range(v0.stop, v_stop))
        self.register_buffer("mask_prefill", full[context][:, context].contiguous(), persistent=False)
        uncached = context + action_q  # [f0, a0, a1..ah], the graph without the cache
        self.register_buffer("mask_uncached", full[uncached][:, uncached].contiguous(), persistent=False)
        # Step masks; an all-True block is passed to attention as None (cheaper, same result).
        action_mask, video_mask = full[action_q][:, context + action_q], full[video_q][:, context + video_q]
        self.register_buffer("mask_action_step", action_mask.contiguous(), persistent=False)
        self.register_buffer("mask_video_step", video_mask.contiguous(), persistent=False)
        self._action_mask_dense, self._video_mask_dense = bool(action_mask.all()), bool(video_mask.all())
        self.n_context = len(context)

    # --------------------------------------------------------------------------------------- inputs
    def frame_tokens(self, frame: torch.Tensor) -> torch.Tensor:
        """Accept (B, N_patch, D_lat) tokens or a (B, C, h, w) latent map -> (B, N_patch, D_lat)."""
        if frame.dim() == 4:
            expect_shape("frame latents", tuple(frame.shape), (None, *self.config.latent_shape))
            frame = patchify(frame, self.config.slots.patch_size)
        expect_shape("frame tokens", tuple(frame.shape), (None, self.config.tokens_per_frame,
                                                          self.config.latent_token_dim))
        return frame

    # -------------------------------------------------------------------------------------- prefill
    def prefill(self, frame_tokens: torch.Tensor, state: torch.Tensor, instruction_ids: torch.Tensor,
                return_hidden: bool = False) -> PrefillCache:
        """Encode f0 and a0 once (both self-only and clean, time 0).

        Args:
            frame_tokens: (B, N_patch, D_lat) or (B, C, h, w) current-frame latents.
            state: (B, state_dim) normalised agent_pos.
            instruction_ids: (B, L) int64.
            return_hidden: Keep every layer's anchor tokens (depth probe).

        Returns:
            :class:`PrefillCache`.
        """
        net, frame = self.network, self.frame_tokens(frame_tokens)
        expect_shape("state", tuple(state.shape), (frame.shape[0], self.config.slots.state_dim))
        language = net.language(instruction_ids)
        cond = net.flow_condition(torch.zeros(frame.shape[0], device=frame.device), language)  # (B, 1, cond)
        tokens = {"video": net.embed_video(frame.unsqueeze(1), 0), "action": net.embed_state(state)}
        mods = {e: net.mot.modulation(e, cond, None) for e in tokens}
        out = net.mot(tokens, mods, self.mask_prefill, return_hidden=return_hidden, return_kv=True)
        return PrefillCache(keys=tuple(k for k, _ in out.kv), values=tuple(v for _, v in out.kv),
                            language=language, hidden=out.hidden)

    def _cached_pass(self, cache: PrefillCache, expert: str, tokens: torch.Tensor, r: torch.Tensor,
                     mask: torch.Tensor | None) -> torch.Tensor:
        net = self.network
        cond = net.flow_condition(r, cache.language)  # (B, 1, cond)
        mods = {expert: net.mot.modulation(expert, cond, None)}
        out = net.mot({expert: tokens}, mods, mask, prefix_kv=tuple(zip(cache.keys, cache.values)))
        head = net.action_head if expert == "action" else net.video_head
        return head(out.tokens[expert], cond[:, 0])

    def action_velocity(self, cache: PrefillCache, noisy_actions: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        """Cached denoising step: velocity of the noisy actions (B, H, action_dim) at time r (B,)."""
        return self._cached_pass(cache, "action", self.network.embed_actions(noisy_actions), r,
                                 None if self._action_mask_dense else self.mask_action_step)

    def _cached_action_solve(self, cache: PrefillCache, y: torch.Tensor, sigmas: list[float]) -> torch.Tensor:
        """Euler solve of the actions with every step's conditioning computed up front in one batch.

        Same arithmetic as repeated :meth:`action_velocity` calls; the flow-time MLP and AdaLN projections of
        the N steps are evaluated together instead of once per step.
        """
        net, b = self.network, y.shape[0]
        r_all = torch.tensor(sigmas[:-1], device=y.device, dtype=y.dtype).expand(b, -1)  # (B, N)
        cond = net.flow_condition(r_all, cache.language)  # (B, N, cond)
        width = net.mot.widths["action"]
        base = net.mot.adaln["action"](cond).view(b, cond.shape[1], 6, width)  # (B, N, 6, width)
        layer_mods = net.mot.layer_modulations({"action": base})
        head_mods = net.action_head.head_modulation(cond)  # (B, N, 2, width)
        prefix = tuple(zip(cache.keys, cache.values))
        mask = None if self._action_mask_dense else self.mask_action_step
        for i, (r, r_next) in enumerate(zip(sigmas[:-1], sigmas[1:])):
            step_mods = tuple({"action": m["action"][:, i:i + 1]} for m in layer_mods)
            out = net.mot({"action": net.embed_actions(y)}, step_mods, mask, prefix_kv=prefix)
            velocity = net.action_head(out.tokens["action"], mod=head_mods[:, i:i + 1])
            y = self.flow.euler_step(y, velocity, r, r_next)
        return y

    def video_velocity(self, cache: PrefillCache, noisy_video: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        """Cached denoising step of the future video slots (B, F - 1, N_patch, D_lat) at time r (B,)."""
        b, frames, n, _ = noisy_video.shape
        velocity = self._cached_pass(cache, "video", self.network.embed_video(noisy_video, 1), r,
                                     None if self._video_mask_dense else self.mask_video_step)
        return velocity.view(b, frames, n, -1)

    def action_velocity_uncached(self, frame_tokens: torch.Tensor, state: torch.Tensor,
                                 instruction_ids: torch.Tensor, noisy_actions: torch.Tensor,
                                 r: torch.Tensor) -> torch.Tensor:
        """Reference step without the cache: one joint pass over [f0, a0, a1..ah] (f0 and a0 recomputed)."""
        net, frame = self.network, self.frame_tokens(frame_tokens)
        language = net.language(instruction_ids)
        times = torch.stack([torch.zeros_like(r), r], dim=1)
        cond = net.flow_condition(times, language)  # (B, 2, cond)
        tokens = {"video": net.embed_video(frame.unsqueeze(1), 0),
                  "action": torch.cat([net.embed_state(state), net.embed_actions(noisy_actions)], 1)}
        groups = {"video": torch.zeros(tokens["video"].shape[1], dtype=torch.long, device=frame.device),
                  "action": net.groups_action}
        mods = {e: net.mot.modulation(e, cond, groups[e]) for e in tokens}
        out = net.mot(tokens, mods, self.mask_uncached)
        return net.action_head(out.tokens["action"][:, 1:], cond[:, 1])

    # ----------------------------------------------------------------------------------- sampling
    def _solve(self, step_fn, shape: tuple[int, ...], like: torch.Tensor, num_steps: int | None,
               generator: torch.Generator | None) -> torch.Tensor:
        y = _noise_like(like.new_empty(shape), generator)
        sigmas = self.flow.inference_sigmas(num_steps).tolist()
        for r, r_next in zip(sigmas[:-1], sigmas[1:]):
            r_batch = torch.full((shape[0],), r, device=like.device, dtype=like.dtype)
            y = self.flow.euler_step(y, step_fn(y, r_batch), r, r_next)
        return y

    @torch.no_grad()
    def predict_actions(self, frame_latents_or_tokens: torch.Tensor, state: torch.Tensor,
                        instruction_ids: torch.Tensor, num_steps: int | None = None,
                        generator: torch.Generator | None = None, use_cache: bool = True) -> torch.Tensor:
        """Sample a normalised action chunk with N Euler steps (default ``flow.num_inference_steps``).

        Args:
            frame_latents_or_tokens: (B, N_patch, D_lat) tokens or (B, C, h, w) latents of the current frame.
            state: (B, state_dim) normalised agent_pos.
            instruction_ids: (B, L) int64.
            num_steps: Euler steps N.
            generator: Source of the initial noise.
            use_cache: Prefill f0/a0 once (True) or recompute them every step (reference / benchmark).

        Returns:
            (B, H, action_dim) normalised actions of steps 1..H.
        """
        frame = self.frame_tokens(frame_latents_or_tokens)
        shape = (frame.shape[0], self.config.slots.horizon, self.config.slots.action_dim)
        if use_cache:
            cache = self.prefill(frame, state, instruction_ids)
            noise = _noise_like(frame.new_empty(shape), generator)
            return self._cached_action_solve(cache, noise, self.flow.inference_sigmas(num_steps).tolist())
        step = lambda y, r: self.action_velocity_uncached(frame, state, instruction_ids, y, r)  # noqa: E731
        return self._solve(step, shape, frame, num_steps, generator)

    @torch.no_grad()
    def predict_video(self, frame_latents_or_tokens: torch.Tensor, instruction_ids: torch.Tensor,
                      num_steps: int | None = None, generator: torch.Generator | None = None,
                      state: torch.Tensor | None = None) -> torch.Tensor:
        """Sample the future keyframe latents f1..fh (for PSNR/SSIM); they never read actions.

        Returns:
            (B, F - 1, N_patch, D_lat) latent tokens (``tokenizer.unpatchify`` + ``decode`` give frames).
        """
        frame = self.frame_tokens(frame_latents_or_tokens)
        b = frame.shape[0]
        state = frame.new_zeros(b, self.config.slots.state_dim) if state is None else state  # a0: unread
        cache = self.prefill(frame, state, instruction_ids)
        shape = (b, len(self.config.slots.keyframes), self.config.tokens_per_frame, self.config.latent_token_dim)
        return self._solve(lambda y, r: self.video_velocity(cache, y, r), shape, frame, num_steps, generator)

    @torch.no_grad()
    def video_hidden_states(self, frame_latents_or_tokens: torch.Tensor, instruction_ids: torch.Tensor,
                            state: torch.Tensor | None = None) -> tuple[torch.Tensor, ...]:
        """Per-layer f0 tokens of the deployed video pathway (depth probe input).

        Returns:
            One (B, N_patch, d_v) tensor per layer, first to last.
        """
        frame = self.frame_tokens(frame_latents_or_tokens)
        state = frame.new_zeros(frame.shape[0], self.config.slots.state_dim) if state is None else state
        cache = self.prefill(frame, state, instruction_ids, return_hidden=True)
        return tuple(layer["video"] for layer in cache.hidden)


def build_model(preset: str = "tiny", variant: str = "meco", /, **overrides) -> MecoWAM:
    """Training model for a preset and an ablation variant (see ``MecoConfig.create`` for overrides)."""
    return MecoWAM(MecoConfig.create(preset, variant, **overrides))
