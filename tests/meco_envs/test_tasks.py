"""Success, progress and correction rules on hand-made cube states."""
from __future__ import annotations

import numpy as np
import pytest

from meco_envs.errors import MecoEnvError
from meco_envs.tasks import (
    SORT_CUBES, SORT_GAP_MAX_M, SORT_X_TOL_M, STACK_CUBES, START_CLEARANCE_M, SUCCESS_HOLD_S,
    DEFAULT_STACK_ORDER, SLOT_CLEARANCE_M, START_YAW_SPREAD_RAD, STACK_INSTRUCTION, CubeState, TaskTracker,
    check_sort, check_stack, parse_stack_instruction, reach_bearing, sample_stack_order, sample_start_poses,
    sort_slots_xy, stack_instruction,
)

H_STACK = np.asarray(STACK_CUBES.half_sizes_m)
H_SORT = np.asarray(SORT_CUBES.half_sizes_m)


def state(pos, half, touched=(False,) * 3, held=(False,) * 3, speed=0.0) -> CubeState:
    return CubeState(np.asarray(pos, float), np.asarray(half, float), np.array(touched),
                     np.array(held), np.full(3, speed))


def tower(dx=0.0, dz=0.0) -> list:
    h = H_STACK[0]
    return [[0.3, 0.0, h], [0.3 + dx, 0.0, 3 * h + dz], [0.3, 0.0, 5 * h + 2 * dz]]


def test_stack_goal_and_subgoals() -> None:
    assert check_stack(state(tower(), H_STACK)).goal
    # The order of cubes in the tower does not matter.
    assert check_stack(state(list(reversed(tower())), H_STACK)).goal
    # Gripper still on the top cube: not the goal, but the lower pair counts.
    touching = check_stack(state(tower(), H_STACK, touched=(False, False, True)))
    assert not touching.goal and touching.subgoals == 1
    # Moving cubes are not at rest.
    assert not check_stack(state(tower(), H_STACK, speed=0.1)).goal
    apart = [[0.3, -0.1, H_STACK[0]], [0.3, 0.0, H_STACK[0]], [0.3, 0.1, H_STACK[0]]]
    assert check_stack(state(apart, H_STACK)) == (0, False)
    pair = [[0.3, 0.0, H_STACK[0]], [0.3, 0.0, 3 * H_STACK[0]], [0.3, 0.1, H_STACK[0]]]
    assert check_stack(state(pair, H_STACK)) == (1, False)


@pytest.mark.parametrize("dx, ok", [(0.4 * H_STACK[0], True), (0.6 * H_STACK[0], False)])
def test_stack_offset_tolerance(dx: float, ok: bool) -> None:
    assert check_stack(state(tower(dx=dx), H_STACK)).goal is ok


@pytest.mark.parametrize("dz, ok", [(-0.006, True), (0.006, True), (0.012, False)])
def test_stack_height_tolerance(dz: float, ok: bool) -> None:
    assert check_stack(state(tower(dz=dz), H_STACK)).goal is ok


def line(gap=0.02, dx=(0.0, 0.0, 0.0), order=(0, 1, 2)) -> list:
    """Cubes in a +y line; `order` lists cube indices from -y to +y."""
    pos = np.zeros((3, 3))
    y = 0.0
    for k, c in enumerate(order):
        if k:
            y += H_SORT[order[k - 1]] + gap + H_SORT[c]
        pos[c] = [0.3 + dx[c], y, H_SORT[c]]
    return pos.tolist()


def test_sort_goal_direction_and_tolerances() -> None:
    assert check_sort(state(line(), H_SORT)).goal
    # Largest on the -y side: wrong direction, no pair lined up.
    assert check_sort(state(line(order=(2, 1, 0)), H_SORT)) == (0, False)
    # One cube out of x tolerance breaks both of its pairs; the other pair stays.
    assert check_sort(state(line(dx=(0, 0, 1.5 * SORT_X_TOL_M)), H_SORT)) == (1, False)
    assert check_sort(state(line(dx=(0, 0, 0.8 * SORT_X_TOL_M)), H_SORT)).goal
    assert not check_sort(state(line(gap=SORT_GAP_MAX_M + 0.005), H_SORT)).goal
    assert check_sort(state(line(gap=SORT_GAP_MAX_M - 0.005), H_SORT)).goal
    lifted = line()
    lifted[1][2] += 0.03
    assert not check_sort(state(lifted, H_SORT)).goal


def test_tracker_needs_hold_time_and_latches() -> None:
    tr = TaskTracker("stack")
    good = state(tower(), H_STACK)
    dt = 0.1
    steps_needed = int(round(SUCCESS_HOLD_S / dt))
    for k in range(steps_needed):
        m = tr.update(good, k * dt)
        assert not m.is_success and m.progress == 0.5
    m = tr.update(good, steps_needed * dt)
    assert m.is_success and m.progress == 1.0
    assert m.completion_time == pytest.approx(steps_needed * dt)
    assert tr.update(state(tower(dx=0.05), H_STACK), 10.0).is_success  # latched


