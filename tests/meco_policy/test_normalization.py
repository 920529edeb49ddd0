"""Mean/std normaliser: fit, inverse, floors, serialisation."""
import numpy as np
import pytest
import torch

from meco_policy.pipeline.checkpoint import CheckpointError
from meco_policy.pipeline.normalization import STD_FLOOR, Normalizer


def _fit(seed=0):
    rng = np.random.default_rng(seed)
    states = rng.normal([0.1, -0.5, 1.0, 0, 0, 0, 0.02], [0.2, 0.3, 0.1, 0.5, 0.5, 0.5, 0.0], size=(500, 7))
    actions = states + rng.normal(0, 0.05, size=states.shape)
    return Normalizer.fit(states, actions), states, actions


def test_normalised_data_is_standard_and_inverse_is_exact():
    norm, states, actions = _fit()
    z = norm.normalize_action(actions.astype(np.float32))
    assert np.allclose(z.mean(0), 0, atol=1e-4) and np.allclose(z.std(0), 1, atol=1e-3)
    back = norm.unnormalize_action(torch.from_numpy(z))
    assert torch.allclose(back, torch.from_numpy(actions.astype(np.float32)), atol=1e-5)


def test_constant_dimension_uses_the_floor():
    norm, states, _ = _fit()
    assert norm.state.std[6] == pytest.approx(STD_FLOOR)
    assert np.all(np.isfinite(norm.normalize_state(states.astype(np.float32))))


def test_round_trip_dict_and_bad_inputs():
    norm, states, _ = _fit()
    again = Normalizer.from_dict(norm.to_dict())
    x = torch.randn(4, 32, 7)
    assert torch.equal(again.unnormalize_action(x), norm.unnormalize_action(x))
    with pytest.raises(ValueError, match="last dim 7"):
        norm.normalize_state(np.zeros((3, 6), np.float32))
    bad = norm.to_dict()
    bad["action"]["std"][0] = 0.0
    with pytest.raises(CheckpointError, match="non-positive std"):
        Normalizer.from_dict(bad)
    with pytest.raises(ValueError, match="non-finite"):
        Normalizer.fit(np.full((2, 7), np.nan), np.zeros((2, 7)))
