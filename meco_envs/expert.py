"""Scripted experts: top-down pick-and-place from privileged state, via mink IK.

An expert reads the cube poses from the env's physics (privileged), plans a
list of `Move` (pick one cube, put it on a surface at a target xy), and runs
each move through the phases

    approach -> descend -> close -> lift -> transport -> lower -> release -> retreat

commanding a tcp pose that walks towards the phase goal at bounded speed.
`robots.arx_r5.ik.IKSolver` turns the commanded pose into the six joint
targets of the action; the seventh value is the gripper width. Goals are
re-read from the live state every step, and a failed grasp or a misplaced
cube repeats the move, so the expert recovers from slips (each retry costs
one correction in the env metrics).

Noise (`noise` >= 0, 0 = deterministic): Gaussian joint-target noise of std
``0.01 * noise`` rad on the executed actions of the free-space phases
(approach, lift, transport, retreat; the contact phases stay precise), and a
Gaussian offset of std ``0.003 * noise`` m on every grasp and place position.
Random draws come from the env's ``np_random``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import gymnasium as gym
import mujoco
import numpy as np

from meco_envs.errors import ExpertError
from meco_envs.tasks import SORT_X_TOL_M, resting_on, sort_pair_ok
from robots.arx_r5 import GRIPPER_STROKE_M
from robots.arx_r5.ik import IKSolver, pose_errors

JOINT_NOISE_RAD = 0.01
"""Joint-target noise std (rad) per unit of `noise`, in the free-space phases."""
NOISY_PHASES = ("approach", "lift", "transport", "retreat")
OFFSET_NOISE_M = 0.003
"""Grasp / place offset noise std (m) per unit of `noise`."""
LINEAR_SPEED_M_S = 0.4
"""Commanded tcp speed (m/s) in free space."""
SLOW_SPEED_M_S = 0.2
"""Commanded tcp speed (m/s) near the table and when placing."""
ANGULAR_SPEED_RAD_S = 2.5
"""Commanded tcp rotation speed (rad/s)."""
CLEARANCE_M = 0.045
"""Height (m) of the fingertips above the tallest cube when moving over cubes."""
TIP_MARGIN_M = 0.006
"""Gap (m) kept between the fingertips and the surface below a grasped cube."""
SQUEEZE_M = 0.012
"""How far (m) below the cube width the gripper target goes when closing."""
OPEN_MARGIN_M = 0.035
"""Gripper opening (m) beyond the cube width when approaching or releasing."""
PLACE_GAP_M = 0.003
"""Height (m) above its support at which a cube is let go."""
SORT_GAP_M = 0.02
"""Free gap (m) the sort expert leaves between neighbouring cubes."""
POS_TOL_M = 0.01
ROT_TOL_RAD = 0.1
PHASE_TIMEOUT_STEPS = 25
REPLAN_AFTER_STEPS = 10
"""Control steps to wait after the last move for success before planning again."""


def topdown_pose(pos_m: np.ndarray, finger_yaw_rad: float) -> np.ndarray:
    """Tcp pose (4, 4) pointing straight down with the finger axis at `finger_yaw_rad`.

    The tcp x axis is the approach direction and y the finger closing axis.
    """
    x = np.array([0.0, 0.0, -1.0])
    y = np.array([np.cos(finger_yaw_rad), np.sin(finger_yaw_rad), 0.0])
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([x, y, np.cross(x, y)])
    pose[:3, 3] = pos_m
    return pose


def cube_yaw(quat_wxyz: np.ndarray) -> float:
    """Yaw (rad) of a cube's x face normal about the world z axis."""
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat_wxyz, dtype=float))
    return float(np.arctan2(mat[3], mat[0]))


def nearest_face_yaw(face_yaw: float, preferred: float) -> float:
    """The yaw among face_yaw + k*pi/2 closest to `preferred` (fingers are symmetric)."""
    k = np.round((preferred - face_yaw) / (np.pi / 2))
    return float(face_yaw + k * np.pi / 2)


def neutral_finger_yaw(xy: np.ndarray) -> float:
    """Finger yaw (rad) that needs no joint6 rotation above `xy` (perpendicular to the reach)."""
    return float(np.arctan2(xy[1], xy[0]) + np.pi / 2)


