"""CubeMemory: a resting cube's estimates are averaged, a grasped cube rides with the tcp, an approached or moved
cube passes through; with `anchor_grasp` a carried cube sits on the tcp's approach axis and a released one stays
where the tcp left it until it is read far away."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from meco_policy.errors import ShapeError
from meco_policy.model.state_targets import WORKSPACE_CENTER_M, WORKSPACE_SCALE_M
from meco_policy.pipeline.object_memory import LOST_FRAMES, LOST_M, CubeMemory
from meco_envs.expert import topdown_pose

CUBES = np.array([[[0.25, -0.05, 0.022], [0.30, 0.05, 0.022], [0.35, 0.0, 0.022]]])
OPEN, CLOSED = 0.079, 0.042
WIDE, SHUT = np.array([0.079]), np.array([0.032])  # gripper commands: open, closed on a 44 mm cube


def _features(positions_m: np.ndarray, yaw: float = 0.0) -> torch.Tensor:
    """(B, 3, 3) positions (m) -> (B, 15) features."""
    f = np.zeros((len(positions_m), 3, 5), dtype=np.float32)
    f[..., :3] = (positions_m - np.asarray(WORKSPACE_CENTER_M)) / np.asarray(WORKSPACE_SCALE_M)
    f[..., 3], f[..., 4] = np.sin(4 * yaw), np.cos(4 * yaw)
    return torch.from_numpy(f.reshape(len(positions_m), 15))


def _positions(features: torch.Tensor) -> np.ndarray:
    f = features.numpy().reshape(-1, 3, 5)[..., :3]
    return f * np.asarray(WORKSPACE_SCALE_M) + np.asarray(WORKSPACE_CENTER_M)


class _Arm:
    """A tcp pose the test moves: translation, heading about z; agent_pos carries the gripper width."""

    def __init__(self, xyz) -> None:
        self.xyz, self.heading = np.asarray(xyz, dtype=float), 0.0

    def pose(self, q: np.ndarray) -> np.ndarray:
        c, s = np.cos(self.heading), np.sin(self.heading)
        pose = np.eye(4)
        pose[:2, :2] = [[c, -s], [s, c]]
        pose[:3, 3] = self.xyz
        return pose


class _TopDownArm:
    """The expert's top-down tcp: x (the approach axis) straight down, the fingers (y) at `heading`."""

    def __init__(self, xyz) -> None:
        self.xyz, self.heading = np.asarray(xyz, dtype=float), 0.3

    def pose(self, q: np.ndarray) -> np.ndarray:
        return topdown_pose(self.xyz, self.heading)


def _q(width: float) -> np.ndarray:
    return np.r_[np.zeros(6), width][None]


def test_resting_cubes_converge_to_the_mean_of_noisy_estimates():
    arm, rng = _Arm([0.3, 0.0, 0.4]), np.random.default_rng(0)
    memory = CubeMemory(arm.pose)
    for _ in range(40):
        out = memory(_features(CUBES + rng.normal(0, 0.002, CUBES.shape)), _q(OPEN))
    single = np.abs(rng.normal(0, 0.002, 10000)).mean()
    assert np.abs(_positions(out) - CUBES).mean() < single / 3


def test_a_cube_that_moves_is_passed_through_and_the_others_keep_their_mean():
    memory = CubeMemory(_Arm([0.3, 0.0, 0.4]).pose)
    memory(_features(CUBES), _q(OPEN))
    moved = CUBES.copy()
    moved[0, 1] += [0.0, 0.0, 0.03]  # cube 1 lifted 3 cm
    moved[0, 2] += [0.001, 0.0, 0.0]  # cube 2: a 1 mm wobble of the estimate
    out = _positions(memory(_features(moved), _q(OPEN)))
    np.testing.assert_allclose(out[0, 1], moved[0, 1], atol=1e-6)
    np.testing.assert_allclose(out[0, 2], CUBES[0, 2] + [0.0005, 0.0, 0.0], atol=1e-6)


def test_an_approached_cube_passes_through_and_keeps_its_mean():
    arm = _Arm(CUBES[0, 0] + [0.0, 0.0, 0.01])  # the open gripper around cube 0
    memory = CubeMemory(arm.pose)
    memory(_features(CUBES), _q(OPEN))
    shifted = CUBES.copy()
    shifted[0, 0] += [0.004, 0.0, 0.0]
    out = _positions(memory(_features(shifted), _q(OPEN)))
    np.testing.assert_allclose(out[0, 0], shifted[0, 0], atol=1e-6)


