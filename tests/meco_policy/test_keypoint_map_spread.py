"""benchmarks/keypoint_map_spread.py: a map's weight near its own peak is 1 for a point and the window's share
for a flat map, and the script reads a saved localiser."""

from __future__ import annotations

import numpy as np
import torch

from _benchmark_script import load_benchmark
from _policy_fixtures import write_synthetic_dataset
from meco_policy.model.configuration_meco import LocaliserConfig
from meco_policy.model.localiser import CubeLocaliser, save_localiser

spread = load_benchmark("keypoint_map_spread")


def test_a_point_holds_all_its_weight_near_its_peak_and_a_flat_map_only_the_windows_share():
    gh, gw = 10, 12
    point = torch.full((1, 1, gh, gw), -1e9)
    point[0, 0, 7, 2] = 0.0  # all weight on one cell, off the centre
    nearly_flat = torch.zeros(1, 1, gh, gw)
    nearly_flat[0, 0, 5, 6] = 1e-4  # its peak, inside the map: a full 5 x 5 window
    flat = torch.log_softmax(nearly_flat.flatten(2), -1).view(1, 1, gh, gw)
    mass = spread.mass_near_peak(torch.cat([torch.log_softmax(point.flatten(2), -1).view(1, 1, gh, gw), flat], 1), 2)
    assert mass[0, 0].item() == 1.0
    assert abs(mass[0, 1].item() - 25 / (gh * gw)) < 1e-4


def test_the_script_reads_a_saved_localiser(tmp_path, capsys):
    data = write_synthetic_dataset(tmp_path / "ds", episodes=2, length=12)
    path = tmp_path / "loc" / "localiser.safetensors"
    save_localiser(CubeLocaliser(LocaliserConfig(channels=8, keypoints=4, frame="image", cube_keypoints=True)), path)
    assert spread.main(["--localiser", str(path.parent), "--dataset", str(data), "--stride", "4"]) == 0
    out = capsys.readouterr().out
    assert "cube keypoints 0-2:" in out and "of 4" in out
    assert np.isfinite([float(v) for v in out.split("every map:")[1].split("\n")[0].split()]).all()
