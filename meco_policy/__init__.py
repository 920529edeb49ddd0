"""meco_policy package."""


def load_policy(path, device: str = "cpu", **overrides):
    """Load the deployable policy of a run folder or checkpoint folder (see `modeling_policy.load_policy`).

    Imported lazily so `import meco_policy` stays light for the drivers.
    """
    from meco_policy.modeling_policy import load_policy as _load_policy

    return _load_policy(path, device=device, **overrides)


_MODEL_EXPORTS = {
    "build_model": "meco_policy.modeling_meco",
    "MecoWAM": "meco_policy.modeling_meco",
    "TrainBatch": "meco_policy.modeling_meco",
    "MecoConfig": "meco_policy.configuration_meco",
}


def __getattr__(name: str):
    """Lazy exports of the model API (``build_model``, ``MecoWAM``, ``TrainBatch``, ``MecoConfig``)."""
    if name in _MODEL_EXPORTS:
        import importlib

        return getattr(importlib.import_module(_MODEL_EXPORTS[name]), name)
    raise AttributeError(f"module 'meco_policy' has no attribute {name!r}")