def test_a_grasped_cube_rides_with_the_tcp_until_the_gripper_opens():
    arm = _Arm([0.3, 0.0, 0.4])
    memory = CubeMemory(arm.pose, follow_grasp=True)
    for _ in range(5):
        memory(_features(CUBES), _q(OPEN))  # cube 0's mean: its true position
    arm.xyz = CUBES[0, 0] + [0.0, 0.0, 0.01]
    memory(_features(CUBES), _q(CLOSED))  # closes on cube 0
    arm.xyz = arm.xyz + [0.05, 0.02, 0.10]  # lifts and carries it; the localiser now reads it 9 mm off
    arm.heading = 0.1
    carried = CUBES.copy()
    carried[0, 0] += [0.05, 0.02, 0.10]
    read = carried.copy()
    read[0, 0] += [0.009, 0.0, 0.0]
    out = memory(_features(read), _q(CLOSED))
    np.testing.assert_allclose(_positions(out)[0, 0], carried[0, 0], atol=1e-6)  # the tcp's motion, not the reading
    yaw = np.arctan2(out.numpy()[0, 3], out.numpy()[0, 4]) / 4
    assert yaw == pytest.approx(0.1, abs=1e-6)  # turned with the tcp
    np.testing.assert_allclose(_positions(out)[0, 1:], CUBES[0, 1:], atol=1e-6)  # the others: their means
    out = memory(_features(read), _q(OPEN))  # released: back to what the localiser reads
    np.testing.assert_allclose(_positions(out)[0, 0], read[0, 0], atol=1e-6)


def test_closing_far_from_every_cube_grasps_nothing():
    arm = _Arm([0.3, 0.2, 0.1])
    memory = CubeMemory(arm.pose, follow_grasp=True)
    memory(_features(CUBES), _q(OPEN))
    moved = CUBES.copy()
    moved[0, 0] += [0.0, 0.0, 0.05]
    out = memory(_features(moved), _q(CLOSED))
    np.testing.assert_allclose(_positions(out)[0, 0], moved[0, 0], atol=1e-6)


def test_reset_forgets_and_a_bad_shape_is_a_shape_error():
    memory = CubeMemory(_Arm([0.3, 0.0, 0.4]).pose)
    memory(_features(CUBES), _q(OPEN))
    memory.reset()
    other = CUBES + 0.003
    np.testing.assert_allclose(_positions(memory(_features(other), _q(OPEN))), other, atol=1e-6)
    with pytest.raises(ShapeError):
        memory(torch.zeros(1, 14), _q(OPEN))
    with pytest.raises(ShapeError):
        memory(_features(CUBES), np.zeros((2, 7)))


def test_without_grasp_following_a_grasped_cube_is_read_as_seen():
    arm = _Arm(CUBES[0, 0] + [0.0, 0.0, 0.01])
    memory = CubeMemory(arm.pose)  # the default: no grasp following
    memory(_features(CUBES), _q(OPEN))
    memory(_features(CUBES), _q(CLOSED))
    arm.xyz = arm.xyz + [0.05, 0.02, 0.10]
    read = CUBES.copy()
    read[0, 0] += [0.059, 0.02, 0.10]
    np.testing.assert_allclose(_positions(memory(_features(read), _q(CLOSED)))[0, 0], read[0, 0], atol=1e-6)


def _yaw(features: torch.Tensor, cube: int) -> float:
    f = features.numpy().reshape(-1, 3, 5)[0, cube]
    return float(np.arctan2(f[3], f[4]) / 4)


def test_a_top_down_grasp_turns_the_carried_cube_with_the_fingers():
    arm = _TopDownArm(CUBES[0, 0] + [0.0, 0.0, 0.01])
    memory = CubeMemory(arm.pose, follow_grasp=True)
    memory(_features(CUBES, yaw=0.05), _q(OPEN))
    memory(_features(CUBES, yaw=0.05), _q(CLOSED))
    arm.heading += 0.1  # the approach axis stays vertical: the turn is seen in the finger axis only
    out = memory(_features(CUBES, yaw=0.05), _q(CLOSED))
    assert _yaw(out, 0) == pytest.approx(0.15, abs=1e-6)


def test_an_anchored_grasp_drops_the_lateral_error_read_at_the_grasp():
    tcp = CUBES[0, 0] + [0.0, 0.0, 0.0103]  # the demonstrations' grasp: the cube 10.3 mm down the approach axis
    arm = _TopDownArm(tcp)
    memory = CubeMemory(arm.pose, anchor_grasp=True)
    read = CUBES.copy()
    read[0, 0] += [0.008, -0.005, 0.003]  # read 9 mm off sideways and 3 mm high
    memory(_features(read), _q(OPEN), WIDE)
    memory(_features(read), _q(CLOSED), SHUT)
    memory(_features(read), _q(CLOSED), SHUT)  # the fingers stopped short of the command: the grasp starts
    arm.xyz = tcp + [0.05, 0.02, 0.10]
    out = _positions(memory(_features(read + 0.02), _q(CLOSED), SHUT))[0, 0]
    np.testing.assert_allclose(out[:2], arm.xyz[:2], atol=1e-9)  # on the tcp's axis: x, y of the tcp
    assert out[2] == pytest.approx(arm.xyz[2] - 0.0103 + 0.003, abs=1e-9)  # the depth as read at the grasp
    other = _TopDownArm(tcp)
    follow = CubeMemory(other.pose, follow_grasp=True)  # the reading's offset: its lateral error rides along
    follow(_features(read), _q(OPEN), WIDE)
    follow(_features(read), _q(CLOSED), SHUT)
    follow(_features(read), _q(CLOSED), SHUT)
    other.xyz = arm.xyz
    assert np.linalg.norm(_positions(follow(_features(read), _q(CLOSED), SHUT))[0, 0, :2] - arm.xyz[:2]) > 0.009


