"""Task definitions: instructions, cube sets, start-state samplers and success logic.

Everything here is pure numpy on cube positions (world frame, metres), so the
rules are testable without physics. The env feeds a `CubeState` per control
step into a `TaskTracker`, which turns it into the paper's metrics:

* SR ``is_success``: the goal configuration held continuously for
  `SUCCESS_HOLD_S` with the gripper off every cube and all cubes still.
* PR ``progress``: fraction of sub-goals reached (0, 0.5, 1), never decreasing.
* CR ``corrections``: grasps beyond the plan's (`PLAN_GRASPS`: two for stack,
  three for sort); a drop or a failed grasp always costs an extra grasp.
* CT ``completion_time``: sim seconds from reset to success, or None.

Stack goal: one vertical tower of the three cubes, each cube resting on the
one below (centre height within `Z_TOL_M` of touching, centre offset within
`STACK_XY_TOL_FRAC` of the lower cube's half side), the bottom cube on the
table. Sub-goal 0.5: any cube resting on another with the gripper off it.

Sort goal: the three cubes on the table in one line along the world +y axis,
ordered by increasing size (smallest at the most negative y: left to right in
the front camera image). Neighbours count as lined up when their centres
differ by at most `SORT_X_TOL_M` in x, they are in size order along +y, and the
free gap between their faces lies in [`SORT_GAP_MIN_M`, `SORT_GAP_MAX_M`].
Sub-goal 0.5: one of the two neighbour pairs lined up.

Plans (what the experts do, chosen so that they follow from the instruction and
the image and change continuously with the layout; see README "Learnable tasks"):

* stack: the instruction names the roles ("Stack the red cube on the green
  cube, then the blue cube on the red cube."). Clean ids use
  `DEFAULT_STACK_ORDER`; randomized ids draw the order per episode. The success
  rule accepts any tower.
* sort: three fixed slots along +y at `SORT_SLOT_X_M`, assigned by size and
  marked on the table; starts keep clear of them.
* yaw: start yaws lie within `START_YAW_SPREAD_RAD` of the reach bearing, so the
  grasp face never switches inside the start distribution.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from itertools import permutations
from typing import NamedTuple

import numpy as np

from meco_envs.errors import MecoEnvError

CUBE_COLOURS = ("red", "green", "blue")
"""Colour name of cube 0, 1, 2 in the clean scene (randomized scenes keep each cube's hue)."""
DEFAULT_STACK_ORDER = (1, 0, 2)
"""Stack roles of the clean ids, bottom to top: green on the table, red on it, blue on top."""
SORT_INSTRUCTION = "Sort the three cubes into a line by size."

SUCCESS_HOLD_S = 0.5
"""The goal must hold this long (s) before it counts as success."""
Z_TOL_M = 0.008
"""Tolerance (m) on a resting cube's centre height (soft cubes compress)."""
STACK_XY_TOL_FRAC = 0.5
"""Max horizontal offset of a stacked cube, as a fraction of the lower cube's half side."""
SORT_X_TOL_M = 0.02
"""Max x offset (m) between neighbours of the sorted line."""
SORT_GAP_MIN_M = -0.002
"""Smallest free gap (m) between neighbouring faces (slightly negative: contact)."""
SORT_GAP_MAX_M = 0.05
"""Largest free gap (m) between neighbouring faces."""
STILL_SPEED_M_S = 0.03
"""Cubes moving faster than this (m/s) are not at rest."""
REGRASP_GAP_STEPS = 3
"""A cube must be out of the fingers this many control steps before a new grasp counts."""
PLAN_GRASPS = {"stack": 2, "sort": 3}
"""Grasps of each task's plan: CR counts the grasps beyond it (corrections).

Stack needs two (the bottom cube stays). Sort fills three fixed slots that every
start keeps clear of, so its plan moves all three cubes."""

WORKSPACE_X_M = (0.20, 0.38)
"""Range (m) of stack cube start centres along x (forward from the arm base)."""
SORT_WORKSPACE_X_M = (0.17, 0.30)
"""Range (m) of sort cube start centres along x: the near part of the table, the slots lie beyond."""
WORKSPACE_Y_M = (-0.16, 0.16)
"""Range (m) of cube start centres along y."""
START_CLEARANCE_M = 0.05
"""Least free distance (m) between start cube footprints, room for a finger."""
SLOT_CLEARANCE_M = 0.03
"""Least free distance (m) between a sort cube's start footprint and any slot footprint."""
START_YAW_SPREAD_RAD = 0.5
"""Start yaw of a cube relative to its reach bearing is drawn in [-spread, spread].

Grasp faces are chosen among yaw + k*pi/2; keeping the relative yaw 0.29 rad away
from the +-pi/4 tie means the chosen face, and so the wrist target, never jumps
as the layout changes inside the start distribution."""
SORT_SLOT_X_M = 0.37
"""x (m) of the sort line: three fixed slots on the far side of the workspace, marked on the table."""
SORT_SLOT_GAP_M = 0.02
"""Free gap (m) between neighbouring slots (inside [`SORT_GAP_MIN_M`, `SORT_GAP_MAX_M`])."""


@dataclass(frozen=True)
class CubeSet:
    """Physical description of a task's three cubes.

    Attributes:
        half_sizes_m: Half side length of each cube (m), shape (3,).
        masses_kg: Mass of each cube (kg), shape (3,).
        solref: MuJoCo contact solref of the cubes (time constant s, damping ratio).
        names: Body names of the cubes in the scene.
    """

    half_sizes_m: tuple[float, float, float]
    masses_kg: tuple[float, float, float]
    solref: tuple[float, float]
    names: tuple[str, str, str] = ("cube_0", "cube_1", "cube_2")


# Sponge cubes: 4.4 cm, 25 g, a longer contact time constant than the MuJoCo
# default (0.02 s) so they yield a little under the fingers and under each other.
STACK_CUBES = CubeSet(
    half_sizes_m=(0.022, 0.022, 0.022), masses_kg=(0.025, 0.025, 0.025), solref=(0.03, 1.0)
)
# Wooden cubes of 3, 4 and 5 cm (about 600 kg/m^3), stiff default contacts.
SORT_CUBES = CubeSet(
    half_sizes_m=(0.015, 0.020, 0.025), masses_kg=(0.016, 0.038, 0.075), solref=(0.02, 1.0)
)


class CubeState(NamedTuple):
    """What the success rules see of the cubes at one instant.

    Attributes:
        positions_m: Cube centres in the world frame (m), shape (3, 3).
        half_sizes_m: Half side lengths (m), shape (3,).
        touched: Whether any gripper finger touches each cube, shape (3,) bool.
        held: Whether both fingers touch each cube, shape (3,) bool.
        speeds_m_s: Linear speed of each cube (m/s), shape (3,).
    """

    positions_m: np.ndarray
    half_sizes_m: np.ndarray
    touched: np.ndarray
    held: np.ndarray
    speeds_m_s: np.ndarray


class GoalCheck(NamedTuple):
    """Instantaneous goal evaluation.

    Attributes:
        subgoals: Number of sub-goals currently met (0, 1 or 2).
        goal: Whether the full goal configuration is met (released, at rest).
    """

    subgoals: int
    goal: bool


class TaskMetrics(NamedTuple):
    """The paper's metrics after the latest update.

    Attributes:
        is_success: SR, latched once reached.
        progress: PR in {0, 0.5, 1}, the running maximum.
        corrections: CR, grasps beyond the task's `PLAN_GRASPS`.
        completion_time: CT, sim seconds from reset to success, or None.
        grasps: Number of grasps so far.
    """

    is_success: bool
    progress: float
    corrections: int
    completion_time: float | None
    grasps: int


def resting_matrix(state: CubeState) -> list[list[bool]]:
    """Nested lists (3 x 3): entry [i][j] tells whether cube i rests on cube j (geometry only).

    Plain Python on purpose: for three cubes it is several times faster than
    numpy broadcasting, and it runs on every env step.
    """
    p, h = state.positions_m.tolist(), state.half_sizes_m.tolist()
    n = len(h)
    rest = [[False] * n for _ in range(n)]
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            dz = p[i][2] - p[j][2]
            dxy = math.hypot(p[i][0] - p[j][0], p[i][1] - p[j][1])
            rest[i][j] = abs(dz - (h[i] + h[j])) <= Z_TOL_M and dxy <= STACK_XY_TOL_FRAC * h[j]
    return rest


def resting_on(upper: int, lower: int, state: CubeState) -> bool:
    """Whether cube `upper` rests on cube `lower` (geometry only)."""
    return resting_matrix(state)[upper][lower]


def on_table(i: int, state: CubeState) -> bool:
    """Whether cube `i` rests on the table top (z = 0)."""
    return abs(float(state.positions_m[i, 2]) - float(state.half_sizes_m[i])) <= Z_TOL_M


def _released_and_still(state: CubeState) -> bool:
    return not state.touched.any() and bool((state.speeds_m_s <= STILL_SPEED_M_S).all())


def check_stack(state: CubeState) -> GoalCheck:
    """Evaluate the stack goal: sub-goal = a released cube resting on another."""
    rest = resting_matrix(state)
    table = [on_table(i, state) for i in range(3)]
    tower = any(table[a] and rest[b][a] and rest[c][b] for a, b, c in permutations(range(3)))
    touched = state.touched.tolist()
    pair = any(rest[i][j] and not touched[i] for i, j in permutations(range(3), 2))
    released = _released_and_still(state)
    subgoals = 2 if (tower and released) else int(pair)
    return GoalCheck(subgoals=subgoals, goal=tower and released)


def sort_pair_ok(small: int, large: int, state: CubeState) -> bool:
    """Whether neighbours `small` (-y side) and `large` (+y side) are lined up."""
    p_s, p_l = state.positions_m[small], state.positions_m[large]
    gap = (p_l[1] - p_s[1]) - (state.half_sizes_m[small] + state.half_sizes_m[large])
    return (
        on_table(small, state)
        and on_table(large, state)
        and abs(p_l[0] - p_s[0]) <= SORT_X_TOL_M
        and SORT_GAP_MIN_M <= gap <= SORT_GAP_MAX_M
    )


def check_sort(state: CubeState) -> GoalCheck:
    """Evaluate the sort goal: sub-goal = one released neighbour pair lined up."""
    s, m, l = (int(k) for k in np.argsort(state.half_sizes_m))
    pairs = [sort_pair_ok(s, m, state), sort_pair_ok(m, l, state)]
    released = _released_and_still(state)
    goal = all(pairs) and released
    n_ok = sum(
        ok and not (state.touched[a] or state.touched[b])
        for ok, (a, b) in zip(pairs, ((s, m), (m, l)))
    )
    return GoalCheck(subgoals=2 if goal else min(n_ok, 1), goal=goal)


def stack_instruction(order: tuple[int, int, int] | list[int]) -> str:
    """Instruction naming the stack roles; `order` lists cube indices bottom to top.

    >>> stack_instruction((1, 0, 2))
    'Stack the red cube on the green cube, then the blue cube on the red cube.'
    """
    bottom, middle, top = (CUBE_COLOURS[int(k)] for k in validate_stack_order(order))
    return f"Stack the {middle} cube on the {bottom} cube, then the {top} cube on the {middle} cube."


def validate_stack_order(order: tuple[int, int, int] | list[int]) -> tuple[int, int, int]:
    """`order` as a tuple if it is a permutation of (0, 1, 2), else `MecoEnvError`."""
    out = tuple(int(k) for k in order)
    if sorted(out) != [0, 1, 2]:
        raise MecoEnvError(f"stack order must be a permutation of (0, 1, 2), got {order!r}")
    return out  # type: ignore[return-value]


_STACK_RE = re.compile(r"stack the (\w+) cube on the (\w+) cube, then the (\w+) cube on the (\w+) cube")


def parse_stack_instruction(text: str) -> tuple[int, int, int]:
    """Stack order (bottom to top) named by an instruction of `stack_instruction`.

    Raises:
        MecoEnvError: If `text` does not name three distinct cube colours in that form.
    """
    m = _STACK_RE.search(text.lower())
    colours = {c: k for k, c in enumerate(CUBE_COLOURS)}
    if m is None or m.group(1) != m.group(4) or not all(g in colours for g in m.groups()):
        raise MecoEnvError(f"not a stack instruction naming cube roles: {text!r}")
    middle, bottom, top = (colours[m.group(i)] for i in (1, 2, 3))
    return validate_stack_order((bottom, middle, top))


def sample_stack_order(rng: np.random.Generator) -> tuple[int, int, int]:
    """A uniformly random stack order (bottom to top), for the randomized ids."""
    return tuple(int(k) for k in rng.permutation(3))  # type: ignore[return-value]


def sort_slots_xy(half_sizes_m: np.ndarray | None = None) -> np.ndarray:
    """Centres (3, 2) in m of the sort slots, by cube index: one line along +y at `SORT_SLOT_X_M`.

    Cubes are assigned by size (smallest at the most negative y), neighbours
    `SORT_SLOT_GAP_M` apart, the line centred on y = 0.
    """
    half = np.asarray(SORT_CUBES.half_sizes_m if half_sizes_m is None else half_sizes_m, dtype=float)
    order = np.argsort(half)
    y = np.zeros(3)
    for a, b in zip(order, order[1:]):
        y[b] = y[a] + half[a] + SORT_SLOT_GAP_M + half[b]
    y -= 0.5 * (y[order[0]] - half[order[0]] + y[order[-1]] + half[order[-1]])
    return np.column_stack([np.full(3, SORT_SLOT_X_M), y])


GOAL_CHECKS = {"stack": check_stack, "sort": check_sort}
STACK_INSTRUCTION = stack_instruction(DEFAULT_STACK_ORDER)
INSTRUCTIONS = {"stack": STACK_INSTRUCTION, "sort": SORT_INSTRUCTION}
"""Instruction of the clean ids (randomized stack episodes name their own order)."""
CUBE_SETS = {"stack": STACK_CUBES, "sort": SORT_CUBES}


def task_names() -> tuple[str, ...]:
    """Names of the tasks this module defines."""
    return tuple(GOAL_CHECKS)


def require_task(task: str) -> str:
    """Return `task` if known, else raise `MecoEnvError` listing the choices."""
    if task not in GOAL_CHECKS:
        raise MecoEnvError(f"task must be one of {task_names()}, got {task!r}")
    return task


class TaskTracker:
    """Turns a stream of `CubeState` into the paper's metrics for one episode.

    Args:
        task: ``"stack"`` or ``"sort"``.
    """

    def __init__(self, task: str) -> None:
        self._check = GOAL_CHECKS[require_task(task)]
        self._plan_grasps = PLAN_GRASPS[task]
        self.reset()

    def reset(self) -> None:
        """Forget the episode so far (call on env reset)."""
        self._progress = 0.0
        self._grasps = 0
        self._goal_since_s: float | None = None
        self._completion_s: float | None = None
        self._free_steps = [REGRASP_GAP_STEPS] * 3

    def _count_grasps(self, held: list[bool]) -> None:
        for i, is_held in enumerate(held):
            if is_held:
                if self._free_steps[i] >= REGRASP_GAP_STEPS:
                    self._grasps += 1
                self._free_steps[i] = 0
            else:
                self._free_steps[i] += 1

    def update(self, state: CubeState, time_s: float) -> TaskMetrics:
        """Advance with the cube state at sim time `time_s` (s since reset)."""
        self._count_grasps(np.asarray(state.held, dtype=bool).tolist())
        check = self._check(state)
        if self._completion_s is None:
            if check.goal:
                if self._goal_since_s is None:
                    self._goal_since_s = time_s
                if time_s - self._goal_since_s >= SUCCESS_HOLD_S - 1e-9:
                    self._completion_s = time_s
            else:
                self._goal_since_s = None
        reached = 1.0 if self._completion_s is not None else 0.5 * min(check.subgoals, 1)
        self._progress = max(self._progress, reached)
        return self.metrics()

    @property
    def is_success(self) -> bool:
        """Whether success has been reached this episode."""
        return self._completion_s is not None

    def metrics(self) -> TaskMetrics:
        """The metrics after the latest update."""
        return TaskMetrics(
            is_success=self._completion_s is not None,
            progress=self._progress,
            corrections=max(0, self._grasps - self._plan_grasps),
            completion_time=None if self._completion_s is None else round(self._completion_s, 6),
            grasps=self._grasps,
        )


def _footprints_clear(xy: np.ndarray, half: np.ndarray) -> bool:
    """Whether start footprints keep `START_CLEARANCE_M` (bounding circles)."""
    radius = half * np.sqrt(2.0)
    for i, j in permutations(range(len(half)), 2):
        if np.linalg.norm(xy[i] - xy[j]) < radius[i] + radius[j] + START_CLEARANCE_M:
            return False
    return True


def _sort_start_ok(xy: np.ndarray, half: np.ndarray) -> bool:
    """No two cubes x-aligned (two grasps needed) and every slot free of start footprints."""
    if not all(abs(xy[i, 0] - xy[j, 0]) > 1.5 * SORT_X_TOL_M for i, j in permutations(range(3), 2)):
        return False
    slots, radius = sort_slots_xy(half), half * np.sqrt(2.0)
    for i in range(3):
        for j in range(3):
            if np.linalg.norm(xy[i] - slots[j]) < radius[i] + radius[j] + SLOT_CLEARANCE_M:
                return False
    return True


def reach_bearing(xy: np.ndarray) -> np.ndarray:
    """Bearing (rad) of each point (..., 2) seen from the arm base, atan2(y, x)."""
    xy = np.asarray(xy, dtype=float)
    return np.arctan2(xy[..., 1], xy[..., 0])


def sample_start_poses(
    task: str, rng: np.random.Generator, max_tries: int = 1000
) -> tuple[np.ndarray, np.ndarray]:
    """Sample scattered cube start poses on the table.

    Yaw is drawn relative to each cube's reach bearing (see `START_YAW_SPREAD_RAD`),
    so the expert's grasp face is the same everywhere in the start distribution.

    Args:
        task: ``"stack"`` or ``"sort"``.
        rng: Random generator (the env's ``np_random``).
        max_tries: Rejection-sampling budget.

    Returns:
        positions (3, 3) in m (resting on the table) and yaw angles (3,) in rad.

    Raises:
        MecoEnvError: If no valid arrangement is found within `max_tries`.
    """
    half = np.asarray(CUBE_SETS[require_task(task)].half_sizes_m)
    x_range = SORT_WORKSPACE_X_M if task == "sort" else WORKSPACE_X_M
    lo = np.array([x_range[0], WORKSPACE_Y_M[0]])
    hi = np.array([x_range[1], WORKSPACE_Y_M[1]])
    for _ in range(max_tries):
        xy = rng.uniform(lo, hi, size=(3, 2))
        if not _footprints_clear(xy, half):
            continue
        if task == "sort" and not _sort_start_ok(xy, half):
            continue
        yaw = reach_bearing(xy) + rng.uniform(-START_YAW_SPREAD_RAD, START_YAW_SPREAD_RAD, size=3)
        return np.column_stack([xy, half]), yaw
    raise MecoEnvError(f"no {task} start arrangement found in {max_tries} tries")
