"""The privileged-state baseline: features follow the instruction's roles, and the policy fits and replays."""

import numpy as np
import pytest

from meco_envs.dataset import LowDimEpisode
from meco_envs.tasks import stack_instruction
from meco_policy.pipeline.privileged import PrivilegedConfig, privileged_features, role_order, train_privileged


def _state(xyz: list[list[float]]) -> np.ndarray:
    return np.concatenate([np.r_[p, 1.0, 0.0, 0.0, 0.0, 0.044] for p in xyz]).astype(np.float32)


def test_features_put_cubes_in_the_instructed_role_order() -> None:
    state = _state([[0.2, 0.0, 0.02], [0.3, 0.1, 0.02], [0.25, -0.1, 0.02]])
    pos = np.zeros(7, dtype=np.float32)
    order = role_order("stack", stack_instruction((2, 0, 1)))
    assert order == (2, 0, 1)
    feats = privileged_features(pos, state, order)
    assert feats.shape == (22,)
    np.testing.assert_allclose(feats[7:10], [0.25, -0.1, 0.02], atol=1e-6)  # the bottom cube first
    np.testing.assert_allclose(feats[12:15], [0.2, 0.0, 0.02], atol=1e-6)
    assert role_order("sort", "Sort the three cubes into a line by size.") == (0, 1, 2)


@pytest.mark.parametrize("relative", [True, False])
def test_policy_fits_a_state_dependent_chunk_and_replays_it(relative: bool) -> None:
    rng = np.random.default_rng(0)
    episodes = []
    for _ in range(8):
        cube = rng.uniform([0.2, -0.1, 0.02], [0.35, 0.1, 0.02])
        state = np.tile(_state([cube, cube + 0.05, cube - 0.05]), (20, 1))
        joints = np.linspace(0.0, 1.0, 20)[:, None] * np.r_[cube[:2], 0, 0, 0, 0, 0.04][None]
        action = np.roll(joints, -1, axis=0)  # the target is the next state
        episodes.append(LowDimEpisode(joints.astype(np.float32), state, action.astype(np.float32),
                                      stack_instruction((1, 0, 2)), 0))
    cfg = PrivilegedConfig(horizon=4, n_action_steps=2, hidden=64, layers=2, steps=600, batch_size=64,
                           relative_actions=relative, ensemble_decay=None)
    policy, log = train_privileged(episodes, "stack", cfg, quiet=True)
    assert log["steps"] == 600 and np.isfinite(log["loss"])
    ep = episodes[0]
    obs = {"agent_pos": ep.agent_pos[5], "environment_state": ep.environment_state[5], "task": ep.task}
    chunk = policy.predict_action_chunk(obs)
    assert chunk.shape == (1, 4, 7)
    assert np.abs(chunk[0, 0] - ep.action[5]).max() < 0.05
    policy.reset()
    first, second = policy.select_action(obs), policy.select_action(obs)  # one chunk serves two steps
    np.testing.assert_allclose(first[0], chunk[0, 0], atol=1e-5)
    np.testing.assert_allclose(second[0], chunk[0, 1], atol=1e-5)


def test_bad_config_is_rejected() -> None:
    with pytest.raises(ValueError, match="n_action_steps"):
        PrivilegedConfig(horizon=4, n_action_steps=8)
    with pytest.raises(ValueError, match="lr"):
        PrivilegedConfig(lr=float("nan"))


def test_temporal_ensemble_averages_the_chunks_predicted_for_this_step() -> None:
    class Fixed:
        """A stand-in model whose chunk k-th action is the call count times 10 plus k."""
        horizon = 3

        def __init__(self) -> None:
            self.calls = 0

        def __call__(self, feats):
            import torch

            self.calls += 1
            steps = torch.arange(3, dtype=torch.float32)[None, :, None]  # (1, 3, 1)
            return (10.0 * self.calls + steps).expand(feats.shape[0], 3, 7)

    from meco_policy.pipeline.privileged import PrivilegedPolicy

    obs = {"agent_pos": np.zeros(7, np.float32), "environment_state": _state([[0.3, 0, 0.02]] * 3),
           "task": stack_instruction((1, 0, 2))}
    policy = PrivilegedPolicy(Fixed(), "stack", 1, ensemble_decay=0.0)
    assert policy.select_action(obs)[0, 0] == 10.0  # only chunk 1, its step 0
    assert policy.select_action(obs)[0, 0] == np.mean([11.0, 20.0])  # chunk 1 step 1, chunk 2 step 0
    assert policy.select_action(obs)[0, 0] == np.mean([12.0, 21.0, 30.0])
    assert policy.select_action(obs)[0, 0] == np.mean([22.0, 31.0, 40.0])  # chunk 1 has run out
    policy.ensemble_decay = 1.0
    policy.reset()
    policy.select_action(obs)
    w = np.exp(-np.arange(2.0))
    np.testing.assert_allclose(policy.select_action(obs)[0, 0], (w * [51.0, 60.0]).sum() / w.sum())
