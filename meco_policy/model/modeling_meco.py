"""MECo-WAM: video, action and training-only 4D experts over one masked joint attention.

Data flow of a training step (paper section 3):

1. ``TrainBatch`` -> clean targets: future video latents Y_v, actions Y_a, future teacher geometry Y_g.
2. One flow time r per sample; noisy futures (1 - r) Y + r eps; anchors f0, a0, g0 stay clean (time 0).
3. ``WAMNetwork.denoise``: embed X = [X_v, X_a, X_4d], run the mixture of transformers under the mask of
   ``mask.py`` (g0 read edge gamma_s ~ Bernoulli(p(s))), predict velocities of the future slots.
4. Losses: L_video, L_action (flow matching, futures only), L_4d = alpha_geo L_geo + alpha_tem L_tem
   (+ the 4D expert's own denoising term), total = lambda_v L_video + lambda_a L_action + lambda_4d L_4d.

``MecoWAM.deploy()`` copies the video/action part into ``deployed.DeployedMecoWAM`` (no 4D expert, teacher or
alignment modules); the network itself is ``network.WAMNetwork``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import nn

from meco_policy.errors import ShapeError, expect_shape
from meco_policy.model.configuration_meco import MecoConfig
from meco_policy.model.deployed import DeployedMecoWAM
from meco_policy.model.flow_matching import FlowMatching, flow_matching_loss, noise_like
from meco_policy.model.losses import RelationalDistillation, total_loss
from meco_policy.model.mask import token_mask
from meco_policy.model.network import NetworkInputs, NetworkOutputs, WAMNetwork
from meco_policy.model.read_schedule import read_prob, sample_read_edge
from meco_policy.model.slots import SlotLayout, action_segment_bounds
from meco_policy.model.state_targets import CUBE_FEATURE_DIM


# ------------------------------------------------------------------------------------------------ batches
@dataclass
class TrainBatch:
    """One batch of training chunks (F = 1 + number of keyframes, frames at offsets 0, k1, k2, ..., kh).

    Attributes:
        video_latents: (B, F, N_patch, D_lat) frozen-tokenizer latent tokens.
        geometry_tokens: (B, F, N_patch, D_geo) frozen-teacher tokens; may be None for ``fastwam``.
        geometry_valid: (B, F, N_patch) bool teacher validity; may be None for ``fastwam``.
        state: (B, anchor_dim) normalised proprioception at step 0 (agent_pos), + cube features with the localiser.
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

    def split(self, n: int) -> tuple["TrainBatch", "TrainBatch"]:
        """The first `n` windows and the rest, as two batches."""
        parts = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        head = {k: None if v is None else v[:n] for k, v in parts.items()}
        tail = {k: None if v is None else v[n:] for k, v in parts.items()}
        return TrainBatch(**head), TrainBatch(**tail)

    def to(self, device: torch.device | str) -> "TrainBatch":
        """Copy of the batch on ``device``."""
        return TrainBatch(**{f.name: None if getattr(self, f.name) is None else getattr(self, f.name).to(device)
                             for f in dataclasses.fields(self)})


def validate_batch(batch: TrainBatch, config: MecoConfig) -> None:
    """Raise ShapeError unless ``batch`` matches the configured layout."""
    b, f = batch.batch_size, 1 + len(config.slots.keyframes)
    n = config.tokens_per_frame
    expect_shape("video_latents", tuple(batch.video_latents.shape), (b, f, n, config.latent_token_dim))
    expect_shape("state", tuple(batch.state.shape), (b, config.anchor_dim))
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
class MecoOutput:
    """Training forward result.

    Attributes:
        loss: Scalar L_total (differentiable).
        components: Detached scalars to log: loss_video, loss_action, loss_4d, loss_geo, loss_tem,
            loss_geo_denoise, read_edge (gamma_s as 0/1), read_prob (p(s)), flow_time_mean.
    """

    loss: torch.Tensor
    components: dict[str, torch.Tensor]


class StateHead(nn.Module):
    """Training-only read-out: final-layer f0 video tokens (B, N, d_v) -> cube features (B, 15)."""

    def __init__(self, n_patch: int, width: int, hidden: int, eps: float) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width, eps=eps)
        self.mlp = nn.Sequential(nn.Linear(n_patch * width, hidden), nn.GELU(), nn.Linear(hidden, CUBE_FEATURE_DIM))

    def forward(self, f0_tokens: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.norm(f0_tokens).flatten(1))  # (B, N * d_v) -> (B, 15)