def test_tracker_resets_hold_when_goal_breaks() -> None:
    tr = TaskTracker("stack")
    good, bad = state(tower(), H_STACK), state(tower(), H_STACK, touched=(True, False, False))
    for k in range(4):
        tr.update(good, 0.1 * k)
    tr.update(bad, 0.4)
    for k in range(5, 10):
        assert not tr.update(good, 0.1 * k).is_success
    assert tr.update(good, 1.0).is_success


@pytest.mark.parametrize("task, corrections", [("stack", 1), ("sort", 0)])
def test_grasp_counting_and_corrections(task: str, corrections: int) -> None:
    tr = TaskTracker(task)
    pos = line(gap=0.2)
    free = state(pos, H_SORT)
    held0 = state(pos, H_SORT, touched=(True, False, False), held=(True, False, False))
    seq = [held0, held0, free, held0,  # a one-step flicker is the same grasp
           free, free, free, held0,    # a real re-grasp
           free, free, free, state(pos, H_SORT, held=(False, True, False), touched=(False, True, False))]
    for k, s in enumerate(seq):
        m = tr.update(s, 0.1 * k)
    # CR counts grasps beyond the plan's: two for stack, three for sort.
    assert m.grasps == 3 and m.corrections == corrections


def test_sampler_clearance_and_determinism() -> None:
    for task, half in (("stack", H_STACK), ("sort", H_SORT)):
        a, yaw_a = sample_start_poses(task, np.random.default_rng(3))
        b, yaw_b = sample_start_poses(task, np.random.default_rng(3))
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(yaw_a, yaw_b)
        np.testing.assert_allclose(a[:, 2], half)
        for seed in range(30):
            pos, _ = sample_start_poses(task, np.random.default_rng(seed))
            for i in range(3):
                for j in range(i + 1, 3):
                    gap = np.linalg.norm(pos[i, :2] - pos[j, :2]) - np.sqrt(2) * (half[i] + half[j])
                    assert gap >= START_CLEARANCE_M - 1e-12
                    if task == "sort":  # no pair starts x-aligned, so two grasps are needed
                        assert abs(pos[i, 0] - pos[j, 0]) > SORT_X_TOL_M
            assert check_sort(state(pos, half)).subgoals == 0 if task == "sort" else True


def test_unknown_task() -> None:
    with pytest.raises(MecoEnvError, match="task must be one of"):
        TaskTracker("juggle")


def test_instruction_names_the_roles() -> None:
    assert STACK_INSTRUCTION == "Stack the red cube on the green cube, then the blue cube on the red cube."
    assert parse_stack_instruction(STACK_INSTRUCTION) == DEFAULT_STACK_ORDER
    rng = np.random.default_rng(0)
    orders = {sample_stack_order(rng) for _ in range(200)}
    assert len(orders) == 6  # every permutation occurs
    for order in orders:
        text = stack_instruction(order)
        assert parse_stack_instruction(text) == order
        bottom, middle, top = ("red", "green", "blue")[order[0]], ("red", "green", "blue")[order[1]], \
            ("red", "green", "blue")[order[2]]
        assert text == f"Stack the {middle} cube on the {bottom} cube, then the {top} cube on the {middle} cube."
    with pytest.raises(MecoEnvError, match="permutation"):
        stack_instruction((0, 0, 1))
    with pytest.raises(MecoEnvError, match="not a stack instruction"):
        parse_stack_instruction("Stack the three sponge cubes vertically.")


def test_start_yaw_stays_clear_of_the_face_tie() -> None:
    for task in ("stack", "sort"):
        for seed in range(50):
            pos, yaw = sample_start_poses(task, np.random.default_rng(seed))
            rel = yaw - reach_bearing(pos[:, :2])
            assert np.all(np.abs(rel) <= START_YAW_SPREAD_RAD)
            assert np.all(np.abs(rel) < np.pi / 4 - 0.25)  # margin to the grasp-face tie


def test_sort_slots_line_up_by_size_and_starts_keep_clear() -> None:
    slots = sort_slots_xy(H_SORT)
    placed = np.column_stack([slots, H_SORT])
    assert check_sort(state(placed, H_SORT)).goal  # cubes in their slots solve the task
    for seed in range(50):
        pos, _ = sample_start_poses("sort", np.random.default_rng(seed))
        for i in range(3):
            for j in range(3):
                gap = np.linalg.norm(pos[i, :2] - slots[j]) - np.sqrt(2) * (H_SORT[i] + H_SORT[j])
                assert gap >= SLOT_CLEARANCE_M - 1e-12
