"""The deployed graph of MECo-WAM: observation -> action chunk with the video and action experts only.

``MecoWAM.deploy()`` copies the video/action part of the training network into ``DeployedMecoWAM``: no 4D expert,
teacher or alignment modules. Since f0 and a0 are self-only and clean, their per-layer keys/values are computed once
(``prefill``) and each of the N Euler steps runs the action tokens only (``cached_action_solve``).
``traced_sampler.py`` traces prefill + solve into one TorchScript graph.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from meco_policy.errors import ShapeError, expect_shape
from meco_policy.model.configuration_meco import MecoConfig
from meco_policy.model.flow_matching import FlowMatching, noise_like
from meco_policy.model.mask import token_mask
from meco_policy.model.network import WAMNetwork
from meco_policy.model.tokenizer import patchify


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
        self.action_flow = FlowMatching(config.flow, shift=config.flow.action_shift_value)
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
            state: (B, anchor_dim) normalised agent_pos (+ cube features with the localiser).
            instruction_ids: (B, L) int64.
            return_hidden: Keep every layer's anchor tokens (depth probe).

        Returns:
            :class:`PrefillCache`.
        """
        net, frame = self.network, self.frame_tokens(frame_tokens)
        expect_shape("state", tuple(state.shape), (frame.shape[0], self.config.anchor_dim))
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

    def cached_action_solve(self, cache: PrefillCache, y: torch.Tensor, sigmas: list[float]) -> torch.Tensor:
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
        runs = {"video": (tokens["video"].shape[1], 0), "action": (1, noisy_actions.shape[1])}  # (r = 0, r) runs
        mods = {e: net.mot.run_modulation(e, cond, runs[e]) for e in tokens}
        out = net.mot(tokens, mods, self.mask_uncached)
        return net.action_head(out.tokens["action"][:, 1:], cond[:, 1])

    # ----------------------------------------------------------------------------------- sampling
    def _solve(self, flow: FlowMatching, step_fn, shape: tuple[int, ...], like: torch.Tensor,
               num_steps: int | None, generator: torch.Generator | None, noise_scale: float = 1.0) -> torch.Tensor:
        y = noise_like(like.new_empty(shape), generator) * noise_scale
        sigmas = flow.inference_sigmas(num_steps).tolist()
        for r, r_next in zip(sigmas[:-1], sigmas[1:]):
            r_batch = torch.full((shape[0],), r, device=like.device, dtype=like.dtype)
            y = flow.euler_step(y, step_fn(y, r_batch), r, r_next)
        return y

    @torch.no_grad()
    def predict_actions(self, frame_latents_or_tokens: torch.Tensor, state: torch.Tensor,
                        instruction_ids: torch.Tensor, num_steps: int | None = None,
                        generator: torch.Generator | None = None, use_cache: bool = True,
                        noise_scale: float = 1.0) -> torch.Tensor:
        """Sample a normalised action chunk with N Euler steps (default ``flow.num_inference_steps``).

        Args:
            frame_latents_or_tokens: (B, N_patch, D_lat) tokens or (B, C, h, w) latents of the current frame.
            state: (B, anchor_dim) normalised agent_pos (+ cube features with the localiser).
            instruction_ids: (B, L) int64.
            num_steps: Euler steps N.
            generator: Source of the initial noise.
            use_cache: Prefill f0/a0 once (True) or recompute them every step (reference / benchmark).
            noise_scale: Std of the initial noise (0: a deterministic chunk from the noise mean).

        Returns:
            (B, H, action_dim) normalised actions of steps 1..H.
        """
        frame = self.frame_tokens(frame_latents_or_tokens)
        shape = (frame.shape[0], self.config.slots.horizon, self.config.slots.action_dim)
        if use_cache:
            cache = self.prefill(frame, state, instruction_ids)
            noise = noise_like(frame.new_empty(shape), generator) * noise_scale
            return self.cached_action_solve(cache, noise, self.action_flow.inference_sigmas(num_steps).tolist())
        step = lambda y, r: self.action_velocity_uncached(frame, state, instruction_ids, y, r)  # noqa: E731
        return self._solve(self.action_flow, step, shape, frame, num_steps, generator, noise_scale)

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
        state = frame.new_zeros(b, self.config.anchor_dim) if state is None else state  # a0: unread
        cache = self.prefill(frame, state, instruction_ids)
        shape = (b, len(self.config.slots.keyframes), self.config.tokens_per_frame, self.config.latent_token_dim)
        return self._solve(self.flow, lambda y, r: self.video_velocity(cache, y, r), shape, frame, num_steps,
                           generator)

    @torch.no_grad()
    def video_hidden_states(self, frame_latents_or_tokens: torch.Tensor, instruction_ids: torch.Tensor,
                            state: torch.Tensor | None = None) -> tuple[torch.Tensor, ...]:
        """Per-layer f0 tokens of the deployed video pathway (depth probe input).

        Returns:
            One (B, N_patch, d_v) tensor per layer, first to last.
        """
        frame = self.frame_tokens(frame_latents_or_tokens)
        state = frame.new_zeros(frame.shape[0], self.config.anchor_dim) if state is None else state
        cache = self.prefill(frame, state, instruction_ids, return_hidden=True)
        return tuple(layer["video"] for layer in cache.hidden)

