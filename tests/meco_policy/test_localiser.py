"""The cube localiser and the cube features on a0: role order, training noise, the policy's object sources."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from _policy_fixtures import SMALL_MODEL, small_train_config, write_synthetic_dataset
from meco_envs.tasks import stack_instruction
from meco_policy import load_policy
from meco_policy.errors import ConfigError, ShapeError
from meco_policy.model.configuration_meco import LocaliserConfig, MecoConfig
from meco_policy.model.localiser import WEIGHTS_FILE, CubeLocaliser, load_localiser, save_localiser
from meco_policy.model.state_targets import state_head_targets
from meco_policy.pipeline.checkpoint import CheckpointCorrupt, resolve_checkpoint
from meco_policy.pipeline.configuration_policy import EvalConfig
from meco_policy.pipeline.evaluation import evaluate
from meco_policy.pipeline.object_inputs import (
    TrainingObjects, instruction_role_order, position_noise_std, role_ordered, training_features,
)
from meco_policy.pipeline.training import train

LOCALISER_ON = {**SMALL_MODEL, "localiser.enabled": True, "localiser.train_minutes": 0.02, "localiser.channels": 8,
                "localiser.keypoints": 4, "localiser.frame_stride": 2}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("localiser")
    dataset = write_synthetic_dataset(tmp / "ds", episodes=3, length=30)
    cfg = small_train_config(dataset, tmp / "run", steps=4, model_overrides=json.dumps(LOCALISER_ON))
    return train(cfg, quiet=True).run_dir


def _obs(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    cube = np.r_[0.3, 0.05, 0.022, 1.0, 0.0, 0.0, 0.0, 0.044]
    return {"agent_pos": rng.uniform(-0.3, 0.3, size=7).astype(np.float32),
            "pixels": {"front": rng.integers(0, 255, size=(96, 96, 3), dtype=np.uint8)},
            "environment_state": np.tile(cube, 3).astype(np.float32)}


def test_localiser_reads_frames_and_round_trips_through_safetensors(tmp_path):
    cfg = LocaliserConfig(channels=8, keypoints=4)
    net = CubeLocaliser(cfg)
    frames = np.random.default_rng(0).integers(0, 255, (2, 96, 96, 3), dtype=np.uint8)
    out = net.locate(frames)
    assert out.shape == (2, 15) and torch.isfinite(out).all()
    save_localiser(net, tmp_path / WEIGHTS_FILE)
    torch.testing.assert_close(load_localiser(tmp_path / WEIGHTS_FILE, cfg).locate(frames), out)
    with pytest.raises(ShapeError):
        net.locate(frames.astype(np.float32))
    with pytest.raises(ShapeError):
        net(torch.zeros(2, 1, 96, 96))


def test_anchor_grows_by_the_cube_features_only_with_the_localiser():
    assert MecoConfig.create("tiny", "fastwam", **{"localiser.enabled": False}).anchor_dim == 7
    assert MecoConfig.create("tiny", "fastwam").anchor_dim == 22  # on by default
    with pytest.raises(ConfigError):
        LocaliserConfig(position_noise_m=-1.0)


def test_role_order_follows_the_stack_instruction():
    assert instruction_role_order(stack_instruction((2, 0, 1))) == (2, 0, 1)
    assert instruction_role_order("Sort the three cubes by size.") == (0, 1, 2)
    feats = torch.arange(15, dtype=torch.float32).view(1, 15)
    ordered = role_ordered(feats, [stack_instruction((2, 0, 1))])
    assert ordered[0, :5].tolist() == list(range(10, 15)) and ordered[0, 5:10].tolist() == list(range(0, 5))


def test_training_noise_moves_positions_only_by_about_sigma():
    torch.manual_seed(0)
    objects = TrainingObjects.for_episodes(["Sort the three cubes by size."], sigma_m=0.003)
    targets = torch.zeros(20000, 15)
    noisy = training_features(targets, objects.order.expand(20000, 15), objects.noise_std)
    std = noisy.std(0).view(3, 5)
    expected = position_noise_std(0.003).view(3, 5)
    torch.testing.assert_close(std[:, :3], expected[:, :3], rtol=0.05, atol=0)
    assert torch.all(noisy.view(-1, 3, 5)[..., 3:] == 0)  # yaw terms untouched


def test_trained_run_carries_its_localiser_and_a0_reads_it(run_dir):
    ckpt = resolve_checkpoint(run_dir)
    assert (ckpt / WEIGHTS_FILE).is_file() and (ckpt / "localiser_log.json").is_file()
    policy = load_policy(run_dir)
    obs = _obs()
    base = policy.prepare_inputs(obs).state
    assert base.shape == (1, 22)
    policy.locate = lambda frames: torch.full((len(frames), 15), 0.5)
    moved = policy.prepare_inputs(obs).state
    assert torch.equal(moved[:, :7], base[:, :7]) and torch.all(moved[:, 7:] == 0.5)
    torch.manual_seed(0)
    a = policy.predict_action_chunk(obs)
    policy.locate = lambda frames: torch.full((len(frames), 15), -0.5)
    torch.manual_seed(0)
    assert not np.allclose(a, policy.predict_action_chunk(obs))  # the chunk depends on the cube features


def test_cube_memory_averages_a_resting_cube_across_frames_until_reset(run_dir):
    policy = load_policy(run_dir, cube_memory=True)
    obs = _obs()
    obs["agent_pos"] = np.zeros(7, dtype=np.float32)  # tcp far above the cubes of `_fixed`
    fixed = state_head_targets(obs["environment_state"])[None]
    wobble = torch.zeros(1, 15)
    wobble[0, 0] = 0.02  # cube 0 x: +2 mm in workspace units

    policy.locate = lambda frames: fixed.clone()
    first = policy.prepare_inputs(obs).state[:, 7:]
    policy.locate = lambda frames: fixed + wobble
    second = policy.prepare_inputs(obs).state[:, 7:]
    torch.testing.assert_close(second - first, wobble / 2)  # the mean of the two frames
    policy.reset()
    torch.testing.assert_close(policy.prepare_inputs(obs).state[:, 7:] - first, wobble)  # forgotten
    assert load_policy(run_dir).config.cube_memory is False


def test_follow_grasp_reaches_the_cube_memory_and_needs_it(run_dir):
    from meco_policy.pipeline.configuration_policy import PolicyConfig

    assert load_policy(run_dir, cube_memory=True, follow_grasp=True)._memory.follow_grasp is True
    assert load_policy(run_dir, cube_memory=True)._memory.follow_grasp is False
    with pytest.raises(ConfigError, match="cube_memory"):
        PolicyConfig(follow_grasp=True)
    anchored = load_policy(run_dir, cube_memory=True, anchor_grasp=True)._memory
    assert anchored.anchor_grasp is True and anchored.follow_grasp is True


def test_privileged_source_reads_the_simulator_state(run_dir):
    policy = load_policy(run_dir, object_source="privileged")
    obs = _obs()
    state = policy.prepare_inputs(obs).state
    torch.testing.assert_close(state[0, 7:], state_head_targets(obs["environment_state"]))
    with pytest.raises(ShapeError, match="environment_state"):
        policy.prepare_inputs({k: v for k, v in obs.items() if k != "environment_state"})
    with pytest.raises(ConfigError):
        load_policy(run_dir, object_source="oracle")


def test_pixel_and_exact_pose_evaluations_default_to_their_own_folders(run_dir):
    for source in ("pixels", "privileged"):
        evaluate(EvalConfig(ckpt=str(run_dir), episodes=1, max_steps=2, videos=0, object_source=source), quiet=True)
    for folder, source in (("MecoStackCubes-v0", "pixels"), ("MecoStackCubes-v0-priv", "privileged")):
        saved = json.loads((run_dir / "eval" / folder / "results.json").read_text())
        assert saved["config"]["object_source"] == source  # the second evaluation did not overwrite the first


def test_missing_or_corrupt_localiser_is_a_typed_error(run_dir, tmp_path):
    import shutil

    ckpt = tmp_path / "ckpt"
    shutil.copytree(resolve_checkpoint(run_dir), ckpt)
    (ckpt / WEIGHTS_FILE).write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointCorrupt):
        load_policy(ckpt)
    (ckpt / WEIGHTS_FILE).unlink()
    with pytest.raises(CheckpointCorrupt):
        load_policy(ckpt)


def test_a_failed_localiser_process_is_a_typed_error(tmp_path):
    from meco_policy.pipeline.frame_cache import CacheError
    from meco_policy.pipeline.run_assets import LocaliserJob

    empty = tmp_path / "empty"
    empty.mkdir()
    cfg = MecoConfig.create("tiny", "fastwam", **{"localiser.enabled": True, "localiser.train_minutes": 0.01})
    job = LocaliserJob(empty, cfg, "front", seed=0)  # no episodes: the child raises
    with pytest.raises(CacheError, match="localiser training failed"):
        job.wait()


def test_a_config_from_before_the_localiser_rebuilds_without_it():
    data = MecoConfig.create("tiny", "fastwam", **{"localiser.enabled": True}).to_dict()
    del data["localiser"]
    assert MecoConfig.from_dict(data).localiser.enabled is False


def test_the_wam_takes_the_localisers_core_back_when_it_is_done():
    from types import SimpleNamespace

    from meco_policy.pipeline.training import reclaim_localiser_core

    job = SimpleNamespace(running=True)
    session = SimpleNamespace(threads_after_localiser=2, assets=SimpleNamespace(localiser_job=job))
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert not reclaim_localiser_core(session) and torch.get_num_threads() == 1  # still training
        job.running = False
        assert reclaim_localiser_core(session) and torch.get_num_threads() == 2
        assert session.threads_after_localiser is None and not reclaim_localiser_core(session)
    finally:
        torch.set_num_threads(before)


def _lock_case(tmp_path):
    from meco_policy.pipeline.run_assets import localiser_dir

    empty = tmp_path / "empty"
    empty.mkdir()
    cfg = MecoConfig.create("tiny", "fastwam", **{"localiser.enabled": True, "localiser.train_minutes": 0.01})
    folder = localiser_dir(empty, cfg, 0)
    return empty, cfg, folder, folder.with_name(folder.name + ".lock")


def test_a_second_run_waits_for_the_localiser_another_run_trains(tmp_path):
    import subprocess
    import sys

    from meco_policy.model.localiser import WEIGHTS_FILE as LOCALISER_FILE
    from meco_policy.pipeline.run_assets import LocaliserJob

    empty, cfg, folder, lock = _lock_case(tmp_path)
    owner = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        lock.parent.mkdir(parents=True)
        lock.write_text(str(owner.pid))
        job = LocaliserJob(empty, cfg, "front", seed=0)
        assert job.trained_by == owner.pid and not job.running  # no second training process
        assert job.busy  # but a localiser is in training: a sweep counts it as using a core
        folder.mkdir()
        (folder / LOCALISER_FILE).write_bytes(b"weights")  # the other run finishes
        assert not job.busy
        assert job.wait(poll_s=0.01) == folder
        assert lock.read_text() == str(owner.pid)  # the owner's lock is the owner's to release
    finally:
        owner.kill()
        owner.wait()


def test_a_stale_localiser_lock_is_taken_over_and_released(tmp_path):
    import subprocess
    import sys

    from meco_policy.pipeline.frame_cache import CacheError
    from meco_policy.pipeline.run_assets import LocaliserJob

    empty, cfg, folder, lock = _lock_case(tmp_path)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    lock.parent.mkdir(parents=True)
    lock.write_text(str(dead.pid))
    job = LocaliserJob(empty, cfg, "front", seed=0)
    assert job.trained_by is None and job._process is not None  # it trains the localiser itself
    with pytest.raises(CacheError, match="localiser training failed"):
        job.wait()  # no episodes: the child raises
    assert not lock.exists()


def test_when_the_other_runs_localiser_dies_the_waiter_trains_it(tmp_path):
    import subprocess
    import sys

    from meco_policy.pipeline.frame_cache import CacheError
    from meco_policy.pipeline.run_assets import LocaliserJob

    empty, cfg, folder, lock = _lock_case(tmp_path)
    owner = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(0.5)"])
    lock.parent.mkdir(parents=True)
    lock.write_text(str(owner.pid))
    job = LocaliserJob(empty, cfg, "front", seed=0)
    assert job.trained_by == owner.pid
    owner.wait()
    assert not job.busy  # its trainer died: nothing is training it now
    with pytest.raises(CacheError, match="no episodes"):  # trained here, in the foreground
        job.wait(poll_s=0.01)


def test_a_camera_frame_run_reads_the_camera_pose_from_the_observation(tmp_path):
    dataset = write_synthetic_dataset(tmp_path / "ds", episodes=3, length=30)
    overrides = {**LOCALISER_ON, "localiser.frame": "camera"}
    cfg = small_train_config(dataset, tmp_path / "run", steps=2, model_overrides=json.dumps(overrides))
    policy = load_policy(train(cfg, quiet=True).run_dir)
    assert policy.reads_camera_pose and not load_policy(cfg.out, object_source="privileged").reads_camera_pose
    obs = _obs()
    with pytest.raises(ShapeError, match="pixels_camera_agent_pos"):
        policy.prepare_inputs(obs)
    pose = np.eye(4)
    pose[:3, 3] = [0.0, -0.6, 0.5]  # the synthetic data's camera: its reference pose
    at_ref = policy.prepare_inputs({**obs, "camera": {"front": {"extrinsics": pose}}}).state
    pose[0, 3] += 0.01
    moved = policy.prepare_inputs({**obs, "camera": {"front": {"extrinsics": pose}}}).state
    cube_x = [7 + 5 * i for i in range(3)]  # a0: 7 joints, then (x, y, z, sin, cos) per cube in workspace units
    torch.testing.assert_close(moved[0, cube_x] - at_ref[0, cube_x], torch.full((3,), 0.1), atol=1e-5, rtol=0)


def test_an_auto_frame_run_stores_the_frame_its_data_chose(tmp_path):
    dataset = write_synthetic_dataset(tmp_path / "ds", episodes=3, length=20)  # one fixed camera
    overrides = {**LOCALISER_ON, "localiser.frame": "auto"}
    cfg = small_train_config(dataset, tmp_path / "run", steps=2, model_overrides=json.dumps(overrides))
    policy = load_policy(train(cfg, quiet=True).run_dir)
    assert policy.deployed.config.localiser.frame == "world" and not policy.reads_camera_pose
    recorded = json.loads(json.loads((tmp_path / "run" / "train_config.json").read_text())["model_overrides"])
    assert recorded["localiser.frame"] == "world"  # the record names the frame the data chose, not auto


def test_photometric_jitter_changes_the_light_only_and_is_seeded():
    from meco_policy.pipeline.localiser_training import photometric_jitter

    images = torch.rand(4, 3, 16, 16)
    out = photometric_jitter(images, torch.Generator().manual_seed(0))
    assert out.shape == images.shape and out.min() >= 0 and out.max() <= 1
    assert not torch.allclose(out, images, atol=1e-3)
    assert torch.equal(out, photometric_jitter(images, torch.Generator().manual_seed(0)))
    # brightness and contrast gains keep a bright spot where it was: the targets need not move
    spot = torch.zeros(2, 3, 16, 16)
    spot[:, :, 5, 9] = 0.8
    moved = photometric_jitter(spot, torch.Generator().manual_seed(1))
    assert all(divmod(int(m.mean(0).argmax()), 16) == (5, 9) for m in moved)


def test_augment_names_its_own_localiser_folder_and_the_default_keeps_the_old_name(tmp_path):
    from meco_policy.pipeline.run_assets import localiser_dir

    base = MecoConfig.create("tiny", "fastwam", **{"localiser.enabled": True})
    augmented = MecoConfig.create("tiny", "fastwam", **{"localiser.enabled": True, "localiser.augment": True})
    # the folder name a default localiser had before the `augment` field existed (commit 3298584)
    assert localiser_dir(tmp_path, base, 0).name == "localiser-f15478c5f248"
    assert localiser_dir(tmp_path, augmented, 0) != localiser_dir(tmp_path, base, 0)


def test_peak_window_reads_the_strongest_spot_not_the_middle_of_two():
    from meco_policy.model.localiser import around_peak

    logits = torch.full((1, 1, 16 * 16), -5.0)
    logits[0, 0, 2 * 16 + 2] = 6.0  # the stronger spot, at row 2, col 2
    logits[0, 0, 12 * 16 + 12] = 5.5
    cols = torch.linspace(-1, 1, 16).repeat(16)
    whole = (torch.softmax(logits, -1) * cols).sum(-1)
    near = (torch.softmax(around_peak(logits, 16, 16, 2), -1) * cols).sum(-1)
    assert abs(float(near) - float(cols[2])) < 1e-3 and float(whole) > float(cols[2]) + 0.3
    far = logits.clone()
    far[0, 0, 15 * 16 + 15] = 5.9  # a change outside the window moves the whole-map reading only
    assert float((torch.softmax(around_peak(far, 16, 16, 2), -1) * cols).sum(-1)) == pytest.approx(float(near))
    assert float((torch.softmax(far, -1) * cols).sum(-1)) != pytest.approx(float(whole))


def test_cube_keypoints_put_keypoint_i_on_cube_i_pixel():
    net = CubeLocaliser(LocaliserConfig(channels=8, keypoints=4, frame="image", cube_keypoints=True, peak_window=3))
    with torch.no_grad():
        net.head[-1].weight.zero_()
        net.head[-1].bias.zero_()
    images = torch.rand(2, 3, 96, 96)
    out = net(images).view(2, 3, 5)
    b = images.shape[0]
    ys = torch.linspace(-1, 1, 96).view(1, 1, 96, 1).expand(b, 1, 96, 96)
    xs = torch.linspace(-1, 1, 96).view(1, 1, 1, 96).expand(b, 1, 96, 96)
    from meco_policy.model.localiser import around_peak
    maps = net.conv(torch.cat([images, xs, ys], 1))
    attn = torch.softmax(around_peak(maps.flatten(2), 24, 24, 3), -1).view(b, 4, 24, 24)
    kx = (attn * torch.linspace(-1, 1, 24).view(1, 1, 1, 24)).sum((2, 3))
    ky = (attn * torch.linspace(-1, 1, 24).view(1, 1, 24, 1)).sum((2, 3))
    torch.testing.assert_close(out[..., 0], kx[:, :3])
    torch.testing.assert_close(out[..., 1], ky[:, :3])
    assert (out[..., 2:] == 0).all()


def test_cube_keypoints_need_the_image_frame_and_three_keypoints():
    with pytest.raises(ConfigError, match="image frame"):
        CubeLocaliser(LocaliserConfig(channels=8, keypoints=4, frame="world", cube_keypoints=True))
    with pytest.raises(ConfigError, match="keypoints >= 3"):
        LocaliserConfig(keypoints=2, cube_keypoints=True)
    with pytest.raises(ConfigError, match="peak_window"):
        LocaliserConfig(peak_window=-1)


def test_peak_window_names_its_own_localiser_folder(tmp_path):
    from meco_policy.pipeline.run_assets import localiser_dir

    base = MecoConfig.create("tiny", "fastwam", **{"localiser.enabled": True})
    windowed = MecoConfig.create("tiny", "fastwam", **{"localiser.enabled": True, "localiser.peak_window": 2})
    assert localiser_dir(tmp_path, base, 0).name == "localiser-f15478c5f248"
    assert localiser_dir(tmp_path, windowed, 0) != localiser_dir(tmp_path, base, 0)


def test_global_context_starts_as_the_plain_localiser_and_lets_far_pixels_reach_a_map():
    torch.manual_seed(0)
    plain = CubeLocaliser(LocaliserConfig(channels=8, keypoints=4))
    context = CubeLocaliser(LocaliserConfig(channels=8, keypoints=4, global_context=True))
    context.load_state_dict({**plain.state_dict(), **{k: v for k, v in context.state_dict().items()
                                                      if k.startswith("context.")}})
    images = torch.rand(2, 3, 96, 96)
    torch.testing.assert_close(context(images), plain(images))  # zero-initialised: no change until it trains
    with torch.no_grad():
        context.context.weight.normal_()
    far = images.clone()
    far[:, :, 72:, 72:] = 1.0 - far[:, :, 72:, 72:]  # the bottom-right corner only
    for net, reaches in ((plain, False), (context, True)):
        corner = net.keypoint_maps(images)[:, :, :4, :4]  # top-left cells: 23-pixel receptive field
        moved = net.keypoint_maps(far)[:, :, :4, :4]
        assert (not torch.allclose(corner, moved)) == reaches


def test_global_context_is_read_back_from_its_file(tmp_path):
    from meco_policy.model.localiser import stored_config

    net = CubeLocaliser(LocaliserConfig(channels=8, keypoints=4, global_context=True))
    save_localiser(net, tmp_path / WEIGHTS_FILE)
    cfg = stored_config(tmp_path / WEIGHTS_FILE)
    assert cfg.global_context and load_localiser(tmp_path / WEIGHTS_FILE, cfg).context is not None
    save_localiser(CubeLocaliser(LocaliserConfig(channels=8, keypoints=4)), tmp_path / "plain.safetensors")
    assert not stored_config(tmp_path / "plain.safetensors").global_context


def test_relit_copies_need_the_image_frame_and_name_their_own_folder(tmp_path):
    from meco_policy.pipeline.run_assets import localiser_dir

    with pytest.raises(ConfigError, match="image frame"):
        LocaliserConfig(frame="world", relit_copies=1)
    with pytest.raises(ConfigError, match="relit_copies"):
        LocaliserConfig(frame="image", relit_copies=-1)
    base = MecoConfig.create("tiny", "fastwam", **{"localiser.enabled": True})
    assert localiser_dir(tmp_path, base, 0).name == "localiser-f15478c5f248"
    for change in ({"localiser.frame": "image", "localiser.relit_copies": 1}, {"localiser.global_context": True}):
        other = MecoConfig.create("tiny", "fastwam", **{"localiser.enabled": True, **change})
        assert localiser_dir(tmp_path, other, 0) != localiser_dir(tmp_path, base, 0)


def test_relit_frames_add_copies_of_the_recorded_states_under_new_looks(tmp_path):
    from meco_envs.collect import collect
    from meco_envs.dataset import list_episodes, read_episode
    from meco_policy.pipeline.localiser_training import joined, load_localiser_frames, relit_localiser_frames

    collect(env_id="MecoStackCubesRandomized-v0", episodes=1, out=str(tmp_path / "d"), seed=5, image_size=16)
    paths = list_episodes(tmp_path / "d")
    recorded = load_localiser_frames(paths, "front", 10, frame="image")
    relit = relit_localiser_frames(paths, "front", 10, copies=2, seed=0, quiet=True)
    n = len(recorded.images)
    assert relit.images.shape == (2 * n, 16, 16, 3)
    np.testing.assert_allclose(relit.targets, np.concatenate([recorded.targets] * 2))  # the recorded poses
    np.testing.assert_allclose(relit.intrinsics, np.concatenate([recorded.intrinsics] * 2))
    assert not np.allclose(relit.extrinsics[:n], recorded.extrinsics)  # another camera jitter
    assert not np.array_equal(relit.images[:n], relit.images[n:])
    both = joined(recorded, relit)
    assert len(both.images) == 3 * n and both.extrinsics.shape == (3 * n, 4, 4)
    with pytest.raises(ConfigError, match="cannot join"):
        joined(recorded, recorded._replace(images=recorded.images[:, :8], intrinsics=None))
    assert read_episode(paths[0], ("pixels",), "front")["pixels"].shape[1:3] == (16, 16)


def test_relit_frames_refuse_a_dataset_of_a_clean_id(tmp_path):
    from meco_envs.collect import collect
    from meco_envs.dataset import list_episodes
    from meco_envs.errors import DatasetError
    from meco_policy.pipeline.localiser_training import relit_localiser_frames

    collect(env_id="MecoStackCubes-v0", episodes=1, out=str(tmp_path / "d"), seed=5, image_size=16)
    with pytest.raises(DatasetError, match="randomized"):
        relit_localiser_frames(list_episodes(tmp_path / "d"), "front", 10, copies=1, seed=0, quiet=True)


def _frames(n: int, steps: np.ndarray | None) -> "LocaliserFrames":
    from meco_policy.pipeline.localiser_training import LocaliserFrames

    return LocaliserFrames(np.zeros((n, 8, 8, 3), np.uint8), np.zeros((n, 15), np.float32), steps=steps)


def test_start_share_draws_that_share_of_each_batch_from_episode_starts():
    from meco_policy.pipeline.localiser_training import START_STEPS, BatchSampler

    steps = np.tile(np.arange(0, 200, 2), 10)  # 10 episodes of 100 frames at stride 2
    cfg = LocaliserConfig(batch_size=40, start_share=0.25)
    sampler = BatchSampler(_frames(len(steps), steps), cfg, np.random.default_rng(0))
    counts = [np.sum(steps[sampler.draw()] < START_STEPS) for _ in range(200)]
    assert len(sampler.draw()) == 40
    assert min(counts) >= 10  # the drawn share, plus what the uniform part finds there
    plain = BatchSampler(_frames(len(steps), steps), LocaliserConfig(batch_size=40), np.random.default_rng(0))
    assert np.mean([np.sum(steps[plain.draw()] < START_STEPS) for _ in range(200)]) < 2
    with pytest.raises(ConfigError, match="episode steps"):
        BatchSampler(_frames(10, None), cfg, np.random.default_rng(0))


def test_hard_share_draws_unseen_frames_first_then_by_their_last_loss():
    from meco_policy.pipeline.localiser_training import BatchSampler

    sampler = BatchSampler(_frames(100, np.arange(100)), LocaliserConfig(batch_size=20, hard_share=0.5),
                           np.random.default_rng(0))
    sampler.update(np.arange(90), torch.full((90,), 0.01))
    first = sampler.draw()[10:]  # the hard half
    assert np.mean(first >= 90) > 0.5  # 10 unseen frames out of 100 fill most of it
    sampler.update(np.arange(100), torch.where(torch.arange(100) == 7, 1.0, 0.001))
    hard = np.concatenate([sampler.draw()[10:] for _ in range(50)])
    assert np.mean(hard == 7) > 0.5  # one frame holds about 0.9 of the loss
    assert sampler.loss is not None and sampler.loss[7] == 1.0


@pytest.mark.parametrize("changes", [{"start_share": -0.1}, {"hard_share": 1.5}, {"hard_share": float("nan")},
                                     {"start_share": 0.6, "hard_share": 0.6}])
def test_batch_shares_out_of_range_are_config_errors(changes):
    with pytest.raises(ConfigError, match="share"):
        LocaliserConfig(**changes)


def test_the_batch_shares_name_their_own_localiser_folder_and_the_default_keeps_the_old_name(tmp_path):
    from meco_policy.pipeline.run_assets import localiser_dir

    def named(**changes) -> str:
        return localiser_dir(tmp_path, MecoConfig.create("tiny", "fastwam", **{"localiser.enabled": True, **changes}),
                             0).name

    assert named() == "localiser-f15478c5f248"  # at 0, as before the fields existed
    assert len({named(), named(**{"localiser.start_share": 0.1}), named(**{"localiser.hard_share": 0.1}),
                named(**{"localiser.ema_decay": 0.999})}) == 4


def test_the_deadline_cuts_the_budget_of_a_localiser_trained_beside_the_wam(tmp_path):
    import time

    from meco_policy.pipeline.localiser_training import summary_line

    dataset = write_synthetic_dataset(tmp_path / "ds", episodes=3, length=30)
    long_localiser = {**LOCALISER_ON, "localiser.train_minutes": 30.0}  # alone it would train 30 minutes
    deadline_s = 15.0
    cfg = small_train_config(dataset, tmp_path / "run", steps=100000, model_overrides=json.dumps(long_localiser),
                             deadline_min=deadline_s / 60, eval_episodes=0)
    started = time.monotonic()
    result = train(cfg, quiet=True)
    assert time.monotonic() - started < deadline_s + 10.0  # process start and the final checkpoint
    log = json.loads((result.checkpoint / "localiser_log.json").read_text())
    assert log["budget_cut"] and log["budget_s"] < deadline_s and log["train_s"] < deadline_s
    assert "cut to fit the command's deadline" in summary_line(log)
    assert log["load_s"] > 0 and log["relight_s"] >= 0 and "read in" in summary_line(log)  # its frames, timed


def test_a_localiser_without_an_end_keeps_its_own_budget_and_one_past_its_end_trains_a_second():
    import time

    from meco_policy.pipeline.localiser_training import LocaliserFrames, summary_line, train_localiser

    rng = np.random.default_rng(0)
    frames = LocaliserFrames(rng.integers(0, 255, (16, 24, 24, 3), dtype=np.uint8),
                             rng.normal(size=(16, 15)).astype(np.float32))
    cfg = LocaliserConfig(channels=8, keypoints=4, train_minutes=0.02, batch_size=4)
    _, own = train_localiser(frames, frames, cfg, seed=0, quiet=True, end_by=time.time() + 3600)
    assert own["budget_s"] == pytest.approx(1.2) and not own["budget_cut"] and own["train_s"] >= 1.2
    assert "cut" not in summary_line(own)
    _, late = train_localiser(frames, frames, cfg, seed=0, quiet=True, end_by=time.time() - 60)
    assert late["budget_cut"] and late["budget_s"] == 1.0 and late["steps"] > 0


def test_a_localiser_with_ema_keeps_the_average_of_its_weights_not_the_last_ones():
    from meco_policy.pipeline.localiser_training import LocaliserFrames, train_localiser

    rng = np.random.default_rng(0)
    frames = LocaliserFrames(rng.integers(0, 255, (16, 24, 24, 3), dtype=np.uint8),
                             rng.normal(size=(16, 15)).astype(np.float32))
    cfg = LocaliserConfig(channels=8, keypoints=4, train_minutes=0.01, batch_size=4, lr=1e-2)
    torch.manual_seed(0)
    start = torch.nn.utils.parameters_to_vector(CubeLocaliser(cfg).parameters())

    def moved(config: LocaliserConfig) -> tuple[float, int]:
        net, log = train_localiser(frames, frames, config, seed=0, quiet=True)
        return (torch.nn.utils.parameters_to_vector(net.parameters()) - start).norm().item(), log["steps"]

    raw, steps = moved(cfg)
    # an average that barely forgets: about the weights after the first step, which start it
    averaged, ema_steps = moved(dataclasses.replace(cfg, ema_decay=0.999999))
    assert steps > 5 and ema_steps > 5
    assert 0 < averaged < 0.3 * raw


@pytest.mark.parametrize("decay", [1.0, -0.1, float("nan")])
def test_an_ema_decay_outside_zero_to_one_is_a_config_error(decay):
    with pytest.raises(ConfigError, match="ema_decay"):
        LocaliserConfig(ema_decay=decay)
