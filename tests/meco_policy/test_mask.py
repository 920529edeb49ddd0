"""Mask rules cell by cell, the token expansion, and the CLI (behavioural mask tests live in test_modeling_meco)."""

import json
import subprocess
import sys

import pytest
import torch

from meco_policy.model.configuration_meco import MecoConfig
from meco_policy.model.mask import slot_mask, token_mask
from meco_policy.model.slots import build_layout

SLOTS = ["f0", "f1", "f2", "fh", "a0", "a1", "a2", "ah", "g0", "g1", "g2", "gh"]
# Expected table for read edge on, future-4D reads on ('r' cells flip with the read edge).
TABLE = {
    "f0": "#...........",
    "f1": "####....r...",
    "f2": "####....r...",
    "fh": "####....r...",
    "a0": "....#.......",
    "a1": "#...####r...",
    "a2": "#...####r...",
    "ah": "#...####r...",
    "g0": "........#...",
    "g1": "############",
    "g2": "############",
    "gh": "############",
}


@pytest.fixture(scope="module")
def layout():
    return build_layout(MecoConfig.create("tiny", "meco"))


@pytest.mark.parametrize("read_edge", [True, False])
def test_slot_mask_matches_the_table_cell_by_cell(layout, read_edge):
    assert layout.names == SLOTS
    mask = slot_mask(layout, read_edge)
    for i, q in enumerate(SLOTS):
        for j, k in enumerate(SLOTS):
            cell = TABLE[q][j]
            expected = cell == "#" or (cell == "r" and read_edge)
            assert bool(mask[i, j]) is expected, f"query {q} key {k}"


def test_future_geo_reads_option_removes_only_geo_rows_video_action_columns(layout):
    on, off = slot_mask(layout, True, True), slot_mask(layout, True, False)
    diff = (on != off).nonzero().tolist()
    assert diff and all(SLOTS[i] in ("g1", "g2", "gh") and SLOTS[j][0] in "fa" for i, j in diff)


def test_token_mask_expands_slots_to_tokens(layout):
    mask = token_mask(layout, read_edge=False)
    assert mask.shape == (layout.num_tokens, layout.num_tokens) == (161, 161)
    a1, f1, f0 = layout.slot("a1"), layout.slot("f1"), layout.slot("f0")
    assert not mask[a1.start:a1.stop, f1.start:f1.stop].any()
    assert mask[a1.start:a1.stop, f0.start:f0.stop].all()
    assert mask[f0.start:f0.stop, f0.start:f0.stop].all() and mask[f0.start:f0.stop].sum() == 16 * 16


def test_every_query_reads_at_least_itself(layout):
    # A fully masked row would make softmax produce NaN.
    assert token_mask(layout, read_edge=False).diagonal().all()


def test_cli_json_prints_slots_and_binary_mask():
    out = subprocess.run([sys.executable, "-m", "meco_policy.mask", "--variant", "meco", "--read", "off",
                          "--format", "json"], capture_output=True, text=True, check=True).stdout
    data = json.loads(out)
    assert data["slots"] == SLOTS
    expected = slot_mask(build_layout(MecoConfig.create("tiny", "meco")), False).to(torch.int64).tolist()
    assert data["mask"] == expected
    assert data["mask"][SLOTS.index("a1")][SLOTS.index("g0")] == 0


def test_cli_text_marks_read_edges_and_fastwam_has_no_geo_slots(capsys):
    from meco_policy.mask import main

    main(["--variant", "meco", "--read", "on"])
    text = capsys.readouterr().out
    assert text.splitlines()[2].split()[1:] == list(TABLE["f1"])
    main(["--variant", "fastwam", "--format", "json"])
    assert json.loads(capsys.readouterr().out)["slots"] == SLOTS[:8]


def test_cli_png_writes_the_figure(tmp_path):
    from meco_policy.mask import main

    out = tmp_path / "mask.png"
    assert main(["--variant", "meco", "--read", "on", "--format", "png", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
