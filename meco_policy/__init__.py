"""meco_policy: the MECo-WAM policy, in three layers that each import only from below.

    model/      the network: config, slots, mask, mixture of transformers, flow matching, losses, tokenizer,
                teachers, the training graph and the deployed graph with its traced sampler
    pipeline/   data and runs: frame cache, run encoders, checkpoints, normalisation, the training loop, the
                deployable policy, evaluation, ablation, depth probe and results tables
    train.py, evaluate.py, ablate.py, report.py, depth_probe.py, demo.py, mask.py
                the commands (`python -m meco_policy.<name>`), each a thin `main` (plumbing in cli.py)

`errors.py` (the exception hierarchy) sits below all three. The public API below is imported lazily so
`import meco_policy` stays light for the drivers.
"""

import importlib


def load_policy(path, device: str = "cpu", **overrides):
    """Load the deployable policy of a run folder or checkpoint folder (see `pipeline.modeling_policy.load_policy`)."""
    from meco_policy.pipeline.modeling_policy import load_policy as _load_policy  # here: torch is heavy to import

    return _load_policy(path, device=device, **overrides)


_MODEL_EXPORTS = {
    "build_model": "meco_policy.model.modeling_meco",
    "MecoWAM": "meco_policy.model.modeling_meco",
    "TrainBatch": "meco_policy.model.modeling_meco",
    "MecoConfig": "meco_policy.model.configuration_meco",
}


def __getattr__(name: str):
    """Lazy exports of the model API (``build_model``, ``MecoWAM``, ``TrainBatch``, ``MecoConfig``): torch is heavy."""
    if name in _MODEL_EXPORTS:
        return getattr(importlib.import_module(_MODEL_EXPORTS[name]), name)
    raise AttributeError(f"module 'meco_policy' has no attribute {name!r}")
