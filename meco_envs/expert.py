"""Scripted experts: top-down pick-and-place from privileged state, via mink IK.

An expert reads the cube poses from the env's physics (privileged), plans a
list of `Move` (pick one cube, put it on a surface at a target xy), and runs
each move through the phases

    approach -> descend -> close -> lift -> transport -> align -> lower -> release -> retreat

commanding a tcp pose that walks towards the phase goal at bounded speed.
`robots.arx_r5.ik.IKSolver` turns the commanded pose into the six joint
targets of the action; the seventh value is the gripper width. Goals are
re-read from the live state every step, and a failed grasp or a misplaced
cube repeats the move, so the expert recovers from slips (each retry costs
one correction in the env metrics).

Noise (`noise` >= 0, 0 = deterministic) is DART-style recovery data: `act`
always returns the clean expert action (the label), and `perturb` turns it
into the executed action by adding Gaussian joint-target noise of std
``0.01 * noise`` rad in the free-space phases (approach, lift, transport,
retreat; the contact phases stay precise). The expert's own command follows
the clean trajectory, so after a perturbation its label pulls the arm back.

Placement noise (`place_noise_m` >= 0, 0 = off) is recovery data for the
place: when a `lower` phase starts, one tcp xy offset is drawn (Gaussian,
std `place_noise_m` per axis) and the executed action follows the clean tcp
command shifted by it through `lower`, `release` and `retreat`. The label
stays the clean command, which points back at the true target, and a cube
let go off its support fails the move's check, so the expert grasps it again:
the demonstrations then show corrections while lowering and re-grasps of a
misplaced cube, the states a learner's own placement error leads to.

Random draws come from the env's ``np_random``.

Plans follow from the instruction and the image (see `meco_envs.tasks`): the
stack expert builds the tower in the env's `stack_order`, the sort expert fills
the fixed slots of `meco_envs.tasks.sort_slots_xy`. Grasp faces are chosen
nearest the neutral finger yaw, which the start sampler keeps away from a tie.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import gymnasium as gym
import mujoco
import numpy as np

from meco_envs.errors import ExpertError
from meco_envs.tasks import on_table, resting_on, sort_slots_xy
from robots.arx_r5 import GRIPPER_STROKE_M
from robots.arx_r5.ik import IKSolver, pose_errors

JOINT_NOISE_RAD = 0.01
"""Joint-target noise std (rad) per unit of `noise`, in the free-space phases."""
NOISY_PHASES = ("approach", "lift", "transport", "retreat")
PLACE_NOISE_PHASES = ("lower", "release", "retreat")
"""Phases whose executed tcp carries the placement offset drawn when `lower` starts."""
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
SLOT_TOL_M = 0.008
"""Distance (m) from its slot centre within which a sort cube counts as placed."""
POS_TOL_M = 0.01
EXPERT_VERSION = 2
"""Recorded with every demonstration; bumped when the expert's behaviour changes, so a dataset collected by
an older expert is not trained on by mistake. 2: it waits over the target until the carried cube is within
`ALIGN_TOL_M`, then lowers at `LOWER_SPEED_M_S` (version 1 lowered straight from transport at the slow speed and
left stacked cubes 6.8 mm off centre on average, 9.0 mm at worst, against the 11 mm success rule; version 2
leaves 2.4 mm, 3.2 mm at worst, on 30 held-out layouts)."""
LOWER_SPEED_M_S = 0.08
"""Tcp speed (m/s) of the place descent: slow enough that the servos track it within about a millimetre."""
ALIGN_TOL_M = 0.002
"""Horizontal error (m) of the carried cube over its target at which lowering starts."""
ALIGN_TIMEOUT_STEPS = 10
"""Steps the expert waits over the target for the carried cube to settle before lowering anyway."""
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


PHASES = ("approach", "descend", "close", "lift", "transport", "align", "lower", "release", "retreat")


class ScriptedExpert:
    """Base expert: runs a plan of `Move` through the pick-and-place phases.

    Args:
        env: A Meco env (wrapped or not).
        noise: Noise scale (>= 0), see the module docstring.
        place_noise_m: Std (m) of the placement offset (>= 0), see the module docstring.
    """

    def __init__(self, env: gym.Env, noise: float = 0.0, place_noise_m: float = 0.0) -> None:
        if not (np.isfinite(noise) and noise >= 0.0):
            raise ExpertError(f"noise must be finite and >= 0, got {noise}")
        if not (np.isfinite(place_noise_m) and place_noise_m >= 0.0):
            raise ExpertError(f"place_noise_m must be finite and >= 0, got {place_noise_m}")
        self.env = env.unwrapped
        if not hasattr(self.env, "probe"):
            raise ExpertError(f"expected a Meco env, got {type(self.env).__name__}")
        self.noise = float(noise)
        self.place_noise_m = float(place_noise_m)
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
        self._noisy_step = False
        self._place_offset = np.zeros(2)
        self._offset_step = False
        self._moves = self.plan()
        self._idle_steps = 0

    def _replan(self) -> None:
        """Plan again from the current state (the goal was not reached after the plan ran out)."""
        self._moves = self.plan()
        self._move_i, self._phase_i, self._phase_steps, self._idle_steps = 0, 0, 0, 0

    @property
    def done(self) -> bool:
        """Whether every move of the plan has been executed and verified."""
        return self._moves is not None and self._move_i >= len(self._moves)

    def act(self, obs: Any = None) -> np.ndarray:
        """Next clean action float32 (7,): joint targets (rad) and gripper width (m).

        `obs` is accepted for interface compatibility; the expert reads the
        privileged physics state of the env instead. Execute `perturb(action)`
        to collect DART recovery data.
        """
        if self._moves is None:
            self._start()
        elif self.done:
            self._idle_steps += 1
            if self._idle_steps > REPLAN_AFTER_STEPS and not self.env.evaluate_state().is_success:
                self._replan()
        phase = None if self.done else PHASES[self._phase_i]
        if phase == "lower" and self._phase_steps == 0 and self.place_noise_m:
            self._place_offset = self._rng.normal(0.0, self.place_noise_m, 2)
        self._offset_step = bool(self.place_noise_m) and phase in PLACE_NOISE_PHASES
        goal, speed = self._phase_goal()
        self._pose_cmd = step_pose(self._pose_cmd, goal, speed * self.dt, ANGULAR_SPEED_RAD_S * self.dt)
        result = self.ik.solve(self._pose_cmd, self._q_cmd, max_iters=40, restarts=0)
        self._q_cmd = result.q
        action = np.append(self._q_cmd, self._gripper_cmd)
        self._noisy_step = bool(self.noise) and (self.done or PHASES[self._phase_i] in NOISY_PHASES)
        self._phase_steps += 1
        self._advance(goal)
        space = self.env.action_space
        return np.clip(action, space.low, space.high).astype(np.float32)

    def perturb(self, action: np.ndarray) -> np.ndarray:
        """The action to execute for the clean `action` of the latest `act` (a copy, float32 (7,)).

        Adds joint noise in the free-space phases when `noise` > 0, and in the place phases follows the tcp
        command shifted by the placement offset when `place_noise_m` > 0; returns `action` unchanged otherwise.
        """
        out = np.array(action, dtype=np.float64)
        if self._moves is not None and self._offset_step:
            shifted = self._pose_cmd.copy()
            shifted[:2, 3] += self._place_offset
            out[:6] = self.ik.solve(shifted, self._q_cmd, max_iters=40, restarts=0).q
        if self._moves is not None and self._noisy_step:
            out[:6] += self._rng.normal(0.0, JOINT_NOISE_RAD * self.noise, 6)
        space = self.env.action_space
        return np.clip(out, space.low, space.high).astype(np.float32)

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
            xy = self._pos(i)[:2]
            z = self._transit_z() if phase == "approach" else self._grasp_z(i)
            speed = LINEAR_SPEED_M_S if phase == "approach" else SLOW_SPEED_M_S
            return topdown_pose(np.array([*xy, z]), self._grasp_yaw(i)), speed
        tcp = self._tcp()
        if phase == "close":
            self._gripper_cmd = max(0.0, 2 * half - SQUEEZE_M)
            return self._pose_cmd, SLOW_SPEED_M_S
        if phase in ("lift", "transport", "align", "lower"):
            # Where the tcp must be so that the cube (wherever it sits in the grasp) hits the target.
            cube_to_tcp = tcp[:3, 3] - self._pos(i)
            target_xy = move.target_xy()
            if phase == "lift":
                return topdown_pose(np.array([*tcp[:2, 3], self._carry_z(move, cube_to_tcp)]),
                                    self._yaw_of(self._pose_cmd)), SLOW_SPEED_M_S
            if phase in ("transport", "align"):
                xy = target_xy + cube_to_tcp[:2]
                return topdown_pose(np.array([*xy, self._carry_z(move, cube_to_tcp)]),
                                    move.place_yaw()), LINEAR_SPEED_M_S
            z = move.support_z() + half + PLACE_GAP_M + cube_to_tcp[2]
            return topdown_pose(np.array([*(target_xy + cube_to_tcp[:2]), z]), move.place_yaw()), LOWER_SPEED_M_S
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
        elif phase == "align":
            err = float(np.linalg.norm(self._pos(move.cube)[:2] - move.target_xy()))
            finished = (err <= ALIGN_TOL_M and self._phase_steps >= 2) or self._phase_steps >= ALIGN_TIMEOUT_STEPS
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
    """Builds the tower in the env's `stack_order` (bottom to top), as its instruction names it."""

    def plan(self) -> list[Move]:
        base, middle, top = getattr(self.env, "stack_order", (1, 0, 2))
        moves = []
        for cube, under in ((middle, base), (top, middle)):
            # Each cube goes onto the one below it (not onto the base): the success rule checks each
            # pair, so a learner's placement error on the middle cube does not add up at the top.
            moves.append(Move(
                cube=cube,
                target_xy=lambda u=under: self._pos(u)[:2],
                support_z=lambda u=under: float(self._pos(u)[2] + self._half(u)),
                place_yaw=lambda u=base: nearest_face_yaw(
                    cube_yaw(self._poses()[u, 3:]), neutral_finger_yaw(self._pos(u)[:2])),
                placed=lambda c=cube, u=under: resting_on(c, u, self.env.probe.cube_state(self.env.data)),
            ))
        return moves


