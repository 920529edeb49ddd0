"""A trained run back from its checkpoint: the training model with its weights, and the frozen encoders it carries."""
from __future__ import annotations

from meco_policy.errors import ConfigError
from meco_policy.model.configuration_meco import MecoConfig
from meco_policy.model.modeling_meco import MecoWAM
from meco_policy.pipeline.checkpoint import Checkpoint, CheckpointMismatch, load_weights_strict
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
