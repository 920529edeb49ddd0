"""A trained run back from its checkpoint: the training model with its weights, and the frozen encoders it carries."""
from __future__ import annotations

from meco_policy.errors import ConfigError
from meco_policy.model.configuration_meco import MecoConfig
from meco_policy.model.localiser import WEIGHTS_FILE as LOCALISER_FILE
from meco_policy.model.localiser import CubeLocaliser, load_localiser
from meco_policy.model.modeling_meco import MecoWAM
from meco_policy.pipeline.checkpoint import Checkpoint, CheckpointCorrupt, CheckpointMismatch, load_weights_strict
from meco_policy.pipeline.encoders import RunEncoders, make_encoders


def rebuild_model(ckpt: Checkpoint) -> tuple[MecoWAM, MecoConfig]:
    """The training model of a loaded checkpoint, with its weights (strictly checked)."""
    try:
        model_cfg = MecoConfig.from_dict(ckpt.config["model"])
    except (ConfigError, KeyError, TypeError) as exc:
        raise CheckpointMismatch(f"{ckpt.path}: config.json does not describe a model this code builds: {exc}") from exc
    model = MecoWAM(model_cfg)
    load_weights_strict(model, ckpt.state_dict, str(ckpt.path))
    return model.eval(), model_cfg


def load_run_encoders(ckpt: Checkpoint, model_cfg: MecoConfig, with_teacher: bool = False) -> RunEncoders:
    """The encoders stored inside a checkpoint folder (the tokenizer travels with the weights)."""
    return make_encoders(model_cfg, ckpt.path, with_teacher=with_teacher)


def load_run_localiser(ckpt: Checkpoint, model_cfg: MecoConfig) -> CubeLocaliser:
    """The frozen cube localiser stored inside a checkpoint folder.

    Raises:
        CheckpointCorrupt: the model has the localiser and the folder lacks its weights, or they do not load.
    """
    path = ckpt.path / LOCALISER_FILE
    if not path.is_file():
        raise CheckpointCorrupt(f"{ckpt.path}: the model reads a localiser and {LOCALISER_FILE} is missing")
    try:
        return load_localiser(path, model_cfg.localiser)
    except Exception as exc:  # safetensors header errors and state-dict mismatches alike
        raise CheckpointCorrupt(f"{path}: not a localiser of this config: {exc}") from exc