def step_pose(current: np.ndarray, goal: np.ndarray, max_dist: float, max_angle: float) -> np.ndarray:
    """Move pose `current` towards `goal` by at most `max_dist` (m) and `max_angle` (rad)."""
    out = np.eye(4)
    delta = goal[:3, 3] - current[:3, 3]
    dist = float(np.linalg.norm(delta))
    out[:3, 3] = current[:3, 3] + (delta if dist <= max_dist else delta * max_dist / dist)
    q_cur, q_goal = np.zeros(4), np.zeros(4)
    mujoco.mju_mat2Quat(q_cur, current[:3, :3].flatten())
    mujoco.mju_mat2Quat(q_goal, goal[:3, :3].flatten())
    rotvec = np.zeros(3)
    mujoco.mju_subQuat(rotvec, q_goal, q_cur)  # rotation taking current to goal, local axes
    angle = float(np.linalg.norm(rotvec))
    if angle > max_angle:
        rotvec *= max_angle / angle
    q_new = q_cur.copy()
    mujoco.mju_quatIntegrate(q_new, rotvec, 1.0)
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, q_new)
    out[:3, :3] = mat.reshape(3, 3)
    return out


@dataclass
class Move:
    """Pick cube `cube` and put it down, with goals computed from the live state.

    Attributes:
        cube: Index of the cube to move.
        target_xy: Callable returning the cube's target centre (x, y) in m.
        support_z: Callable returning the height (m) of the surface it goes on.
        place_yaw: Callable returning the finger yaw (rad) when placing.
        placed: Callable telling whether the cube landed correctly.
    """

    cube: int
    target_xy: Callable[[], np.ndarray]
    support_z: Callable[[], float]
    place_yaw: Callable[[], float]
    placed: Callable[[], bool]


PHASES = ("approach", "descend", "close", "lift", "transport", "lower", "release", "retreat")