class SortExpert(ScriptedExpert):
    """Puts each cube into its fixed slot (assigned by size), smallest first.

    Fingers point along world x when placing, so they never reach between
    neighbours of the line; of the two such yaws, each slot uses the one nearer
    its neutral finger yaw (a constant, since the slots are fixed).
    """

    def plan(self) -> list[Move]:
        slots = sort_slots_xy(self.env.probe.half_sizes_m)
        order = [int(k) for k in np.argsort(self.env.probe.half_sizes_m)]
        return [
            Move(
                cube=k,
                target_xy=lambda k=k: slots[k],
                support_z=lambda: 0.0,
                place_yaw=lambda k=k: float(np.pi * np.round(neutral_finger_yaw(slots[k]) / np.pi)),
                placed=lambda k=k: self._in_slot(k, slots[k]),
            )
            for k in order
        ]

    def _in_slot(self, k: int, slot_xy: np.ndarray) -> bool:
        state = self.env.probe.cube_state(self.env.data)
        return on_table(k, state) and float(np.linalg.norm(state.positions_m[k, :2] - slot_xy)) <= SLOT_TOL_M


EXPERTS = {"stack": StackExpert, "sort": SortExpert}


def make_expert(env: gym.Env, noise: float = 0.0, place_noise_m: float = 0.0) -> ScriptedExpert:
    """Scripted expert for the task of `env` (a Meco env, wrapped or not).

    Args:
        env: The env the expert acts in; call `expert.reset()` after each env reset.
        noise: Noise scale (>= 0); 0 gives the clean, deterministic expert.
        place_noise_m: Std (m) of the placement offset (>= 0); 0 places at the clean target.

    Returns:
        An expert with ``reset()`` and ``act(obs) -> float32 (7,)``.
    """
    task = getattr(env.unwrapped, "task", None)
    if task not in EXPERTS:
        raise ExpertError(f"no expert for task {task!r}; known: {tuple(EXPERTS)}")
    return EXPERTS[task](env, noise=noise, place_noise_m=place_noise_m)
