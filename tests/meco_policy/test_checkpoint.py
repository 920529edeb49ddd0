"""Checkpoint folders: round trip, atomic replacement, typed errors on corruption and mismatch."""
import json

import pytest
import torch

from meco_policy.pipeline.checkpoint import (
    CheckpointCorrupt, CheckpointMismatch, CheckpointNotFound, load_checkpoint, load_weights_strict,
    prune_checkpoints, resolve_checkpoint, save_checkpoint, set_latest,
)
from meco_policy.errors import CheckpointError, MecoPolicyError


def _net():
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.ReLU(), torch.nn.Linear(4, 2))


def _save(path, net, **kw):
    return save_checkpoint(path, net.state_dict(), {"preset": "tiny"}, {"kind": "mean_std"}, **kw)


def test_round_trip_with_training_state(tmp_path):
    net = _net()
    state = {"step": 7, "rng": torch.get_rng_state(), "nested": {"a": [1, 2.5, "x"]}}
    ck = _save(tmp_path / "checkpoints" / "step_000007", net, training_state=state)
    set_latest(tmp_path, ck)
    loaded = load_checkpoint(tmp_path, load_training_state=True)
    assert loaded.path == ck
    assert loaded.config == {"preset": "tiny"}
    assert loaded.training_state["step"] == 7
    assert torch.equal(loaded.training_state["rng"], state["rng"])
    other = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.ReLU(), torch.nn.Linear(4, 2))
    load_weights_strict(other, loaded.state_dict)
    x = torch.randn(5, 3)
    assert torch.equal(other(x), net(x))


def test_overwrite_leaves_no_temp_folders(tmp_path):
    net = _net()
    _save(tmp_path / "ck", net)
    with torch.no_grad():
        net[0].weight.add_(1.0)
    _save(tmp_path / "ck", net)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck"]
    assert torch.equal(load_checkpoint(tmp_path / "ck").state_dict["0.weight"], net[0].weight)


def test_truncated_weights_raise_corrupt(tmp_path):
    ck = _save(tmp_path / "ck", _net())
    data = (ck / "model.safetensors").read_bytes()
    (ck / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointCorrupt, match="truncated"):
        load_checkpoint(ck)


def test_flipped_byte_raises_corrupt_and_is_a_package_error(tmp_path):
    ck = _save(tmp_path / "ck", _net())
    data = bytearray((ck / "config.json").read_bytes())
    data[2] ^= 0x01
    (ck / "config.json").write_bytes(bytes(data))
    with pytest.raises(CheckpointCorrupt, match="sha256") as err:
        load_checkpoint(ck)
    assert isinstance(err.value, CheckpointError) and isinstance(err.value, MecoPolicyError)


def test_missing_manifest_and_missing_path(tmp_path):
    ck = _save(tmp_path / "ck", _net())
    (ck / "manifest.json").unlink()
    with pytest.raises(CheckpointNotFound):
        load_checkpoint(ck)
    with pytest.raises(CheckpointNotFound, match="no such"):
        resolve_checkpoint(tmp_path / "nope")


def test_future_format_version_is_a_mismatch(tmp_path):
    ck = _save(tmp_path / "ck", _net())
    manifest = json.loads((ck / "manifest.json").read_text())
    manifest["format_version"] = 99
    (ck / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CheckpointMismatch, match="format_version"):
        load_checkpoint(ck)


def test_resume_needs_training_state(tmp_path):
    ck = _save(tmp_path / "ck", _net())
    with pytest.raises(CheckpointMismatch, match="cannot resume"):
        load_checkpoint(ck, load_training_state=True)


def test_strict_load_names_the_bad_keys(tmp_path):
    loaded = load_checkpoint(_save(tmp_path / "ck", _net()))
    wider = torch.nn.Sequential(torch.nn.Linear(3, 5), torch.nn.ReLU(), torch.nn.Linear(5, 2), torch.nn.Linear(2, 2))
    with pytest.raises(CheckpointMismatch) as err:
        load_weights_strict(wider, loaded.state_dict)
    msg = str(err.value)
    assert "missing 2 keys" in msg and "3.weight" in msg and "0.weight: model (5, 3)" in msg


def test_prune_keeps_newest_and_latest(tmp_path):
    net = _net()
    for step in (1, 2, 3):
        ck = _save(tmp_path / "checkpoints" / f"step_{step:06d}", net)
    set_latest(tmp_path, ck)
    prune_checkpoints(tmp_path, keep=2)
    assert sorted(p.name for p in (tmp_path / "checkpoints").glob("step_*")) == ["step_000002", "step_000003"]


def test_non_finite_weights_are_refused_on_save_and_on_load(tmp_path):
    from safetensors.torch import save_file

    from meco_policy.pipeline.checkpoint import MANIFEST_FILE, NonFiniteWeights, _sha256

    net = _net()
    with torch.no_grad():
        net[2].bias[1] = float("nan")
    with pytest.raises(NonFiniteWeights, match=r"1 of 4 weight tensors hold NaN or inf \(e.g. \['2.bias'\]\)"):
        _save(tmp_path / "checkpoints" / "step_000001", net)
    assert not (tmp_path / "checkpoints").exists() or list((tmp_path / "checkpoints").iterdir()) == []
    # A checkpoint whose weights were written NaN by something else (or an older version): intact files,
    # valid manifest, but the weights are unusable.
    ck = _save(tmp_path / "ck", _net())
    bad = {k: v.clone() for k, v in _net().state_dict().items()}
    bad["0.weight"][0, 0] = float("inf")
    save_file(bad, str(ck / "model.safetensors"), metadata={"format_version": "1"})
    manifest = json.loads((ck / MANIFEST_FILE).read_text())
    manifest["files"]["model.safetensors"] = {"sha256": _sha256(ck / "model.safetensors"),
                                             "bytes": (ck / "model.safetensors").stat().st_size}
    (ck / MANIFEST_FILE).write_text(json.dumps(manifest))
    with pytest.raises(NonFiniteWeights, match="model.safetensors: 1 of 4 .*diverged") as err:
        load_checkpoint(ck)
    assert isinstance(err.value, CheckpointCorrupt)
