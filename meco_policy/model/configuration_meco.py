"""Configuration of the MECo-WAM model: one typed dataclass tree, every default stated once, here.

The tree::

    MecoConfig
    ├── variant      VariantConfig        which ablation row of the paper (fastwam ... meco)
    ├── tokenizer    TokenizerConfig      frozen conv-autoencoder video tokenizer (stands in for the Wan2.2 VAE)
    ├── slots        SlotConfig           horizon, keyframes, patch grid -> token layout (see ``slots.py``)
    ├── teacher      TeacherConfig        frozen geometry teacher (``sim`` points or ``vggt`` features)
    ├── transformer  TransformerConfig    mixture-of-transformers: shared depth/heads, per-expert width
    ├── language     LanguageConfig       word-hash instruction tokenizer + embedding
    ├── flow         FlowMatchingConfig   y_r = (1-r) y + r eps, 1000 train timesteps, shift 5.0, Euler steps
    ├── read         ReadScheduleConfig   decayed g0 read edge, p(s) linear from p_start to p_end over S_decay
    ├── distill      DistillConfig        P_align, relations, action-aware weights (tau, eta), selected keyframes
    ├── state_head   StateHeadConfig      training-only f0 -> cube poses head (simulator supervision, pruned)
    ├── localiser    LocaliserConfig      pixels -> cube poses CNN whose output joins the state anchor a0
    └── loss         LossWeights          lambda_video, lambda_action, lambda_4d, alpha_geo, alpha_tem, lambda_state

``MecoConfig.create(preset, variant, **overrides)`` builds a preset (``tiny``, ``base``, ``paper``) with the flags
of an ablation variant. ``to_dict``/``from_dict`` round-trip through JSON (checkpoints store ``config.json``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from dataclasses import dataclass, field
from typing import Any

from meco_policy.errors import ConfigError
from meco_policy.model.state_targets import CUBE_FEATURE_DIM

PRESETS = ("tiny", "base", "paper")

# Rows of the paper's ablation table. "+geo" and "+tem" each add one relation loss on top of "+read";
# "full-uniform" has both losses with uniform token weights (eta = 1); "meco" has both, action-aware.
VARIANT_FLAGS: dict[str, dict[str, bool]] = {
    "fastwam": dict(geo_expert=False, read_edge=False, geo_loss=False, tem_loss=False, action_aware=False),
    "+4d": dict(geo_expert=True, read_edge=False, geo_loss=False, tem_loss=False, action_aware=False),
    "+read": dict(geo_expert=True, read_edge=True, geo_loss=False, tem_loss=False, action_aware=False),
    "+geo": dict(geo_expert=True, read_edge=True, geo_loss=True, tem_loss=False, action_aware=True),
    "+tem": dict(geo_expert=True, read_edge=True, geo_loss=False, tem_loss=True, action_aware=True),
    "full-uniform": dict(geo_expert=True, read_edge=True, geo_loss=True, tem_loss=True, action_aware=False),
    "meco": dict(geo_expert=True, read_edge=True, geo_loss=True, tem_loss=True, action_aware=True),
}
VARIANTS = tuple(VARIANT_FLAGS)


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise ConfigError(message)


@dataclass
class VariantConfig:
    """Which parts of the method are switched on.

    Attributes:
        name: Variant name, one of ``VARIANTS`` (informational once the flags are set).
        geo_expert: Instantiate the training-only 4D expert and its g0, g1, g2, gh slots.
        read_edge: Use the decayed read edge from future video/action queries to g0 (schedule in ``read``).
        geo_loss: Add L_geo^act (within-keyframe relation matching).
        tem_loss: Add L_tem^act (relation change between consecutive keyframes).
        action_aware: Weight tokens by action relevance; False means uniform weights (eta = 1).
        future_geo_reads_video_action: Future 4D queries (g1, g2, gh) may read every video and action slot.
            The paper leaves this open; it is the path by which the 4D loss shapes the shared video-action
            representation, so it is on by default. Nothing in the video/action branches reads future 4D slots,
            so it never leaks into deployed outputs.
    """

    name: str = "meco"
    geo_expert: bool = True
    read_edge: bool = True
    geo_loss: bool = True
    tem_loss: bool = True
    action_aware: bool = True
    future_geo_reads_video_action: bool = True

    def __post_init__(self) -> None:
        _check(self.name in VARIANT_FLAGS, f"variant.name: expected one of {VARIANTS}, got {self.name!r}")
        if not self.geo_expert:
            used = [k for k in ("read_edge", "geo_loss", "tem_loss", "action_aware") if getattr(self, k)]
            _check(not used, f"variant: {used} need geo_expert=True (variant {self.name!r})")


@dataclass
class TokenizerConfig:
    """Video tokenizer: a trained convolutional autoencoder (``conv``) or fixed pixel patches (``pixels``).

    Attributes:
        kind: ``conv`` trains an autoencoder on the dataset frames; ``pixels`` needs no training: each latent
            cell is the ``pixel_factor`` x ``pixel_factor`` block of the frame average-pooled by
            ``downsample / pixel_factor``, stacked into channels (a lossless, colour-true latent of the pooled
            frame, as pixel-space video diffusion uses).
        image_hw: Input frame size (height, width) in pixels.
        latent_channels: Channels of the latent map (``pixels``: must be 3 * pixel_factor**2).
        hidden_channels: Encoder conv widths, one stride-2 stage each; the spatial downsampling factor is
            ``2 ** len(hidden_channels)``.
        foreground_weight: Training only: extra reconstruction weight of the pixels that differ from the
            training frames' per-pixel median (the moving arm and the cubes). With a plain MSE the 5-pixel
            cubes of a 96x96 frame are a rounding error and the autoencoder drops their colour, so the policy
            cannot tell them apart; 0 gives the plain MSE.
        pixel_factor: ``pixels`` only: pooled pixels per latent cell side.
    """

    kind: str = "conv"
    image_hw: tuple[int, int] = (96, 96)
    latent_channels: int = 8
    hidden_channels: tuple[int, ...] = (32, 64, 64)
    foreground_weight: float = 0.0
    pixel_factor: int = 4

    @property
    def downsample(self) -> int:
        """Spatial downsampling factor, pixels per latent cell."""
        return 2 ** len(self.hidden_channels)

    @property
    def latent_hw(self) -> tuple[int, int]:
        """Latent map size (height, width)."""
        return (self.image_hw[0] // self.downsample, self.image_hw[1] // self.downsample)

    def __post_init__(self) -> None:
        _check(len(self.hidden_channels) >= 1, "tokenizer.hidden_channels: need at least one stage")
        for axis, size in zip("HW", self.image_hw):
            _check(size % self.downsample == 0,
                   f"tokenizer.image_hw: {axis}={size} is not divisible by the downsampling {self.downsample}")
        _check(self.latent_channels >= 1, f"tokenizer.latent_channels: expected >= 1, got {self.latent_channels}")
        _check(self.foreground_weight >= 0, f"tokenizer.foreground_weight: expected >= 0, got {self.foreground_weight}")
        _check(self.kind in ("conv", "pixels"), f"tokenizer.kind: expected 'conv' or 'pixels', got {self.kind!r}")
        if self.kind == "pixels":
            r = self.pixel_factor
            _check(r >= 1 and self.downsample % r == 0,
                   f"tokenizer.pixel_factor: expected a divisor of the downsampling {self.downsample}, got {r}")
            _check(self.latent_channels == 3 * r * r, f"tokenizer.latent_channels: the pixels tokenizer with "
                   f"pixel_factor {r} has {3 * r * r} channels, got {self.latent_channels}")


@dataclass
class SlotConfig:
    """Token layout of one training chunk.

    Attributes:
        horizon: Action horizon H (steps 1..H predicted; step 0 is the state anchor a0).
        keyframes: Future frame offsets (in control steps) of the video/4D slots f1, f2, ..., fh; increasing,
            the last equals ``horizon``. Action slot k covers steps (keyframes[k-1], keyframes[k]].
        action_dim: Action vector size (six joint targets in rad + gripper width in m, normalised).
        state_dim: Proprioceptive state size (agent_pos, normalised).
        patch_size: Latent cells per token side; tokens per frame = (latent_h / p) * (latent_w / p).
    """

    horizon: int = 32
    keyframes: tuple[int, ...] = (8, 16, 32)
    action_dim: int = 7
    state_dim: int = 7
    patch_size: int = 3

    def __post_init__(self) -> None:
        ks = tuple(self.keyframes)
        _check(len(ks) >= 1, "slots.keyframes: need at least one future keyframe")
        _check(all(b > a for a, b in zip((0,) + ks, ks)), f"slots.keyframes: must increase from >0, got {ks}")
        _check(ks[-1] == self.horizon, f"slots.keyframes: last keyframe must equal horizon {self.horizon}, got {ks}")
        _check(self.patch_size >= 1, f"slots.patch_size: expected >= 1, got {self.patch_size}")


@dataclass
class TeacherConfig:
    """Frozen geometry teacher that produces the 4D tokens g0, g1, g2, gh.

    Attributes:
        kind: ``sim`` (per-patch 3D points from recorded depth + cameras) or ``vggt`` (VGGT aggregator features).
        subcells: Sim teacher: each patch is split into subcells x subcells cells; the token concatenates the
            mean 3D point (m, world frame) of each cell, so its size is 3 * subcells**2.
        max_depth_m: Sim teacher: depths beyond this (background, far plane) are invalid.
        min_valid_fraction: Sim teacher: a patch is valid when at least this fraction of its pixels are.
        vggt_token_dim: VGGT teacher: feature size of the aggregator tokens (2 x 1024 for VGGT-1B).
        vggt_image_size: VGGT teacher: frames are resized to this square size (multiple of 14).
        vggt_layer: VGGT teacher: which aggregator layer to read (-1 = final, as in the paper).
    """

    kind: str = "sim"
    subcells: int = 2
    max_depth_m: float = 5.0
    min_valid_fraction: float = 0.5
    vggt_token_dim: int = 2048
    vggt_image_size: int = 518
    vggt_layer: int = -1

    @property
    def geometry_dim(self) -> int:
        """Size D_geo of one geometry token."""
        return 3 * self.subcells**2 if self.kind == "sim" else self.vggt_token_dim

    def __post_init__(self) -> None:
        _check(self.kind in ("sim", "vggt"), f"teacher.kind: expected 'sim' or 'vggt', got {self.kind!r}")
        _check(self.subcells >= 1, f"teacher.subcells: expected >= 1, got {self.subcells}")
        _check(self.max_depth_m > 0, f"teacher.max_depth_m: expected > 0, got {self.max_depth_m}")
        _check(0 < self.min_valid_fraction <= 1, f"teacher.min_valid_fraction: expected (0, 1], "
               f"got {self.min_valid_fraction}")
        _check(self.vggt_image_size % 14 == 0, f"teacher.vggt_image_size: expected a multiple of 14, "
               f"got {self.vggt_image_size}")


@dataclass
class TransformerConfig:
    """Mixture-of-transformers sizes. All experts share depth, head count and head size; widths differ.

    Attributes:
        num_layers: Transformer layers, shared by every expert.
        num_heads: Attention heads, shared.
        head_dim: Size of one head, shared; the joint attention width is num_heads * head_dim.
        video_width: Residual width d_v of the video expert.
        action_width: Residual width d_a of the action expert.
        geo_width: Residual width d_4d of the 4D expert.
        ffn_ratio: FFN hidden size as a multiple of each expert's width.
        cond_dim: Size of the conditioning vector (flow-time embedding + pooled language).
        time_freq_dim: Size of the sinusoidal flow-time features.
        qk_norm: RMS-normalise queries and keys per head (as in Wan2.2), for stable joint attention.
        norm_eps: Epsilon of the layer norms.
    """

    num_layers: int = 4
    num_heads: int = 4
    head_dim: int = 32
    video_width: int = 128
    action_width: int = 128
    geo_width: int = 64
    ffn_ratio: float = 4.0
    cond_dim: int = 128
    time_freq_dim: int = 128
    qk_norm: bool = True
    norm_eps: float = 1e-6

    @property
    def attn_dim(self) -> int:
        """Joint attention width num_heads * head_dim."""
        return self.num_heads * self.head_dim

    def __post_init__(self) -> None:
        for name in ("num_layers", "num_heads", "head_dim", "video_width", "action_width", "geo_width",
                     "cond_dim", "time_freq_dim"):
            _check(getattr(self, name) >= 1, f"transformer.{name}: expected >= 1, got {getattr(self, name)}")
        _check(self.time_freq_dim % 2 == 0, f"transformer.time_freq_dim: expected even, got {self.time_freq_dim}")
        _check(self.ffn_ratio > 0, f"transformer.ffn_ratio: expected > 0, got {self.ffn_ratio}")


@dataclass
class LanguageConfig:
    """Instruction conditioning.

    Attributes:
        vocab_size: Hash buckets of the word tokenizer (ids 0 = padding, 1 = reserved).
        max_tokens: Instructions are truncated/padded to this many words.
        embed_dim: Word-embedding size before projection to ``transformer.cond_dim``.
    """

    vocab_size: int = 4096
    max_tokens: int = 16
    embed_dim: int = 64

    def __post_init__(self) -> None:
        _check(self.vocab_size >= 3, f"language.vocab_size: expected >= 3, got {self.vocab_size}")
        _check(self.max_tokens >= 1, f"language.max_tokens: expected >= 1, got {self.max_tokens}")


@dataclass
class FlowMatchingConfig:
    """Continuous flow matching (paper: 1000 training timesteps, shift 5.0, 10 denoising steps).

    Attributes:
        num_train_timesteps: Size of the discrete training time grid.
        shift: Time shift sigma = shift * t / (1 + (shift - 1) * t); > 1 spends more steps at high noise.
        num_inference_steps: Default number of Euler steps N at inference.
        action_samples: Training only: noise draws (each with its own flow time) of every window's action
            chunk. The first rides in the joint pass; the others reuse its f0/a0 (and g0) keys and values,
            since future actions read nothing else, so each extra draw costs only the action tokens' share
            of a step. Not in the paper.
        action_shift: Time shift of the action chunk's flow, in training and at inference; None uses
            ``shift``. The paper has one shift; a smaller one spends more training and Euler steps near the
            clean end, where a grasp's last millimetres are decided.
    """

    num_train_timesteps: int = 1000
    shift: float = 5.0
    num_inference_steps: int = 10
    action_samples: int = 1
    action_shift: float | None = None

    @property
    def action_shift_value(self) -> float:
        """The shift the action flow uses."""
        return self.shift if self.action_shift is None else self.action_shift

    def __post_init__(self) -> None:
        _check(self.num_train_timesteps >= 1, "flow.num_train_timesteps: expected >= 1")
        _check(self.shift > 0, f"flow.shift: expected > 0, got {self.shift}")
        _check(self.action_shift is None or (math.isfinite(self.action_shift) and self.action_shift > 0),
               f"flow.action_shift: expected None or finite > 0, got {self.action_shift}")
        _check(self.num_inference_steps >= 1, "flow.num_inference_steps: expected >= 1")
        _check(self.action_samples >= 1, f"flow.action_samples: expected >= 1, got {self.action_samples}")


@dataclass
class ReadScheduleConfig:
    """Decayed g0 read edge: gamma_s ~ Bernoulli(p(s)), p linear from p_start to p_end over decay_steps.

    Attributes:
        p_start: Read probability at step 0 (paper: 1.0).
        p_end: Read probability from ``decay_steps`` on (paper: 0.0; deployment assumes 0).
        decay_steps: S_decay in optimisation steps; the paper uses half of training, so set it to
            total_steps // 2.
    """

    p_start: float = 1.0
    p_end: float = 0.0
    decay_steps: int = 5000

    def __post_init__(self) -> None:
        for name in ("p_start", "p_end"):
            value = getattr(self, name)
            _check(0.0 <= value <= 1.0, f"read.{name}: expected a probability in [0, 1], got {value}")
        _check(self.decay_steps >= 1, f"read.decay_steps: expected >= 1, got {self.decay_steps}")


@dataclass
class DistillConfig:
    """Action-aware temporal geometric distillation.

    Attributes:
        keyframes: Selected keyframe set K as 1-based indices of the future slots (1, 2, ..., h).
        align_dim: Output size of P_align (student geometry features Z).
        relevance_dim: Size of the W_v / W_a projections of the action-aware weights.
        tau: Temperature of the cosine relevance s_i^k.
        eta: Uniform-prior mixing weight of the token weights (1 = uniform).
        relation_eps: Epsilon of the relation normalisation (division by the mean valid relation).
        delta_eps: Epsilon in the denominator of the relation change Delta.
        detach_relevance_inputs: Stop gradients from the weights into the video/action hidden tokens, so the
            weights (trained through W_v, W_a) cannot reshape the shared representation to game the loss.
    """

    keyframes: tuple[int, ...] = (1, 2, 3)
    align_dim: int = 64
    relevance_dim: int = 64
    tau: float = 0.2
    eta: float = 0.5
    relation_eps: float = 1e-6
    delta_eps: float = 1e-6
    detach_relevance_inputs: bool = True

    def __post_init__(self) -> None:
        ks = tuple(self.keyframes)
        _check(len(ks) >= 1 and all(b > a for a, b in zip(ks, ks[1:])),
               f"distill.keyframes: expected increasing indices, got {ks}")
        _check(self.tau > 0, f"distill.tau: expected > 0, got {self.tau}")
        _check(0.0 <= self.eta <= 1.0, f"distill.eta: expected [0, 1], got {self.eta}")


@dataclass
class LossWeights:
    """Weights of L_total = lambda_video L_video + lambda_action L_action + lambda_4d L_4d.

    Attributes:
        video: lambda_video.
        action: lambda_action.
        four_d: lambda_4d on L_4d = alpha_geo L_geo + alpha_tem L_tem (+ geo_denoise L_4d-FM).
        geo: alpha_geo.
        tem: alpha_tem.
        geo_denoise: Weight of the 4D expert's own flow-matching loss on g1, g2, gh, inside L_4d. The paper's
            total loss does not list it, but its "+4D expert" ablation row trains the 4D expert with no relation
            loss, which needs a denoising objective; 0 disables it.
        state: lambda_state on the training-only state head's L1 loss (cube poses from the f0 tokens; not in
            the paper: dense localisation supervision the simulator gives for free). 0 builds no head.
    """

    video: float = 1.0
    action: float = 1.0
    four_d: float = 0.1
    geo: float = 1.0
    tem: float = 1.0
    geo_denoise: float = 1.0
    state: float = 0.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            _check(value >= 0 and math.isfinite(value), f"loss.{f.name}: expected finite >= 0, got {value}")


@dataclass
class StateHeadConfig:
    """Training-only head that reads the final-layer f0 video tokens and predicts the cube poses.

    Like the 4D expert it exists only in training and is pruned at deployment; it is built when
    ``loss.state`` > 0. Targets: `meco_policy.model.state_targets.state_head_targets` of the frame's
    ``environment_state``.

    Attributes:
        hidden: Hidden width of its MLP.
    """

    hidden: int = 256

    def __post_init__(self) -> None:
        _check(self.hidden >= 1, f"state_head.hidden: expected >= 1, got {self.hidden}")


LOCALISER_FRAMES = ("world", "camera", "image", "auto")


@dataclass
class LocaliserConfig:
    """Cube localiser: a small CNN with a spatial soft-argmax that reads the current frame and gives the cube
    features (`state_targets.state_head_targets`) that join the proprioception on the state anchor a0.

    It is trained before the WAM, on the dataset's frames against the simulator's cube poses, and then frozen,
    like the video tokenizer. The WAM trains on the simulator's features with Gaussian position noise (so it
    tolerates the localiser's error); at deployment it reads the localiser's. Not in the paper: the paper's
    tokens come from a 5B-parameter model at 16x the resolution; the 16 coarse tokens of the ``tiny`` preset
    place a 5-pixel cube only to about a token (24 pixels).

    Attributes:
        enabled: Build the localiser and the object features on a0 (off: a0 is the proprioception alone, as in
            the paper).
        channels: Width of the conv stages.
        keypoints: Soft-argmax keypoint maps.
        train_minutes: Wall-time budget of its training (cosine learning rate over the budget). 30 min on one
            core gave 3.8 mm mean error against 6.3 mm after 15, and the same WAM went from 34 % to 52 % SR from
            pixels (README recipe, p16).
        batch_size: Frames per step.
        lr: Peak AdamW learning rate.
        frame_stride: Train on every `frame_stride`-th step of each episode.
        position_noise_m: Std of the Gaussian noise added to the cube positions the WAM trains on (m).
        train_beside_wam: Train it in a second process while the WAM trains (one core each: the WAM does not
            read it until deployment); False trains it before the WAM.
        frame: Where it regresses the cube positions. ``world``: the arm's base frame, as the WAM reads them.
            ``camera``: the frame of a fixed reference camera pose (its first training frame's extrinsics);
            deployment maps them to the base frame with each frame's camera extrinsics (``obs["camera"]``), so a
            camera that moved (the randomized ids' jitter, a re-mounted real camera) moves only its calibration.
            With a fixed camera both give the same positions. ``image``: each cube's pixel and height, lifted to
            the base frame by meeting the pixel's camera ray with the plane at that height (`image_frame`; each
            frame's intrinsics and extrinsics). ``auto``: training picks ``image`` when the
            camera's recorded pose differs between the dataset's episodes, ``world`` otherwise, and stores the
            choice in the run's config (`TrainConfig`'s default; until commit 5487789 it picked ``camera``).
        augment: Photometric jitter of its training frames (`localiser_training.photometric_jitter`: brightness,
            contrast, channel gains, pixel noise); the targets do not move. Off: on the randomized stack it left
            the held-out error where it was (14.1 mm mean against 14.0 without, README).
        peak_window: Soft-argmax each keypoint map over the (2w + 1) x (2w + 1) cells around its peak instead of
            the whole map, so two bright spots give one of them rather than a point between them; 0 uses the
            whole map. Training uses the whole map for its first `PEAK_WINDOW_WARMUP` of the budget, so a peak
            on the wrong object can still move. Off: on r8's randomized data, 2 gave 15.1 mm held-out against
            11.8 and 34 % SR against 50 (README).
        cube_keypoints: ``image`` frame only: keypoints 0, 1 and 2 are the three cubes' centres. Their
            soft-argmax positions are added to the head's pixel outputs, so the head learns a correction, not the
            position. Alone, on r8's randomized data: 11.4 mm held-out against 11.8, and no gain in closed loop
            (46 and 52 % SR on two 50-layout ranges against 50 and 58, README). With `map_loss` it is the
            randomized ids' default (`configuration_policy.RANDOMIZED_LOCALISER`).
        relit_copies: ``image`` frame only: add this many copies of every training frame, its recorded state
            rendered again under a fresh draw of the randomized scene's colours, textures, light, distractors
            and camera jitter (`meco_envs.relight`), so the localiser sees more looks than the dataset has
            episodes. 0: the recorded frames alone. The held-out error is measured on recorded frames.
        global_context: The mean of the last conv features over the image gives a per-channel scale and shift
            of those features before the keypoint maps (zero-initialised), so a map can read a cube's colour
            against the whole scene's light and table, which its 23-pixel receptive field does not see.
        start_share: Share of each batch drawn from the first `localiser_training.START_STEPS` recorded steps of
            the episodes, where the arm is still at home (2 of a sort episode's 84 frames otherwise). Sort seed 2's
            localiser misread the small cube there by 100 mm on average, on training frames too; at 0.1 (the
            training command's default, `CPU_RECIPE`) it read 7 mm and the same WAMs went from 4 to 78 % SR.
        hard_share: Share of each batch drawn in proportion to each frame's last L1 loss (frames not drawn yet
            first), so rare frames the localiser gets wrong come back more often. At 0.5 on sort seed 2 it left
            the first frame at 42 mm and 16 % SR (README).
        map_loss: ``cube_keypoints`` only: weight of a cross-entropy that pulls keypoint maps 0-2 towards a
            Gaussian of `localiser_training.MAP_SIGMA_CELLS` cells about each cube centre's true pixel
            (`localiser_training.cube_map_loss`), beside the L1 on the positions: dense supervision of where
            each cube is, so those maps peak on their cube instead of spreading over the image. 0: the L1 alone.
            At 0.03, under s50-t5-rand-meco's WAM: 9.6 mm held-out against 10.2, and 61.3 % SR over 150
            layouts against 48.7 % (README, runs s51-loc-maploss and s51-loc-ctl).
        ema_decay: Decay of an exponential moving average of its weights (`torch.optim.swa_utils.AveragedModel`),
            which the held-out error and the saved weights use; 0 keeps the raw weights. Off: at 0.999 under
            s50-t5-rand-meco's WAM, 10.9 mm held-out against 10.2 and 54.0 % SR over 150 layouts against 48.7
            (p 0.33, README, run s51-loc-ema).
    """

    enabled: bool = True
    channels: int = 32
    keypoints: int = 32
    train_minutes: float = 30.0
    batch_size: int = 64
    lr: float = 2e-3
    frame_stride: int = 2
    position_noise_m: float = 0.003
    train_beside_wam: bool = True
    frame: str = "world"
    augment: bool = False
    peak_window: int = 0
    cube_keypoints: bool = False
    relit_copies: int = 0
    global_context: bool = False
    start_share: float = 0.0
    hard_share: float = 0.0
    map_loss: float = 0.0
    ema_decay: float = 0.0

    def __post_init__(self) -> None:
        _check(self.frame in LOCALISER_FRAMES, f"localiser.frame: expected one of {LOCALISER_FRAMES}, got {self.frame!r}")
        for name in ("channels", "keypoints", "batch_size", "frame_stride"):
            _check(getattr(self, name) >= 1, f"localiser.{name}: expected >= 1, got {getattr(self, name)}")
        for name in ("train_minutes", "lr"):
            value = getattr(self, name)
            _check(math.isfinite(value) and value > 0, f"localiser.{name}: expected finite > 0, got {value}")
        _check(math.isfinite(self.position_noise_m) and self.position_noise_m >= 0,
               f"localiser.position_noise_m: expected finite >= 0, got {self.position_noise_m}")
        _check(self.peak_window >= 0, f"localiser.peak_window: expected >= 0, got {self.peak_window}")
        _check(self.relit_copies >= 0, f"localiser.relit_copies: expected >= 0, got {self.relit_copies}")
        _check(not self.relit_copies or self.frame in ("image", "auto"),
               f"localiser.relit_copies: relit frames have their own camera jitter, which only the image frame "
               f"reads from each frame's calibration; got frame {self.frame!r}")
        _check(not self.cube_keypoints or self.keypoints >= 3,
               f"localiser.cube_keypoints: needs keypoints >= 3 (one per cube), got {self.keypoints}")
        for name in ("start_share", "hard_share"):
            value = getattr(self, name)
            _check(math.isfinite(value) and 0 <= value <= 1, f"localiser.{name}: expected in [0, 1], got {value}")
        _check(self.start_share + self.hard_share <= 1,
               f"localiser.start_share + hard_share: expected <= 1, got {self.start_share + self.hard_share}")
        _check(math.isfinite(self.map_loss) and self.map_loss >= 0,
               f"localiser.map_loss: expected finite >= 0, got {self.map_loss}")
        _check(not self.map_loss or self.cube_keypoints,
               "localiser.map_loss: supervises the cube keypoints' maps; needs cube_keypoints (and the image frame)")
        _check(math.isfinite(self.ema_decay) and 0 <= self.ema_decay < 1,
               f"localiser.ema_decay: expected in [0, 1), got {self.ema_decay}")


@dataclass
class MecoConfig:
    """Full model configuration; see the module docstring for the tree."""

    preset: str = "tiny"
    variant: VariantConfig = field(default_factory=VariantConfig)
    tokenizer: TokenizerConfig = field(default_factory=TokenizerConfig)
    slots: SlotConfig = field(default_factory=SlotConfig)
    teacher: TeacherConfig = field(default_factory=TeacherConfig)
    transformer: TransformerConfig = field(default_factory=TransformerConfig)
    language: LanguageConfig = field(default_factory=LanguageConfig)
    flow: FlowMatchingConfig = field(default_factory=FlowMatchingConfig)
    read: ReadScheduleConfig = field(default_factory=ReadScheduleConfig)
    distill: DistillConfig = field(default_factory=DistillConfig)
    state_head: StateHeadConfig = field(default_factory=StateHeadConfig)
    localiser: LocaliserConfig = field(default_factory=LocaliserConfig)
    loss: LossWeights = field(default_factory=LossWeights)

    def __post_init__(self) -> None:
        _check(self.preset in PRESETS, f"preset: expected one of {PRESETS}, got {self.preset!r}")
        lat_h, lat_w = self.tokenizer.latent_hw
        p = self.slots.patch_size
        _check(lat_h % p == 0 and lat_w % p == 0,
               f"slots.patch_size: {p} must divide the latent map {lat_h}x{lat_w}")
        n_future = len(self.slots.keyframes)
        bad = [k for k in self.distill.keyframes if not 1 <= k <= n_future]
        _check(not bad, f"distill.keyframes: indices must lie in 1..{n_future} (future slots), got {bad}")
        if (self.variant.tem_loss and len(self.distill.keyframes) < 2):
            raise ConfigError("distill.keyframes: L_tem needs at least two selected keyframes")

    # ----------------------------------------------------------------------------------------------- derived
    @property
    def patch_grid(self) -> tuple[int, int]:
        """Token grid (rows, cols) of one frame; shared by video and geometry tokens."""
        lat_h, lat_w = self.tokenizer.latent_hw
        return (lat_h // self.slots.patch_size, lat_w // self.slots.patch_size)

    @property
    def tokens_per_frame(self) -> int:
        """N_patch, tokens per frame."""
        rows, cols = self.patch_grid
        return rows * cols

    @property
    def anchor_dim(self) -> int:
        """Input size of the state anchor a0: proprioception, plus the cube features with the localiser."""
        return self.slots.state_dim + (CUBE_FEATURE_DIM if self.localiser.enabled else 0)

    @property
    def latent_token_dim(self) -> int:
        """D_lat, size of one patchified latent token (channels * p * p)."""
        return self.tokenizer.latent_channels * self.slots.patch_size**2

    @property
    def latent_shape(self) -> tuple[int, int, int]:
        """Tokenizer latent shape (C, h, w) of one frame."""
        return (self.tokenizer.latent_channels, *self.tokenizer.latent_hw)

    @property
    def eta_effective(self) -> float:
        """Uniform-prior weight actually used: eta, or 1 when the variant is not action-aware."""
        return self.distill.eta if self.variant.action_aware else 1.0

    # ---------------------------------------------------------------------------------------- construction
    @classmethod
    def create(cls, preset: str = "tiny", variant: str = "meco", /, **overrides: Any) -> "MecoConfig":
        """Build a preset with a variant's flags, then apply overrides.

        Args:
            preset: One of ``PRESETS``.
            variant: One of ``VARIANTS``.
            **overrides: ``section={"field": value}`` dicts merged into a section, ``section=SectionConfig``
                replacing it, or dotted keys ``**{"section.field": value}`` (``preset`` and ``variant`` are
                positional-only, so ``variant={...}`` overrides the variant flags).

        Returns:
            The validated configuration.
        """
        _check(preset in PRESETS, f"preset: expected one of {PRESETS}, got {preset!r}")
        _check(variant in VARIANT_FLAGS, f"variant: expected one of {VARIANTS}, got {variant!r}")
        data = cls(preset=preset).to_dict()
        _deep_merge(data, _PRESET_OVERRIDES[preset], "preset")
        data["variant"].update(name=variant, **VARIANT_FLAGS[variant])
        for key, value in overrides.items():
            if dataclasses.is_dataclass(value):
                value = dataclasses.asdict(value)
            path = key.split(".")
            target = data
            for part in path[:-1]:
                _check(isinstance(target.get(part), dict), f"override {key!r}: unknown section {part!r}")
                target = target[part]
            leaf = path[-1]
            _check(leaf in target, f"override {key!r}: unknown field {leaf!r}")
            if isinstance(target[leaf], dict) and isinstance(value, dict):
                _deep_merge(target[leaf], value, key)
            else:
                target[leaf] = value
        return cls.from_dict(data)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict (tuples become lists)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def to_json(self) -> str:
        """JSON text of :meth:`to_dict`."""
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "MecoConfig":
        """Rebuild (and validate) a config from :meth:`to_dict` output; unknown keys raise ConfigError.

        A config written before the localiser existed (no ``localiser`` section) had none, so it rebuilds with
        ``localiser.enabled`` false whatever the current default.
        """
        if isinstance(data, dict) and "localiser" not in data:
            data = {**data, "localiser": {"enabled": False}}
        return _build_dataclass(cls, data, "config")

    @classmethod
    def from_json(cls, text: str) -> "MecoConfig":
        """Inverse of :meth:`to_json`."""
        return cls.from_dict(json.loads(text))


def _deep_merge(target: dict[str, Any], update: dict[str, Any], where: str) -> None:
    for key, value in update.items():
        _check(key in target, f"{where}: unknown field {key!r}")
        if isinstance(target[key], dict) and isinstance(value, dict):
            _deep_merge(target[key], value, f"{where}.{key}")
        else:
            target[key] = value


def _build_dataclass(cls: type, data: Any, where: str) -> Any:
    _check(isinstance(data, dict), f"{where}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    _check(not unknown, f"{where}: unknown keys {unknown}")
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            kwargs[name] = _build_dataclass(hint, value, f"{where}.{name}")
        elif typing.get_origin(hint) is tuple:
            _check(isinstance(value, (list, tuple)), f"{where}.{name}: expected a list, got {value!r}")
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    return cls(**kwargs)


# Preset deltas from the dataclass defaults (the defaults are the ``tiny`` preset: 2 CPU cores).
_PRESET_OVERRIDES: dict[str, dict[str, Any]] = {
    "tiny": {},
    # One GPU: 128x128 frames, 8x8 tokens per frame, 8 layers of 8 x 64 heads.
    "base": {
        "tokenizer": {"image_hw": [128, 128], "latent_channels": 16, "hidden_channels": [64, 128, 128]},
        "slots": {"patch_size": 2},
        "transformer": {"num_layers": 8, "num_heads": 8, "head_dim": 64, "video_width": 512,
                        "action_width": 512, "geo_width": 256, "cond_dim": 512, "time_freq_dim": 256},
        "language": {"embed_dim": 256},
        "distill": {"align_dim": 256, "relevance_dim": 128},
    },
    # The paper's sizes: 30 layers, 24 heads x 128, action width 1024, 4D width 512, a Wan2.2-5B-wide video
    # expert (3072) on a 48-channel, 16x-downsampled latent, VGGT-1B teacher features. Construct-only here.
    "paper": {
        "tokenizer": {"image_hw": [256, 256], "latent_channels": 48, "hidden_channels": [128, 256, 512, 512]},
        "slots": {"patch_size": 2},
        "teacher": {"kind": "vggt"},
        "transformer": {"num_layers": 30, "num_heads": 24, "head_dim": 128, "video_width": 3072,
                        "action_width": 1024, "geo_width": 512, "ffn_ratio": 4.0, "cond_dim": 1024,
                        "time_freq_dim": 256},
        "language": {"vocab_size": 32768, "max_tokens": 32, "embed_dim": 1024},
        "distill": {"align_dim": 1024, "relevance_dim": 256},
    },
}
