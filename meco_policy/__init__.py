"""meco_policy package."""


def load_policy(path, device: str = "cpu", **overrides):
    """Load the deployable policy of a run folder or checkpoint folder (see `modeling_policy.load_policy`).

    Imported lazily so `import meco_policy` stays light for the drivers.
    """
    from meco_policy.modeling_policy import load_policy as _load_policy

    return _load_policy(path, device=device, **overrides)
