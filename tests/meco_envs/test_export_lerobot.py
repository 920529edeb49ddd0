"""Round trip through LeRobot v3: our episodes -> lerobot-dataset's writer -> its reader -> our episodes."""
from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

pytest.importorskip("ledataset", reason='LeRobot interop is the optional extra: pip install -e ".[lerobot]"')

from meco_envs import export_lerobot as ex  # noqa: E402
from meco_envs.collect import collect  # noqa: E402
from meco_envs.dataset import EpisodeDataset, list_episodes  # noqa: E402
from meco_envs.errors import DatasetError  # noqa: E402


@pytest.fixture(scope="module")
def ours(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ours") / "stack"
    collect(env_id="MecoStackCubes-v0", episodes=2, out=str(out), image_size=32)
    return out


@pytest.fixture(scope="module")
def exported(ours: Path, tmp_path_factory) -> Path:
    return ex.export_to_lerobot(ours, tmp_path_factory.mktemp("lerobot") / "stack", quiet=True)


def _episodes(root: Path) -> list[dict]:
    out = []
    for path in list_episodes(root):
        with h5py.File(path) as f:
            out.append({"pixels": f["obs/pixels/front"][()], "agent_pos": f["obs/agent_pos"][()],
                        "environment_state": f["obs/environment_state"][()], "action": f["action"][()],
                        "task": str(f.attrs["task"]), "fps": float(f.attrs["control_hz"])})
    return out


def test_lerobot_reader_sees_our_frames(ours: Path, exported: Path) -> None:
    lr = ex.lerobot_dataset_class()("local/stack", root=exported)
    eps = _episodes(ours)
    assert lr.meta.info["codebase_version"] == "v3.0"
    assert lr.fps == eps[0]["fps"]
    assert lr.num_episodes == len(eps) and lr.num_frames == sum(len(e["action"]) for e in eps)
    i = 0
    for k, ep in enumerate(eps):
        for t in range(len(ep["action"])):
            item = lr[i]
            assert int(item["episode_index"]) == k and int(item["frame_index"]) == t
            np.testing.assert_array_equal(ex._image_hwc_uint8(item["observation.images.front"]), ep["pixels"][t])
            np.testing.assert_array_equal(item["observation.state"].numpy(), ep["agent_pos"][t])
            np.testing.assert_array_equal(item["observation.environment_state"].numpy(), ep["environment_state"][t])
            np.testing.assert_array_equal(item["action"].numpy(), ep["action"][t])
            assert item["task"] == ep["task"]
            i += 1


def test_back_to_ours_is_exact_and_loads(ours: Path, exported: Path, tmp_path: Path) -> None:
    back = ex.import_from_lerobot(exported, tmp_path / "back", quiet=True)
    for a, b in zip(_episodes(ours), _episodes(back), strict=True):
        for key in ("pixels", "agent_pos", "environment_state", "action"):
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
        assert (a["task"], a["fps"]) == (b["task"], b["fps"])
    ds = EpisodeDataset(back, window=33, load_depth=False, load_environment_state=True)
    assert ds.num_episodes == 2 and ds[0]["pixels"].shape == (33, 32, 32, 3)
    with pytest.raises(DatasetError, match="no depth"):
        EpisodeDataset(back, window=33)  # converted data has no depth


def test_ensure_converted_once(exported: Path, monkeypatch) -> None:
    first = ex.ensure_converted(exported, quiet=True)
    monkeypatch.setattr(ex, "import_from_lerobot", lambda *a, **k: pytest.fail("converted twice"))
    assert ex.ensure_converted(exported, quiet=True) == first
    assert len(list_episodes(first)) == 2


def test_errors(ours: Path, exported: Path, tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="does not exist"):
        ex.export_to_lerobot(tmp_path / "missing", tmp_path / "x", quiet=True)
    with pytest.raises(ex.ExportError, match="not an empty folder"):
        ex.export_to_lerobot(ours, exported, quiet=True)
    with pytest.raises(DatasetError, match="not a LeRobot dataset"):
        ex.import_from_lerobot(ours, tmp_path / "y", quiet=True)


def test_missing_extra_names_the_install(monkeypatch) -> None:
    import builtins

    real_import = builtins.__import__

    def no_ledataset(name, *args, **kwargs):
        if name.startswith("ledataset"):
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ledataset)
    with pytest.raises(ex.ExtraNotInstalled, match=r'pip install -e "\.\[lerobot\]"'):
        ex.lerobot_dataset_class()


def test_training_takes_a_lerobot_dataset_without_depth(exported: Path) -> None:
    from meco_policy.model.configuration_meco import MecoConfig
    from meco_policy.pipeline import run_assets
    from meco_policy.pipeline.frame_cache import CacheError

    episodes = run_assets.ensure_dataset(exported, "MecoStackCubes-v0", 2, 0, quiet=True)
    assert episodes == run_assets.episode_dir(exported) == ex.converted_folder(exported)
    assert run_assets.check_teacher_input(episodes, MecoConfig.create("tiny", "fastwam"), "front") is False
    with pytest.raises(CacheError, match="--variant fastwam"):
        run_assets.check_teacher_input(episodes, MecoConfig.create("tiny", "meco"), "front")
