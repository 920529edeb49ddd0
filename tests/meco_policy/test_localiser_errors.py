"""benchmarks/localiser_errors.py: each (frame, cube) lands in the class its simulator state says."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from _benchmark_script import load_benchmark

localiser_errors = load_benchmark("localiser_errors")

EDGE = 0.044


def _state(positions: list[tuple[float, float, float]]) -> np.ndarray:
    s = np.zeros((1, 3, 8), dtype=np.float32)
    s[0, :, :3] = positions
    s[0, :, 3] = 1.0  # identity orientation
    s[0, :, 7] = EDGE
    return s.reshape(1, 24)


def _names(state: np.ndarray) -> list[str]:
    return [localiser_errors.CLASSES[k] for k in localiser_errors.cube_classes(state)[0]]


def test_resting_cubes_on_the_table_and_on_a_cube():
    h = EDGE / 2
    assert _names(_state([(0.3, 0.0, h), (0.3, 0.1, h), (0.3, 0.1, 3 * h)])) == ["on table", "on table", "on a cube"]


def test_a_carried_cube_marks_the_resting_cube_below_it_only():
    h = EDGE / 2
    state = _state([(0.3, 0.0, h), (0.3, 0.01, 3 * h + 0.02), (0.3, 0.15, h)])
    assert _names(state) == ["under the carried cube", "carried", "on table"]


def test_a_cube_lifted_beside_a_resting_cube_does_not_mark_it():
    h = EDGE / 2
    state = _state([(0.3, 0.0, h), (0.3, 0.06, h + 0.05), (0.3, 0.15, h)])
    assert _names(state) == ["on table", "carried", "on table"]


def test_summary_rows_split_the_errors_by_class():
    err = np.array([[1.0, 2.0, 9.0]])
    cls = np.array([[0, 0, 3]])
    rows = {r["class"]: r for r in localiser_errors.summarise(err, cls)}
    assert rows["on table"]["mean"] == 1.5 and rows["carried"]["mean"] == 9.0
    assert rows["on a cube"]["samples"] == 0 and "mean" not in rows["on a cube"]
    assert rows["all"]["samples"] == 3


class _CentreReader(torch.nn.Module):
    """Reads every cube at the image centre, at the height its targets give (so only the pixel part errs)."""

    frame = "image"

    def __init__(self, z_scaled: float) -> None:
        super().__init__()
        self.z_scaled = z_scaled

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        out = torch.zeros(len(images), 3, 5)
        out[..., 2] = self.z_scaled
        return out.view(len(images), 15)


def test_an_image_frame_reading_splits_into_its_pixel_and_height_errors(tmp_path):
    from _policy_fixtures import looking_down_pose, write_synthetic_dataset
    from meco_envs.dataset import read_episode
    from meco_policy.model.state_targets import state_head_targets

    data = write_synthetic_dataset(tmp_path / "ds", episodes=1, length=6, camera_pose=looking_down_pose())
    ep = sorted(data.glob("episode_*.h5"))[0]
    a = read_episode(ep, ("environment_state", "extrinsics", "intrinsics"), "front")
    z = float(state_head_targets(a["environment_state"]).view(-1, 3, 5)[0, 0, 2])  # every synthetic cube: 0.022 m
    px, z_mm, at_true_z, classes = localiser_errors.image_reading_errors(_CentreReader(z), ep, "front")
    pos = np.asarray(a["environment_state"], dtype=np.float64).reshape(-1, 3, 8)[..., :3]
    cam = (pos - a["extrinsics"][:, None, :3, 3]) @ a["extrinsics"][0, :3, :3]  # the fixed camera's frame
    pix = (cam / cam[..., 2:3]) @ np.asarray(a["intrinsics"]).T
    np.testing.assert_allclose(px, np.linalg.norm(pix[..., :2] - 47.5, axis=-1), atol=1e-4)
    np.testing.assert_allclose(z_mm, 0.0, atol=1e-4)
    assert classes.shape == px.shape and px.min() > 1.0  # the synthetic cubes sit off the optical axis
    # a wrong height moves the lifted reading, but not the error at the true height: that is the pixels' alone
    px2, z2_mm, at_true_z2, _ = localiser_errors.image_reading_errors(_CentreReader(z + 0.4), ep, "front")
    np.testing.assert_allclose(z2_mm, 20.0, atol=1e-3)  # 0.4 workspace units of 50 mm
    np.testing.assert_allclose(px2, px, atol=1e-5)
    np.testing.assert_allclose(at_true_z2, at_true_z, atol=1e-3)
    assert at_true_z.min() > 0.5  # off-centre cubes: the centre pixel's ray misses them at their height


def test_the_stored_frame_is_read_from_the_weights_metadata_or_their_keys(tmp_path):
    from safetensors.torch import save_file

    from meco_policy.model.configuration_meco import LocaliserConfig
    from meco_policy.model.localiser import CubeLocaliser, save_localiser, stored_frame

    for frame in ("world", "camera", "image"):
        save_localiser(CubeLocaliser(LocaliserConfig(channels=8, keypoints=4, frame=frame)), tmp_path / f"{frame}.st")
        assert stored_frame(tmp_path / f"{frame}.st") == frame
    old = CubeLocaliser(LocaliserConfig(channels=8, keypoints=4, frame="camera")).state_dict()
    save_file({k: v.contiguous() for k, v in old.items()}, str(tmp_path / "legacy.st"))  # no metadata
    assert stored_frame(tmp_path / "legacy.st") == "camera"


def test_the_stored_config_rebuilds_widths_and_readout_options(tmp_path):
    from safetensors.torch import save_file

    from meco_policy.model.configuration_meco import LocaliserConfig
    from meco_policy.model.localiser import CubeLocaliser, save_localiser, stored_config

    cfg = LocaliserConfig(channels=8, keypoints=4, frame="image", peak_window=2, cube_keypoints=True)
    save_localiser(CubeLocaliser(cfg), tmp_path / "new.st")
    got = stored_config(tmp_path / "new.st")
    assert (got.channels, got.keypoints, got.frame, got.peak_window, got.cube_keypoints) == (8, 4, "image", 2, True)
    old = CubeLocaliser(LocaliserConfig(channels=8, keypoints=6)).state_dict()
    save_file({k: v.contiguous() for k, v in old.items()}, str(tmp_path / "legacy.st"))  # no metadata
    got = stored_config(tmp_path / "legacy.st")
    assert (got.channels, got.keypoints, got.frame, got.peak_window, got.cube_keypoints) == (8, 6, "world", 0, False)


def test_the_split_option_measures_training_episodes_or_the_held_out_ones(tmp_path):
    import json
    import sys

    import pytest

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _policy_fixtures import write_synthetic_dataset
    from meco_policy.model.configuration_meco import LocaliserConfig
    from meco_policy.model.localiser import WEIGHTS_FILE, CubeLocaliser, save_localiser

    from meco_envs.dataset import list_episodes

    data = write_synthetic_dataset(tmp_path / "d", episodes=6, length=12)
    save_localiser(CubeLocaliser(LocaliserConfig(channels=8, keypoints=4)), tmp_path / WEIGHTS_FILE)
    held = len(localiser_errors.split_paths(list_episodes(data), 0)[1])
    assert 0 < held < 4
    for split, key, count in (("train", "train_episodes", 2), ("held-out", "held_out_episodes", held)):
        out = tmp_path / f"{split}.json"
        args = ["--localiser", str(tmp_path), "--dataset", str(data), "--split", split, "--out", str(out)]
        assert localiser_errors.main(args + (["--max-episodes", "2"] if split == "train" else [])) == 0
        doc = json.loads(out.read_text())
        assert doc["split"] == split and doc[key] == count
    with pytest.raises(SystemExit):
        localiser_errors.main(["--localiser", str(tmp_path), "--dataset", str(data), "--max-episodes", "0"])


def test_a_reading_nearer_another_cubes_centre_is_confused():
    state = _state([(0.25, -0.05, 0.022), (0.25, 0.05, 0.022), (0.33, 0.0, 0.022)])
    from meco_policy.model.state_targets import state_head_targets

    read = state_head_targets(state).numpy().copy()
    assert not localiser_errors.confused(read, state).any()
    read[0, 1] = read[0, 6]  # cube 0's y read at cube 1's
    read[0, 0] = read[0, 5]
    assert localiser_errors.confused(read, state)[0].tolist() == [True, False, False]
    flags = [np.array([[False] * 3, [True, False, False]]), np.zeros((3, 3), bool)]
    summary = localiser_errors.confusion_summary(flags)
    assert summary == {"frames": 0.2, "first_frames": 0.0, "episodes": 0.5}


def test_split_all_measures_every_episode_of_the_dataset(tmp_path):
    import json
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _policy_fixtures import write_synthetic_dataset
    from meco_policy.model.configuration_meco import LocaliserConfig
    from meco_policy.model.localiser import WEIGHTS_FILE, CubeLocaliser, save_localiser

    data = write_synthetic_dataset(tmp_path / "d", episodes=3, length=8)
    save_localiser(CubeLocaliser(LocaliserConfig(channels=8, keypoints=4)), tmp_path / WEIGHTS_FILE)
    out = tmp_path / "all.json"
    assert localiser_errors.main(["--localiser", str(tmp_path), "--dataset", str(data), "--split", "all",
                                  "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["all_episodes"] == 3 and doc["split"] == "all"
    assert set(doc["each frame confused"]) == {"frames", "first_frames", "episodes"}
    assert len(doc["each frame first frame"]["mean_mm_per_cube"]) == 3