class ScriptedExpert:
    """Base expert: runs a plan of `Move` through the pick-and-place phases.

    Args:
        env: A Meco env (wrapped or not).
        noise: Noise scale (>= 0), see the module docstring.
    """

    def __init__(self, env: gym.Env, noise: float = 0.0) -> None:
        if not (np.isfinite(noise) and noise >= 0.0):
            raise ExpertError(f"noise must be finite and >= 0, got {noise}")
        self.env = env.unwrapped
        if not hasattr(self.env, "probe"):
            raise ExpertError(f"expected a Meco env, got {type(self.env).__name__}")
        self.noise = float(noise)
        self.ik = IKSolver()
        self.dt = self.env.control_dt_s
        self.reset()

    # --- live state ------------------------------------------------------------------
    def _poses(self) -> np.ndarray:
        return self.env.probe.cube_poses(self.env.data)

    def _pos(self, i: int) -> np.ndarray:
        return self._poses()[i, :3]

    def _half(self, i: int) -> float:
        return float(self.env.probe.half_sizes_m[i])

    def _tcp(self) -> np.ndarray:
        return self.env.probe.tcp_in_base(self.env.data)

    def _tallest_top(self) -> float:
        poses = self._poses()
        return float(np.max(poses[:, 2] + self.env.probe.half_sizes_m))

    def _fingertip_depth(self) -> float:
        """Distance (m) from the tcp to the finger tips along the approach axis."""
        tcp = self._tcp()
        depth = 0.0
        model, data = self.env.model, self.env.data
        for geoms in self.env.probe.finger_geoms:
            for g in geoms:
                half = model.geom_size[g]
                rot = data.geom_xmat[g].reshape(3, 3)
                for sign in np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).T.reshape(-1, 3):
                    corner = data.geom_xpos[g] + rot @ (sign * half)
                    depth = max(depth, float(tcp[:3, 0] @ (corner - tcp[:3, 3])))
        return depth

    # --- planning (task specific) ----------------------------------------------------
    def plan(self) -> list[Move]:
        """The moves that solve the task from the current state."""
        raise NotImplementedError

    # --- public API ------------------------------------------------------------------
    def reset(self) -> None:
        """Start over: call after every env reset (planning waits for the first `act`)."""
        self._moves: list[Move] | None = None

    def _start(self) -> None:
        self._rng = self.env.np_random
        self._q_cmd = self.env.agent_pos()[:6].astype(float)
        self._pose_cmd = self._tcp()
        self._tip_depth = self._fingertip_depth()
        self._move_i, self._phase_i, self._phase_steps = 0, 0, 0
        self._gripper_cmd = GRIPPER_STROKE_M
        self._last_width = None
        self._new_offsets()
        self._moves = self.plan()
        self._idle_steps = 0

    def _replan(self) -> None:
        """Plan again from the current state (the goal was not reached after the plan ran out)."""
        self._moves = self.plan()
        self._move_i, self._phase_i, self._phase_steps, self._idle_steps = 0, 0, 0, 0

    def _new_offsets(self) -> None:
        self._grasp_jitter = self._rng.normal(0.0, OFFSET_NOISE_M * self.noise, 2) if self.noise else np.zeros(2)
        self._place_jitter = self._rng.normal(0.0, OFFSET_NOISE_M * self.noise, 2) if self.noise else np.zeros(2)

    @property
    def done(self) -> bool:
        """Whether every move of the plan has been executed and verified."""
        return self._moves is not None and self._move_i >= len(self._moves)

    def act(self, obs: Any = None) -> np.ndarray:
        """Next action float32 (7,): joint targets (rad) and gripper width (m).

        `obs` is accepted for interface compatibility; the expert reads the
        privileged physics state of the env instead.
        """
        if self._moves is None:
            self._start()
        elif self.done:
            self._idle_steps += 1
            if self._idle_steps > REPLAN_AFTER_STEPS and not self.env.evaluate_state().is_success:
                self._replan()
        goal, speed = self._phase_goal()
        self._pose_cmd = step_pose(self._pose_cmd, goal, speed * self.dt, ANGULAR_SPEED_RAD_S * self.dt)
        result = self.ik.solve(self._pose_cmd, self._q_cmd, max_iters=40, restarts=0)
        self._q_cmd = result.q
        action = np.append(self._q_cmd, self._gripper_cmd)
        if self.noise and (self.done or PHASES[self._phase_i] in NOISY_PHASES):
            action[:6] += self._rng.normal(0.0, JOINT_NOISE_RAD * self.noise, 6)
        self._phase_steps += 1
        self._advance(goal)
        space = self.env.action_space
        return np.clip(action, space.low, space.high).astype(np.float32)

    # --- phase machine ---------------------------------------------------------------
    def _grasp_yaw(self, i: int) -> float:
        pos = self._pos(i)
        return nearest_face_yaw(cube_yaw(self._poses()[i, 3:]), neutral_finger_yaw(pos[:2]))

    def _grasp_z(self, i: int) -> float:
        pos, half = self._pos(i), self._half(i)
        return max(pos[2], pos[2] - half + self._tip_depth + TIP_MARGIN_M)

    def _transit_z(self) -> float:
        return self._tallest_top() + CLEARANCE_M + self._tip_depth

    def _phase_goal(self) -> tuple[np.ndarray, float]:
        """Goal tcp pose and speed (m/s) of the current phase; sets the gripper command."""
        if self.done:
            return self._hold_pose(), LINEAR_SPEED_M_S
        move, phase = self._moves[self._move_i], PHASES[self._phase_i]
        i, half = move.cube, self._half(move.cube)
        open_width = min(GRIPPER_STROKE_M, 2 * half + OPEN_MARGIN_M)
        if phase in ("approach", "descend"):
            self._gripper_cmd = open_width
            xy = self._pos(i)[:2] + self._grasp_jitter
            z = self._transit_z() if phase == "approach" else self._grasp_z(i)
            speed = LINEAR_SPEED_M_S if phase == "approach" else SLOW_SPEED_M_S
            return topdown_pose(np.array([*xy, z]), self._grasp_yaw(i)), speed
        tcp = self._tcp()
        if phase == "close":
            self._gripper_cmd = max(0.0, 2 * half - SQUEEZE_M)
            return self._pose_cmd, SLOW_SPEED_M_S
        if phase in ("lift", "transport", "lower"):
            # Where the tcp must be so that the cube (wherever it sits in the grasp) hits the target.
            cube_to_tcp = tcp[:3, 3] - self._pos(i)
            target_xy = move.target_xy() + self._place_jitter
            if phase == "lift":
                return topdown_pose(np.array([*tcp[:2, 3], self._carry_z(move, cube_to_tcp)]),
                                    self._yaw_of(self._pose_cmd)), SLOW_SPEED_M_S
            if phase == "transport":
                xy = target_xy + cube_to_tcp[:2]
                return topdown_pose(np.array([*xy, self._carry_z(move, cube_to_tcp)]),
                                    move.place_yaw()), LINEAR_SPEED_M_S
            z = move.support_z() + half + PLACE_GAP_M + cube_to_tcp[2]
            return topdown_pose(np.array([*(target_xy + cube_to_tcp[:2]), z]), move.place_yaw()), SLOW_SPEED_M_S
        if phase == "release":
            self._gripper_cmd = open_width
            return self._pose_cmd, SLOW_SPEED_M_S
        # retreat: straight up, fingers open
        return topdown_pose(np.array([*tcp[:2, 3], self._transit_z()]), self._yaw_of(self._pose_cmd)), SLOW_SPEED_M_S

    def _carry_z(self, move: Move, cube_to_tcp: np.ndarray) -> float:
        others = [k for k in range(3) if k != move.cube]
        top = max(self._pos(k)[2] + self._half(k) for k in others)
        return top + CLEARANCE_M + self._half(move.cube) + cube_to_tcp[2]

    def _hold_pose(self) -> np.ndarray:
        self._gripper_cmd = GRIPPER_STROKE_M
        tcp = self._tcp()
        return topdown_pose(np.array([*tcp[:2, 3], self._transit_z()]), self._yaw_of(self._pose_cmd))

    @staticmethod
    def _yaw_of(pose: np.ndarray) -> float:
        return float(np.arctan2(pose[1, 1], pose[0, 1]))

    def _reached(self, goal: np.ndarray, tol_m: float = POS_TOL_M) -> bool:
        pos_err, rot_err = pose_errors(self._tcp(), goal)
        cmd_err, _ = pose_errors(self._pose_cmd, goal)
        return pos_err <= tol_m and rot_err <= ROT_TOL_RAD and cmd_err <= 1e-3

    def _gripper_settled(self) -> bool:
        width = float(self.env.agent_pos()[6])
        settled = self._last_width is not None and abs(width - self._last_width) < 5e-4
        self._last_width = width
        return settled and self._phase_steps >= 3

    def _advance(self, goal: np.ndarray) -> None:
        if self.done:
            return
        move, phase = self._moves[self._move_i], PHASES[self._phase_i]
        timeout = self._phase_steps >= PHASE_TIMEOUT_STEPS
        if phase in ("approach", "transport", "retreat"):
            finished = self._reached(goal, 1.5 * POS_TOL_M) or timeout
        elif phase in ("descend", "lift"):
            finished = self._reached(goal, 0.5 * POS_TOL_M) or timeout
        elif phase == "lower":
            bottom = self._pos(move.cube)[2] - self._half(move.cube)
            landed = bottom - move.support_z() <= PLACE_GAP_M + 0.002
            finished = landed or self._reached(goal, 0.5 * POS_TOL_M) or timeout
        elif phase == "close":
            finished = self._gripper_settled() or timeout
        else:  # release
            finished = self._phase_steps >= 3
        if not finished:
            return
        if phase == "lift" and not self._holding(move.cube):
            self._restart_move()
            return
        if phase == "retreat":
            if move.placed():
                self._move_i += 1
            self._phase_i = 0
            self._phase_steps = 0
            self._new_offsets()
            return
        self._phase_i += 1
        self._phase_steps = 0
        self._last_width = None

    def _holding(self, i: int) -> bool:
        return bool(self.env.probe.cube_state(self.env.data).held[i])

    def _restart_move(self) -> None:
        self._phase_i = PHASES.index("release")
        self._phase_steps = 0


