"""The deployable policy: load_policy, chunk prediction, the action queue, a gymnasium rollout."""
import gymnasium as gym
import numpy as np
import pytest
import torch

import meco_envs  # noqa: F401  (registers the env ids)
from _policy_fixtures import small_train_config, write_synthetic_dataset
from meco_policy import load_policy
from meco_policy.errors import ShapeError
from meco_policy.pipeline.checkpoint import CheckpointCorrupt, CheckpointNotFound, resolve_checkpoint
from meco_policy.pipeline.training import train


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("policy")
    dataset = write_synthetic_dataset(tmp / "ds", episodes=3, length=40)
    return train(small_train_config(dataset, tmp / "run", steps=6), quiet=True).run_dir


def _obs(seed=0, batch=None):
    rng = np.random.default_rng(seed)
    shape = () if batch is None else (batch,)
    return {"agent_pos": rng.uniform(-0.3, 0.3, size=shape + (7,)).astype(np.float32),
            "pixels": {"front": rng.integers(0, 255, size=shape + (96, 96, 3), dtype=np.uint8)}}


def test_chunk_is_unnormalised_model_output(run_dir):
    policy = load_policy(run_dir)
    obs = _obs()
    torch.manual_seed(3)
    chunk = policy.predict_action_chunk(obs)
    assert chunk.shape == (32, 7) and chunk.dtype == np.float32 and np.all(np.isfinite(chunk))
    torch.manual_seed(3)
    inputs = policy.prepare_inputs(obs)
    raw = policy.deployed.predict_actions(inputs.frame_tokens, inputs.state, inputs.instruction_ids, num_steps=10)
    expected = raw[0].numpy() * policy.normalizer.action.std + policy.normalizer.action.mean
    assert np.allclose(chunk, expected, atol=1e-5)


def test_temporal_ensemble_averages_live_chunks_for_this_step(run_dir):
    policy = load_policy(run_dir, ensemble_decay=0.0)
    calls = []

    def fake(obs):  # chunk c (1-based call count): step k holds 100 c + k
        calls.append(1)
        batch = np.shape(obs["agent_pos"])[:-1]
        return np.broadcast_to((100.0 * len(calls) + np.arange(32.0))[:, None], batch + (32, 7)).astype(np.float32)

    policy.predict_action_chunk = fake
    assert policy.select_action(_obs())[0] == 100.0
    assert policy.select_action(_obs())[0] == np.mean([101.0, 200.0])
    assert policy.select_action(_obs())[0] == np.mean([102.0, 201.0, 300.0])
    assert len(calls) == 3  # a chunk at every step
    with pytest.raises(ShapeError, match="reset"):
        policy.select_action(_obs(batch=2))
    policy.reset()
    calls.clear()
    assert policy.select_action(_obs(batch=2)).shape == (2, 7)


def test_select_action_replans_every_n_action_steps(run_dir):
    assert load_policy(run_dir).config.ensemble_decay == 0.02  # the default ensembles
    policy = load_policy(run_dir, n_action_steps=4, chunked=True)
    calls = []
    original = policy.predict_action_chunk
    policy.predict_action_chunk = lambda obs: calls.append(1) or original(obs)
    torch.manual_seed(0)
    first = [policy.select_action(_obs()) for _ in range(4)]
    assert len(calls) == 1
    policy.select_action(_obs())
    assert len(calls) == 2
    policy.reset()
    torch.manual_seed(0)
    again = [policy.select_action(_obs()) for _ in range(4)]
    assert all(np.array_equal(a, b) for a, b in zip(first, again))  # reset empties the queue
    policy.select_action(_obs())
    with pytest.raises(ShapeError, match="reset"):
        policy.select_action(_obs(batch=3))  # queued single-env actions must not leak into a vector env
    policy.reset()
    assert policy.select_action(_obs(batch=3)).shape == (3, 7)


def test_bad_observations_and_paths_raise_typed_errors(run_dir, tmp_path):
    policy = load_policy(run_dir)
    with pytest.raises(ShapeError, match="agent_pos"):
        policy.predict_action_chunk({"agent_pos": np.zeros(6, np.float32), "pixels": _obs()["pixels"]})
    with pytest.raises(ShapeError, match="camera 'front'"):
        policy.predict_action_chunk({"agent_pos": np.zeros(7, np.float32), "pixels": {}})
    with pytest.raises(ShapeError, match="uint8"):
        policy.predict_action_chunk({"agent_pos": np.zeros(7, np.float32),
                                     "pixels": {"front": np.zeros((96, 96, 3), np.float32)}})
    with pytest.raises(CheckpointNotFound):
        load_policy(tmp_path / "missing")
    broken = tmp_path / "broken"
    import shutil

    shutil.copytree(run_dir / "checkpoints", broken / "checkpoints")
    ck = resolve_checkpoint(broken)
    (ck / "tokenizer.safetensors").write_bytes(b"garbage")
    with pytest.raises(CheckpointCorrupt):
        load_policy(broken)


def test_policy_drives_a_gymnasium_rollout(run_dir):
    policy = load_policy(run_dir)
    env = gym.make("MecoStackCubes-v0")
    obs, info = env.reset(seed=0)
    policy.reset()
    low, high = env.action_space.low, env.action_space.high
    for _ in range(12):
        action = policy.select_action(obs)
        assert action.shape == (7,) and action.dtype == np.float32 and np.all(np.isfinite(action))
        obs, reward, terminated, truncated, info = env.step(np.clip(action, low, high))
        assert {"is_success", "progress", "corrections"} <= set(info)
        if terminated or truncated:
            break
    env.close()


def test_every_select_action_call_validates_the_observation(run_dir):
    policy = load_policy(run_dir, n_action_steps=8, chunked=True)
    policy.select_action(_obs())  # plans: 7 actions stay queued
    nan_pos = {**_obs(), "agent_pos": np.full(7, np.nan, np.float32)}
    with pytest.raises(ShapeError, match="agent_pos.*non-finite"):
        policy.select_action(nan_pos)
    with pytest.raises(ShapeError, match=r"pixels'\]\['front'\]: expected uint8 \(96, 96, 3\).*\(5, 5, 3\)"):
        policy.select_action({**_obs(), "pixels": {"front": np.zeros((5, 5, 3), np.uint8)}})
    with pytest.raises(ShapeError, match=r"obs\['pixels'\]: expected a dict camera name -> image.*ndarray"):
        policy.select_action({**_obs(), "pixels": np.zeros((96, 96, 3), np.uint8)})
    with pytest.raises(ShapeError, match="obs: expected a dict with keys 'agent_pos' and 'pixels', got NoneType"):
        policy.select_action(None)
    assert len(policy._queue) == 7  # the refused calls consumed nothing
    policy.reset()
    with pytest.raises(ShapeError, match=r"expected uint8 \(96, 96, 3\)"):  # the planning call, too
        policy.select_action({**_obs(), "pixels": {"front": np.zeros((5, 5, 3), np.uint8)}})
    with pytest.raises(ShapeError, match="got NoneType"):
        policy.predict_action_chunk(None)


@pytest.mark.parametrize("field, value", [("noise_scale", -0.5), ("noise_scale", float("nan")),
                                          ("ensemble_decay", float("inf")), ("object_source", "camera")])
def test_policy_config_rejects_bad_values(field, value):
    from meco_policy.errors import ConfigError
    from meco_policy.pipeline.configuration_policy import PolicyConfig

    with pytest.raises(ConfigError, match=field):
        PolicyConfig(**{field: value})