# ---------------------------------------------------------------------------------------- training model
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
        self.action_flow = FlowMatching(config.flow, shift=config.flow.action_shift_value)
        lay = self.network.layout
        f0, a0 = lay.slot("f0"), lay.slot("a0")
        anchors = list(range(f0.start, f0.stop)) + [a0.start]
        self.register_buffer("anchor_mask", token_mask(lay, read_edge=False)[anchors][:, anchors].contiguous(),
                             persistent=False)  # [f0, a0], as the deployed prefill encodes them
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
                read_edge: bool | None = None, action_only: int = 0) -> MecoOutput:
        """Training loss of one batch.

        Args:
            batch: The batch (see :class:`TrainBatch`).
            step: Optimisation step s (drives the read schedule p(s)).
            generator: Source of r, eps and gamma_s (CPU or on the batch's device); None = global RNG.
            read_edge: Force gamma_s instead of sampling it (tests, analysis).
            action_only: How many of the batch's last windows train only the action path (`_action_only_loss`);
                the others go through the joint pass.

        Returns:
            :class:`MecoOutput` with the total loss and its components.
        """
        validate_batch(batch, self.config)
        if not 0 <= action_only < batch.batch_size:
            raise ShapeError(f"action_only: expected 0 <= action_only < batch size {batch.batch_size}, "
                             f"got {action_only}")
        batch, action_batch = batch.split(batch.batch_size - action_only) if action_only else (batch, None)
        gamma = self.read_edge_for_step(step, generator) if read_edge is None else bool(read_edge)
        r = self.flow.sample_times(batch.batch_size, batch.video_latents.device, generator)
        clean_video, clean_actions = batch.video_latents[:, 1:], batch.actions
        eps_video, eps_actions = noise_like(clean_video, generator), noise_like(clean_actions, generator)
        video = torch.cat([batch.video_latents[:, :1], self.flow.interpolate(clean_video, eps_video, r)], 1)
        r_action = None
        if self.action_flow.shift != self.flow.shift:
            r_action = self.action_flow.sample_times(batch.batch_size, batch.video_latents.device, generator)
        inputs = NetworkInputs(video=video, state=batch.state, instruction_ids=batch.instruction_ids, r=r,
                               actions=self.flow.interpolate(clean_actions, eps_actions, r if r_action is None else r_action),
                               r_action=r_action)
        eps_geo = None
        if self.network.include_geo:
            clean_geo = batch.geometry_tokens[:, 1:]
            eps_geo = noise_like(clean_geo, generator)
            inputs.geometry = torch.cat([batch.geometry_tokens[:, :1], self.flow.interpolate(clean_geo, eps_geo, r)], 1)
        extra = self.config.flow.action_samples - 1
        out = self.network.denoise(inputs, gamma, return_kv=extra > 0)
        l_video = flow_matching_loss(out.video_velocity, self.flow.target(clean_video, eps_video))
        l_action = flow_matching_loss(out.action_velocity, self.flow.target(clean_actions, eps_actions))
        if extra:
            extra_loss = self._extra_action_loss(clean_actions, out, gamma, extra, generator)
            l_action = (l_action + extra * extra_loss) / (1 + extra)
        if action_batch is not None and not (gamma and self.network.include_geo):  # they carry no g0 to read
            only = self._action_only_loss(action_batch, generator)
            l_action = (batch.batch_size * l_action + action_only * only) / (batch.batch_size + action_only)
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

    def _extra_action_loss(self, clean_actions: torch.Tensor, out: NetworkOutputs, read_edge: bool, extra: int,
                           generator: torch.Generator | None) -> torch.Tensor:
        """Action flow-matching loss of `extra` more noise draws per window, on the joint pass's anchor K/V."""
        context = tuple((k.repeat(extra, 1, 1, 1), v.repeat(extra, 1, 1, 1))
                        for k, v in self.network.action_context(out.kv, read_edge))
        clean = clean_actions.repeat(extra, 1, 1)
        r = self.action_flow.sample_times(clean.shape[0], clean.device, generator)
        eps = noise_like(clean, generator)
        velocity = self.network.action_velocity_from_context(context, self.flow.interpolate(clean, eps, r), r,
                                                             out.language.repeat(extra, 1))
        return flow_matching_loss(velocity, self.flow.target(clean, eps))

    def action_only_velocity(self, batch: TrainBatch, noisy_actions: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        """Velocity (B, H, action_dim) of `noisy_actions` at time r (B,) through the deployed graph: f0 and a0
        encoded self-only at time 0, then the chunk reads their keys and values (no future video or 4D tokens).
        With the read edge off it equals the joint pass's action velocity for the same inputs."""
        net = self.network
        language = net.language(batch.instruction_ids)
        cond = net.flow_condition(torch.zeros_like(r), language)
        tokens = {"video": net.embed_video(batch.video_latents[:, :1], 0), "action": net.embed_state(batch.state)}
        mods = {e: net.mot.modulation(e, cond, None) for e in tokens}
        context = net.mot(tokens, mods, self.anchor_mask, return_kv=True).kv
        return net.action_velocity_from_context(context, noisy_actions, r, language)

    def _action_only_loss(self, batch: TrainBatch, generator: torch.Generator | None) -> torch.Tensor:
        """Action flow-matching loss of windows trained through `action_only_velocity`."""
        clean = batch.actions
        r = self.action_flow.sample_times(batch.batch_size, clean.device, generator)
        eps = noise_like(clean, generator)
        velocity = self.action_only_velocity(batch, self.flow.interpolate(clean, eps, r), r)
        return flow_matching_loss(velocity, self.flow.target(clean, eps))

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

    def deploy(self) -> DeployedMecoWAM:
        """Inference graph: a copy of the video and action experts only (no 4D expert, teacher or alignment)."""
        network = WAMNetwork(self.config, include_geo=False)
        source = self.network.state_dict()
        network.load_state_dict({k: source[k] for k in network.state_dict()}, strict=True)
        device = next(self.parameters()).device
        return DeployedMecoWAM(self.config, network).to(device).eval()


def build_model(preset: str = "tiny", variant: str = "meco", /, **overrides) -> MecoWAM:
    """Training model for a preset and an ablation variant (see ``MecoConfig.create`` for overrides)."""
    return MecoWAM(MecoConfig.create(preset, variant, **overrides))