class StackExpert(ScriptedExpert):
    """Builds the tower on the cube nearest the arm base (best reach for the top cube)."""

    def plan(self) -> list[Move]:
        poses = self._poses()
        radius = np.linalg.norm(poses[:, :2], axis=1)
        base = int(np.argmin(radius))
        rest = sorted((k for k in range(3) if k != base),
                      key=lambda k: np.linalg.norm(poses[k, :2] - poses[base, :2]))
        below = [base, rest[0]]
        moves = []
        for cube, under in zip(rest, below):
            moves.append(Move(
                cube=cube,
                target_xy=lambda u=base: self._pos(u)[:2],
                support_z=lambda u=under: float(self._pos(u)[2] + self._half(u)),
                place_yaw=lambda u=base: nearest_face_yaw(
                    cube_yaw(self._poses()[u, 3:]), neutral_finger_yaw(self._pos(u)[:2])),
                placed=lambda c=cube, u=under: resting_on(c, u, self.env.probe.cube_state(self.env.data)),
            ))
        return moves


class SortExpert(ScriptedExpert):
    """Keeps one cube as the anchor and lines the other two up beside it along +y.

    The anchor and the order of the two moves are chosen so that every target
    spot is free and reachable; among feasible plans the shortest travel wins.
    """

    REACH_XY_M = ((0.17, 0.44), (-0.30, 0.30))
    FREE_RADIUS_M = 0.035

    def _line_offsets(self, anchor: int) -> dict[int, float]:
        """Target y offset (m) of each cube from the anchor, by size order."""
        order = [int(k) for k in np.argsort(self.env.probe.half_sizes_m)]
        y = {order[0]: 0.0}
        for a, b in zip(order, order[1:]):
            y[b] = y[a] + self._half(a) + SORT_GAP_M + self._half(b)
        return {k: v - y[anchor] for k, v in y.items()}

    def _feasible(self, anchor: int, order: list[int], pos: np.ndarray) -> float | None:
        """Travel (m) of a plan, or None if a target is blocked or out of reach."""
        offsets = self._line_offsets(anchor)
        travel = 0.0
        for step, k in enumerate(order):
            target = pos[anchor, :2] + np.array([0.0, offsets[k]])
            (x0, x1), (y0, y1) = self.REACH_XY_M
            if not (x0 <= target[0] <= x1 and y0 <= target[1] <= y1):
                return None
            for other in order[step + 1 :]:  # cubes still at their start spots
                clear = np.linalg.norm(target - pos[other, :2]) - np.sqrt(2) * (self._half(k) + self._half(other))
                if clear < self.FREE_RADIUS_M:
                    return None
            travel += float(np.linalg.norm(target - pos[k, :2]))
        return travel

    def plan(self) -> list[Move]:
        pos = self._poses()[:, :3]
        best: tuple[float, int, list[int]] | None = None
        for anchor in range(3):
            others = [k for k in range(3) if k != anchor]
            for order in (others, others[::-1]):
                travel = self._feasible(anchor, order, pos)
                if travel is not None and (best is None or travel < best[0]):
                    best = (travel, anchor, order)
        if best is None:
            raise ExpertError("no feasible sort plan from this start state")
        _, anchor, order = best
        offsets = self._line_offsets(anchor)
        sizes = np.argsort(self.env.probe.half_sizes_m)
        return [
            Move(
                cube=k,
                target_xy=lambda k=k: self._pos(anchor)[:2] + np.array([0.0, offsets[k]]),
                support_z=lambda: 0.0,
                # Fingers along world x, so they never reach between neighbours of the line.
                place_yaw=lambda k=k: self._line_place_yaw(k, anchor, offsets),
                placed=lambda k=k: self._sorted_with_anchor(k, anchor, sizes),
            )
            for k in order
        ]

    def _line_place_yaw(self, k: int, anchor: int, offsets: dict[int, float]) -> float:
        target = self._pos(anchor)[:2] + np.array([0.0, offsets[k]])
        return float(np.pi * np.round(neutral_finger_yaw(target) / np.pi))

    def _sorted_with_anchor(self, k: int, anchor: int, sizes: np.ndarray) -> bool:
        """Whether cube k sits in line with the anchor (x within tolerance, right side, on table)."""
        state = self.env.probe.cube_state(self.env.data)
        rank = {int(c): r for r, c in enumerate(sizes)}
        small, large = (k, anchor) if rank[k] < rank[anchor] else (anchor, k)
        if abs(rank[k] - rank[anchor]) == 1:
            return sort_pair_ok(small, large, state)
        # Not neighbours: only x alignment and order can be checked directly.
        return (abs(state.positions_m[k, 0] - state.positions_m[anchor, 0]) <= SORT_X_TOL_M
                and state.positions_m[small, 1] < state.positions_m[large, 1])


EXPERTS = {"stack": StackExpert, "sort": SortExpert}


def make_expert(env: gym.Env, noise: float = 0.0) -> ScriptedExpert:
    """Scripted expert for the task of `env` (a Meco env, wrapped or not).

    Args:
        env: The env the expert acts in; call `expert.reset()` after each env reset.
        noise: Noise scale (>= 0); 0 gives the clean, deterministic expert.

    Returns:
        An expert with ``reset()`` and ``act(obs) -> float32 (7,)``.
    """
    task = getattr(env.unwrapped, "task", None)
    if task not in EXPERTS:
        raise ExpertError(f"no expert for task {task!r}; known: {tuple(EXPERTS)}")
    return EXPERTS[task](env, noise=noise)
