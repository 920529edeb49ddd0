"""The deployable policy: a thin LeRobot-style wrapper around the deployed MECo-WAM graph.

    policy = meco_policy.load_policy("runs/MecoStackCubes-v0-meco-tiny-s0")
    policy.reset()
    action = policy.select_action(obs)        # obs: the env observation dict, action: float32[7]

`select_action` keeps a bounded queue of actions. When it is empty the policy predicts one chunk of
H = 32 actions from the current observation and queues the first `n_action_steps` of them (8 by
default: re-plan every 0.8 s at 10 Hz). Actions come out in raw units (rad, m), un-normalised with
the stats stored in the checkpoint.

Chunks come from `TracedActionSampler`, the deployed graph traced into one TorchScript graph (the same
numbers as the eager graph, without Python between the ops); `PolicyConfig(traced=False)` runs it eagerly.

Observations may be a single env's dict (`agent_pos` (7,), `pixels[cam]` (H, W, 3)) or a vector
env's batched dict (`agent_pos` (B, 7), `pixels[cam]` (B, H, W, 3)); outputs follow the same
batching. An optional `obs["task"]` (str or list of str) overrides the instruction stored with the
checkpoint.
"""
from __future__ import annotations

import dataclasses
from collections import deque
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch

from meco_policy.errors import ConfigError, ShapeError
from meco_policy.model.deployed import DeployedMecoWAM
from meco_policy.model.state_targets import CUBE_FIELDS, state_head_targets
from meco_policy.model.traced_sampler import TracedActionSampler
from meco_policy.pipeline.checkpoint import load_checkpoint
from meco_policy.pipeline.configuration_policy import PolicyConfig
from meco_policy.pipeline.normalization import Normalizer
from meco_policy.pipeline.object_inputs import role_ordered
from meco_policy.pipeline.object_memory import CubeMemory
from meco_policy.pipeline.restore import load_run_encoders, load_run_localiser, rebuild_model
from meco_policy.pipeline.temporal_ensemble import ensembled_action


@dataclasses.dataclass(frozen=True)
class PolicyInputs:
    """One observation converted to model inputs.

    Attributes:
        frame_tokens: (B, N_patch, D_lat) tokenizer latents of the current frame f0.
        state: (B, 7) normalised agent_pos.
        instruction_ids: (B, L) token ids.
        batched: whether the observation carried a batch axis.
    """

    frame_tokens: torch.Tensor
    state: torch.Tensor
    instruction_ids: torch.Tensor
    batched: bool