def test_a_released_cube_stays_where_the_tcp_left_it_until_read_far_away():
    tcp = CUBES[0, 0] + [0.0, 0.0, 0.0103]
    arm = _TopDownArm(tcp)
    memory = CubeMemory(arm.pose, anchor_grasp=True)
    memory(_features(CUBES), _q(OPEN), WIDE)
    memory(_features(CUBES), _q(CLOSED), SHUT)
    memory(_features(CUBES), _q(CLOSED), SHUT)
    arm.xyz = CUBES[0, 2] + [0.0, 0.0, 0.05 + 0.0103]  # put on cube 2
    placed = arm.xyz - [0.0, 0.0, 0.0103]
    memory(_features(CUBES), _q(CLOSED), SHUT)
    memory(_features(CUBES), _q(CLOSED), WIDE)  # commanded open: let go
    arm.xyz = arm.xyz + [0.0, 0.0, 0.08]  # and retreat
    read = CUBES.copy()
    read[0, 0] = placed + [0.015, 0.0, 0.0]  # a cube on a cube: read 15 mm off
    for _ in range(LOST_FRAMES + 2):
        np.testing.assert_allclose(_positions(memory(_features(read), _q(OPEN), WIDE))[0, 0], placed, atol=1e-9)
    fell = read.copy()
    fell[0, 0] = placed + [LOST_M, 0.0, -0.04]  # it fell off
    for k in range(LOST_FRAMES):
        out = _positions(memory(_features(fell), _q(OPEN), WIDE))[0, 0]
        np.testing.assert_allclose(out, fell[0, 0] if k == LOST_FRAMES - 1 else placed, atol=1e-9)


def test_anchor_grasp_without_the_cube_memory_is_a_config_error():
    from meco_policy.errors import ConfigError
    from meco_policy.pipeline.configuration_policy import PolicyConfig

    with pytest.raises(ConfigError, match="anchor_grasp"):
        PolicyConfig(anchor_grasp=True)


def test_a_grasp_needs_the_fingers_stopped_short_of_their_command():
    arm = _TopDownArm(CUBES[0, 0] + [0.0, 0.0, 0.0103])
    memory = CubeMemory(arm.pose, anchor_grasp=True)
    memory(_features(CUBES), _q(OPEN), WIDE)
    read = CUBES.copy()
    read[0, 0] += [0.012, 0.0, 0.0]  # a grasped cube would sit on the tcp's axis instead, 12 mm from this reading
    for width in (0.066, 0.058, 0.050, 0.042):  # still closing: not stopped
        np.testing.assert_allclose(_positions(memory(_features(read), _q(width), SHUT))[0, 0], read[0, 0], atol=1e-6)
    half_open = CubeMemory(arm.pose, anchor_grasp=True)  # at its command (a small cube's open width): no grasp
    for _ in range(3):
        out = half_open(_features(read), _q(0.065), np.array([0.065]))
    np.testing.assert_allclose(_positions(out)[0, 0], read[0, 0], atol=1e-6)
    settled = _positions(memory(_features(read), _q(0.042), SHUT))[0, 0]  # stopped short: now it is grasped
    np.testing.assert_allclose(settled[:2], arm.xyz[:2], atol=1e-9)
    with pytest.raises(ShapeError):
        memory(_features(read), _q(0.042), np.array([0.03, 0.03]))


def test_without_the_command_a_width_in_the_gripping_range_is_a_grasp():
    arm = _TopDownArm(CUBES[0, 0] + [0.0, 0.0, 0.0103])
    memory = CubeMemory(arm.pose, anchor_grasp=True)
    memory(_features(CUBES), _q(OPEN))
    memory(_features(CUBES), _q(CLOSED))
    arm.xyz = arm.xyz + [0.0, 0.0, 0.1]
    np.testing.assert_allclose(_positions(memory(_features(CUBES), _q(CLOSED)))[0, 0, :2], arm.xyz[:2], atol=1e-9)