class MecoPolicy:
    """Closed-loop policy over a deployed MECo-WAM (video + action experts only).

    Args:
        deployed: the inference graph from `MecoWAM.deploy()`.
        encode_frames: uint8 (B, H, W, 3) frames -> (B, N_patch, D_lat) latent tokens (the frozen
            tokenizer, same function as the training cache uses).
        tokenize: instruction -> (L,) int64 ids.
        normalizer: the checkpoint's state/action statistics.
        config: re-planning and inference settings.
        default_task: instruction used when the observation does not carry one.
        image_hw: (H, W) the tokenizer expects; every observation's image is checked against it
            (None: only the planning calls check it, through `encode_frames`).
        locate: uint8 (B, H, W, 3) frames -> (B, 15) cube features in environment order (the frozen
            localiser); needed when the model has the localiser and `config.object_source` is ``pixels``.
        tcp_pose: (7,) agent_pos -> (4, 4) tcp pose in the base frame (m); needed with `config.cube_memory`.
    """

    def __init__(
        self,
        deployed: DeployedMecoWAM,
        encode_frames: Callable[[np.ndarray], torch.Tensor],
        tokenize: Callable[[str], torch.Tensor],
        normalizer: Normalizer,
        config: PolicyConfig,
        default_task: str | None,
        image_hw: tuple[int, int] | None = None,
        locate: Callable[[np.ndarray], torch.Tensor] | None = None,
        tcp_pose: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> None:
        self.deployed = deployed.eval()
        self.locate = locate
        self.uses_objects = deployed.config.localiser.enabled
        if self.uses_objects and config.object_source == "pixels" and locate is None:
            raise ConfigError("locate: the model reads cube features from its localiser; pass one "
                              "(or object_source='privileged')")
        self.reads_camera_pose = (self.uses_objects and config.object_source == "pixels"
                                  and deployed.config.localiser.frame in ("camera", "image"))
        self._memory = None
        if config.cube_memory and config.object_source == "pixels" and self.uses_objects:
            if tcp_pose is None:
                raise ConfigError("tcp_pose: cube_memory needs the arm's forward kinematics")
            self._memory = CubeMemory(tcp_pose, follow_grasp=config.follow_grasp, anchor_grasp=config.anchor_grasp)
        self.encode_frames = encode_frames
        self.tokenize = tokenize
        self.normalizer = normalizer
        self.config = config
        self.default_task = default_task
        self.image_hw = None if image_hw is None else (int(image_hw[0]), int(image_hw[1]))
        self.device = torch.device(config.device)
        self._queue: deque[np.ndarray] = deque(maxlen=config.n_action_steps)
        self._last_action: np.ndarray | None = None
        self._chunks: deque[np.ndarray] = deque(maxlen=deployed.config.slots.horizon)  # temporal ensemble
        self._sample = TracedActionSampler(self.deployed) if config.traced else self.deployed.predict_actions

    # ------------------------------------------------------------------ LeRobot-style API
    def reset(self) -> None:
        """Forget queued actions and past chunks; call at every episode start."""
        self._queue.clear()
        self._chunks.clear()
        self._last_action: np.ndarray | None = None
        if self._memory is not None:
            self._memory.reset()

    @torch.no_grad()
    def predict_action_chunk(self, obs: Mapping[str, Any]) -> np.ndarray:
        """Predict a full chunk from one observation.

        Returns:
            float32 (H, 7) for a single observation, (B, H, 7) for a batched one; raw units.
        """
        inputs = self.prepare_inputs(obs)
        actions = self._sample(inputs.frame_tokens, inputs.state, inputs.instruction_ids,
                               num_steps=self.config.num_inference_steps,
                               noise_scale=self.config.noise_scale)  # (B, H, 7) normalised
        raw = self.normalizer.unnormalize_action(actions.float()).cpu().numpy().astype(np.float32)
        return raw if inputs.batched else raw[0]

    def select_action(self, obs: Mapping[str, Any]) -> np.ndarray:
        """Next action to execute: float32 (7,), or (B, 7) for batched observations.

        Every call validates `obs`, also those served from the queue (a NaN joint or a wrong image
        mid-chunk is an error, not an action computed from an earlier observation).

        Raises:
            ShapeError: a malformed observation (see `check_observation`), or its batching differs from
                the queued chunk's (call `reset()` when switching between single and vector envs).
        """
        action = self._next_action(obs)
        self._last_action = np.array(action, dtype=np.float32)  # the cube memory reads the gripper command
        return action

    def _next_action(self, obs: Mapping[str, Any]) -> np.ndarray:
        """`select_action` without the bookkeeping."""
        if self.config.ensemble_decay is not None:
            return self._ensembled_action(obs)
        if self._queue:
            self.check_observation(obs)
            batch = np.shape(obs["agent_pos"])[:-1]
            if batch != self._queue[0].shape[:-1]:
                raise ShapeError(f"obs: batch shape {batch} differs from the queued actions' "
                                 f"{self._queue[0].shape[:-1]}; call reset() first")
        else:
            chunk = self.predict_action_chunk(obs)  # (H, 7) or (B, H, 7)
            steps = chunk if chunk.ndim == 2 else np.swapaxes(chunk, 0, 1)  # (H, ...) time first
            for action in steps[: self.config.n_action_steps]:
                self._queue.append(action)
        return self._queue.popleft()

    def _ensembled_action(self, obs: Mapping[str, Any]) -> np.ndarray:
        """A new chunk every call; the weighted mean of every live chunk's action for this step."""
        chunk = self.predict_action_chunk(obs)  # (H, 7) or (B, H, 7)
        if self._chunks and self._chunks[-1].shape[:-2] != chunk.shape[:-2]:
            raise ShapeError(f"obs: batch shape {chunk.shape[:-2]} differs from the previous chunks' "
                             f"{self._chunks[-1].shape[:-2]}; call reset() first")
        self._chunks.append(chunk)
        return ensembled_action(self._chunks, self.config.ensemble_decay)

    # ------------------------------------------------------------------ observation handling
    def check_observation(self, obs: Any) -> tuple[np.ndarray, np.ndarray, bool]:
        """Validate an env observation dict.

        Returns:
            state float32 (B, 7), frames uint8 (B, H, W, 3) of the policy's camera, and whether `obs`
            was batched (B = 1 otherwise).

        Raises:
            ShapeError: `obs` is not a dict with ``agent_pos`` and a ``pixels`` dict holding the camera;
                agent_pos is not (7,) / (B, 7) or holds NaN/inf; the image is not uint8 (H, W, 3) /
                (B, H, W, 3) at the tokenizer's size.
        """
        if not isinstance(obs, Mapping) or "agent_pos" not in obs or "pixels" not in obs:
            got = sorted(obs) if isinstance(obs, Mapping) else type(obs).__name__
            raise ShapeError(f"obs: expected a dict with keys 'agent_pos' and 'pixels', got {got}")
        cam, pixels = self.config.camera, obs["pixels"]
        if not isinstance(pixels, Mapping):
            raise ShapeError(f"obs['pixels']: expected a dict camera name -> image (e.g. {{{cam!r}: (H, W, 3) uint8}}), "
                             f"got {type(pixels).__name__} {np.shape(pixels)}")
        if cam not in pixels:
            raise ShapeError(f"obs['pixels']: expected camera {cam!r}, got {sorted(pixels)}")
        state = np.asarray(obs["agent_pos"], dtype=np.float32)
        frames = np.asarray(pixels[cam])
        batched = state.ndim == 2
        if state.ndim == 1:
            state, frames = state[None], frames[None]
        if state.ndim != 2 or state.shape[1] != self.normalizer.state.mean.shape[0]:
            raise ShapeError(f"obs['agent_pos']: expected (7,) or (B, 7), got {np.shape(obs['agent_pos'])}")
        hw = self.image_hw or (None, None)
        if frames.ndim != 4 or frames.shape[0] != state.shape[0] or frames.shape[-1] != 3 or frames.dtype != np.uint8 \
                or any(want is not None and want != got for want, got in zip(hw, frames.shape[1:3])):
            size = "H, W" if self.image_hw is None else f"{hw[0]}, {hw[1]}"
            raise ShapeError(f"obs['pixels'][{cam!r}]: expected uint8 ({size}, 3) or (B, {size}, 3) matching "
                             f"agent_pos, got {frames.dtype} {np.shape(pixels[cam])}")
        if not np.all(np.isfinite(state)):
            raise ShapeError(f"obs['agent_pos']: contains non-finite values, got {np.asarray(obs['agent_pos']).tolist()}")
        return state, frames, batched

    def prepare_inputs(self, obs: Mapping[str, Any]) -> PolicyInputs:
        """Validate an env observation dict (`check_observation`) and convert it to model inputs."""
        state, frames, batched = self.check_observation(obs)
        tasks = self._tasks(obs.get("task"), state.shape[0])
        ids = torch.stack([torch.as_tensor(self.tokenize(t), dtype=torch.long).reshape(-1) for t in tasks])
        anchor = self.normalizer.normalize_state(torch.from_numpy(state))
        if self.uses_objects:
            anchor = torch.cat([anchor, role_ordered(self._cube_features(obs, frames, state), tasks)], dim=1)
        return PolicyInputs(
            frame_tokens=self.encode_frames(frames).to(self.device),
            state=anchor.to(self.device),
            instruction_ids=ids.to(self.device),
            batched=batched,
        )

    def _cube_features(self, obs: Mapping[str, Any], frames: np.ndarray, state: np.ndarray) -> torch.Tensor:
        """(B, 15) cube features in environment order, from the localiser or the simulator's state."""
        if self.config.object_source == "pixels":
            located = (self.locate(frames, *self._calibration(obs, len(frames))) if self.reads_camera_pose
                       else self.locate(frames)).float().cpu()
            if self._memory is None:
                return located
            last = self._last_action
            commanded = None if last is None or last.size != len(state) * 7 else last.reshape(len(state), 7)[:, 6]
            return self._memory(located, state, commanded)
        if "environment_state" not in obs:
            raise ShapeError("obs: object_source 'privileged' reads obs['environment_state'], which is missing")
        env_state = np.asarray(obs["environment_state"], dtype=np.float32)
        if env_state.size != frames.shape[0] * 3 * CUBE_FIELDS or not np.all(np.isfinite(env_state)):
            raise ShapeError(f"obs['environment_state']: expected finite (24,) or (B, 24), got "
                             f"{np.shape(obs['environment_state'])}")
        return state_head_targets(env_state.reshape(frames.shape[0], 3 * CUBE_FIELDS))

    def _calibration(self, obs: Mapping[str, Any], batch: int) -> tuple[np.ndarray, np.ndarray | None]:
        """The policy camera's camera-to-base pose, (4, 4) or (B, 4, 4), and for an ``image``-frame localiser its
        intrinsics, (3, 3) or (B, 3, 3), from ``obs["camera"]``."""
        cam = self.config.camera
        shapes = {"extrinsics": (4, 4)}
        if self.deployed.config.localiser.frame == "image":
            shapes["intrinsics"] = (3, 3)
        out = []
        for key, shape in shapes.items():
            try:
                value = np.asarray(obs["camera"][cam][key], dtype=np.float64)
            except (KeyError, TypeError) as exc:
                raise ShapeError(f"obs['camera'][{cam!r}][{key!r}]: missing; this policy's localiser reads cube "
                                 "positions through the camera calibration of each frame (envs: "
                                 "obs_type='pixels_camera_agent_pos')") from exc
            if value.shape not in (shape, (batch, *shape)) or not np.all(np.isfinite(value)):
                raise ShapeError(f"obs['camera'][{cam!r}][{key!r}]: expected finite {shape} or ({batch}, "
                                 f"{', '.join(map(str, shape))}), got {np.shape(obs['camera'][cam][key])}")
            out.append(value)
        return out[0], (out[1] if len(out) > 1 else None)

    def _tasks(self, task: Any, batch: int) -> list[str]:
        if task is None:
            if self.default_task is None:
                raise ShapeError("obs: no 'task' given and the checkpoint was trained on several instructions")
            return [self.default_task] * batch
        if isinstance(task, str):
            return [task] * batch
        tasks = [str(t) for t in task]
        if len(tasks) != batch:
            raise ShapeError(f"obs['task']: expected {batch} instructions, got {len(tasks)}")
        return tasks


def load_policy(path: str | Path, device: str = "cpu", chunked: bool = False, **overrides: Any) -> MecoPolicy:
    """Load a policy from a run folder (its latest checkpoint) or a checkpoint folder.

    Args:
        path: run folder or checkpoint folder.
        device: torch device for inference.
        chunked: execute `n_action_steps` of each chunk, without temporal ensembling, whatever the
            checkpoint's `ensemble_decay`.
        **overrides: `PolicyConfig` fields to override (e.g. n_action_steps=4); None values are ignored.

    Raises:
        CheckpointNotFound, CheckpointCorrupt, CheckpointMismatch: see `checkpoint` (NaN/inf weights are
            `NonFiniteWeights`, a `CheckpointCorrupt`).
    """
    ckpt = load_checkpoint(path)
    model, model_cfg = rebuild_model(ckpt)
    policy_fields = dict(ckpt.config.get("policy", {}))
    policy_fields.update({k: v for k, v in overrides.items() if v is not None}, device=device)
    if chunked:
        policy_fields["ensemble_decay"] = None
    config = PolicyConfig(**policy_fields)
    encoders = load_run_encoders(ckpt, model_cfg, with_teacher=False)
    tasks = sorted(set(ckpt.config.get("tasks", [])))
    deployed = model.deploy().to(config.device)
    locate = tcp_pose = None
    if model_cfg.localiser.enabled and config.object_source == "pixels":
        locate = load_run_localiser(ckpt, model_cfg).locate
        if config.cube_memory:
            from robots.arx_r5.kinematics import ArmKinematics  # here: Pinocchio loads only when the memory is on

            fk = ArmKinematics().fk_tcp
            tcp_pose = lambda q: fk(q[:6])  # noqa: E731
    return MecoPolicy(deployed, encoders.encode, encoders.tokenize, Normalizer.from_dict(ckpt.normalization),
                      config, default_task=tasks[0] if len(tasks) == 1 else None,
                      image_hw=tuple(encoders.tokenizer.config.image_hw), locate=locate,
                      tcp_pose=tcp_pose)
