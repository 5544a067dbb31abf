"""Scripted play policies: per-environment state machines over Cartesian TCP waypoints.

A play *program* (a task's: ``defwam.tasks.play_rope`` / ``play_granular``, over the interface of
:mod:`defwam.tasks.play`) is a Python generator (one per environment) that, given the latest privileged view of its
environment (``EnvView``), yields the next *primitive*: a list of :class:`Waypoint` (TCP position,
yaw, grasp command, primitive id). :class:`ScriptedPlayPolicy` runs E programs side by side: each control
step it moves every environment's commanded TCP toward its current waypoint at a bounded speed, holds at
waypoints that ask for it (until the robot's joints have caught up, or a step limit), asks the program for
the next primitive when the queue runs dry, and converts all E commanded TCP poses to joint targets with
one batched ``RobotModel.solve_tcp`` call (warm-started from the previous targets).

States of one environment: FOLLOW (interpolating toward the head waypoint) -> HOLD (at the waypoint, for
``hold`` steps and, if ``settle``, until ``|q_obs - q_target|`` is small) -> next waypoint, or -> PLAN (ask
the program, which reads the current privileged state: particle positions, held mask, grasp state).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Callable

import numpy as np

from defwam.config import Config
from defwam.tasks.play import PHASES, EnvView, Program, ProgramFactory, Waypoint, wrap_angle

def solve_tcp_q(robot, pos: np.ndarray, yaw: np.ndarray, q_init: np.ndarray, opening: np.ndarray | None) -> np.ndarray:
    """Batched ``robot.solve_tcp`` -> joint targets (E, dof) float32 numpy.

    Accepts a tensor or an object with ``.q`` as the return value (the IK result type)."""
    import torch

    dev = getattr(robot, "device", "cpu")
    p = torch.as_tensor(np.asarray(pos, dtype=np.float32), device=dev)
    y = torch.as_tensor(np.asarray(yaw, dtype=np.float32), device=dev)
    qi = torch.as_tensor(np.asarray(q_init, dtype=np.float32), device=dev)
    kwargs = {}
    if opening is not None:
        kwargs["opening"] = torch.as_tensor(np.asarray(opening, dtype=np.float32), device=dev)
    res = robot.solve_tcp(p, y, qi, **kwargs)
    q = getattr(res, "q", res)
    if isinstance(q, (tuple, list)):
        q = q[0]
    q = q.detach().to("cpu").numpy().astype(np.float32)
    if q.ndim == 3:
        q = q[:, -1]
    bad = ~np.isfinite(q).all(axis=1)
    if bad.any():  # a failed IK row keeps its previous targets
        q[bad] = np.asarray(q_init, dtype=np.float32)[bad]
    return q


class _EnvRunner:
    """The waypoint-follower state of one environment."""

    def __init__(self, program: Program, tcp_pos: np.ndarray, tcp_yaw: float):
        self.program = program
        self.pos = np.asarray(tcp_pos, dtype=np.float64).copy()
        self.yaw = float(tcp_yaw)
        self.grasp = False
        self.phase = PHASES["idle"]
        self.queue: deque[Waypoint] = deque()
        self.hold_left = -1  # -1: still moving toward queue[0]
        self.settle_left = 0
        self.finished = False
        self._started = False

    def _next_primitive(self, view: EnvView) -> None:
        if self.finished:
            return
        try:
            wps = next(self.program) if not self._started else self.program.send(view)
            self._started = True
        except StopIteration:
            self.finished = True
            return
        self.queue.extend(wps)
        self.hold_left = -1

    def wind_down(self, steps: int) -> None:
        """End of episode: drop the program's plan, open the gripper and retreat upward, so the episode (and
        its hindsight goal) ends with the object released and settling, the tool clear of it."""
        self.finished = True
        self.queue.clear()
        self.hold_left = -1
        up = self.pos + np.array([0.0, 0.0, 0.06])
        self.queue.append(Waypoint(self.pos.copy(), self.yaw, False, PHASES["release"], hold=1))
        self.queue.append(Waypoint(up, self.yaw, False, PHASES["retreat"], speed=0.1, hold=steps))

    def step(self, view: EnvView, q_err: float, dt: float, yaw_rate: float, settle_tol: float, max_settle: int):
        """Advance one control step; returns (pos (3,), yaw, grasp, phase)."""
        for _ in range(4):  # a primitive may be empty or reached instantly
            if self.queue:
                break
            self._next_primitive(view)
            if self.finished:
                break
        if not self.queue:
            self.phase = PHASES["idle"]
            return self.pos.copy(), self.yaw, self.grasp, self.phase
        wp = self.queue[0]
        self.grasp = bool(wp.grasp)
        self.phase = int(wp.phase)
        if self.hold_left < 0:
            d = wp.pos - self.pos
            dist = float(np.linalg.norm(d))
            step = wp.speed * dt
            dyaw = wrap_angle(wp.yaw - self.yaw)
            if dist <= step:
                self.pos = wp.pos.copy()
            else:
                self.pos = self.pos + d * (step / dist)
            ystep = yaw_rate * dt
            self.yaw = self.yaw + (dyaw if abs(dyaw) <= ystep else math.copysign(ystep, dyaw))
            if dist <= step and abs(dyaw) <= ystep:
                if wp.hold == 0 and not wp.settle:
                    self.queue.popleft()  # reached: the next step heads for the next waypoint
                else:
                    self.hold_left = wp.hold
                    self.settle_left = max_settle if wp.settle else 0
        else:
            if self.hold_left > 0:
                self.hold_left -= 1
            elif self.settle_left > 0 and q_err > settle_tol:
                self.settle_left -= 1
            else:
                self.queue.popleft()
                self.hold_left = -1
        return self.pos.copy(), self.yaw, self.grasp, self.phase


@dataclass
class PlayPolicyConfig(Config):
    """Follower settings shared by the scripted play policies.

    Attributes:
        yaw_rate: maximum yaw rate of the commanded TCP, rad/s.
        settle_tol: joint error (max abs, rad / m) below which a ``settle`` waypoint counts as reached.
        max_settle: most extra steps a ``settle`` waypoint waits for the robot.
        wind_down: final control steps of an episode spent releasing and retreating (0 = none).
        open_width: finger opening (one finger, metres) commanded while the gripper is open.
        closed_width: finger opening commanded while closed (the simulator stops the finger at the rope).
        tcp_noise: corrective-data noise (DART-style): std, metres, of an AR(1) offset added to the EXECUTED
            TCP target of every step (0 = none). The follower's own commanded TCP stays on its plan, so the
            next steps pull the robot back: the data shows recoveries from states off the nominal path.
        tcp_noise_corr: AR(1) coefficient of that offset per step (0 = white; 0.8 = deviations persisting
            ~5 steps); the stationary std is ``tcp_noise``.
        noise_seed: seed of the noise stream (per policy instance; generate.py derives it per episode batch).
    """

    yaw_rate: float = 1.2
    settle_tol: float = 0.03
    max_settle: int = 6
    wind_down: int = 10
    open_width: float = 0.04
    closed_width: float = 0.0
    tcp_noise: float = 0.0
    tcp_noise_corr: float = 0.8
    noise_seed: int = 0

    def __post_init__(self) -> None:
        if self.yaw_rate <= 0:
            raise ValueError(f"yaw_rate must be positive, got {self.yaw_rate}")
        if self.settle_tol <= 0:
            raise ValueError(f"settle_tol must be positive, got {self.settle_tol}")
        if self.wind_down < 0:
            raise ValueError(f"wind_down must be >= 0, got {self.wind_down}")
        if self.max_settle < 0:
            raise ValueError(f"max_settle must be >= 0, got {self.max_settle}")
        if not (0.0 <= self.tcp_noise <= 0.05):
            raise ValueError(f"tcp_noise must be in [0, 0.05] m, got {self.tcp_noise}")
        if not (0.0 <= self.tcp_noise_corr < 1.0):
            raise ValueError(f"tcp_noise_corr must be in [0, 1), got {self.tcp_noise_corr}")


class ScriptedPlayPolicy:
    """E play programs stepped together; ``act(obs) -> (joint_targets (E, dof) float32, grasp (E,) bool,
    phase (E,) int8)``.

    Args:
        robot: a ``defwam.robot.RobotModel`` (``solve_tcp``, ``dof``).
        factories: one program factory per environment: ``factory(rng, first_view) -> generator``.
        rngs: one numpy Generator per environment.
        first_obs: the Observation after reset (E envs); programs get their first EnvView from it.
        tcp_start: (E, 3) initial commanded TCP positions; yaw_start: (E,) initial yaws.
        total_steps: episode length in steps; the last ``cfg.wind_down`` steps release and retreat.
        gripper: whether the robot has fingers (``opening`` passed to solve_tcp).
        dt: control period, s.
        obstacles_fn: callable(e) -> list of obstacle dicts for env e (for the programs).
    """

    def __init__(self, robot, factories: list[ProgramFactory], rngs: list[np.random.Generator], first_obs,
                 tcp_start: np.ndarray, yaw_start: np.ndarray, gripper: bool, dt: float = 0.1,
                 cfg: PlayPolicyConfig | None = None, obstacles_fn: Callable[[int], list] | None = None,
                 total_steps: int | None = None):
        self.robot = robot
        self.cfg = cfg or PlayPolicyConfig()
        self.gripper = gripper
        self.dt = dt
        self.obstacles_fn = obstacles_fn or (lambda e: [])
        self.total_steps = total_steps
        self.steps_done = 0
        E = len(factories)
        self.E = E
        self.q_prev = np.asarray(first_obs.joints, dtype=np.float32).copy()
        self._noise = np.zeros((E, 3))
        self._noise_rng = np.random.default_rng([int(self.cfg.noise_seed), 991])
        self.runners = []
        for e in range(E):
            view = self._view(first_obs, e, tcp_start[e], float(yaw_start[e]))
            prog = factories[e](rngs[e], view)
            self.runners.append(_EnvRunner(prog, tcp_start[e], float(yaw_start[e])))

    def _view(self, obs, e: int, tcp_pos, tcp_yaw) -> EnvView:
        return EnvView(
            scene_points=np.asarray(obs.scene_points[e]),
            held=np.asarray(obs.held[e]),
            grasp=bool(obs.grasp[e]),
            joints=np.asarray(obs.joints[e]),
            robot_points=np.asarray(obs.robot_points[e]),
            obstacle_points=np.asarray(obs.obstacle_points[e]),
            t=int(obs.t),
            tcp_pos=np.asarray(tcp_pos, dtype=np.float64).copy(),
            tcp_yaw=float(tcp_yaw),
            obstacles=self.obstacles_fn(e),
        )

    def act(self, obs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        E = self.E
        pos = np.zeros((E, 3))
        yaw = np.zeros(E)
        grasp = np.zeros(E, dtype=bool)
        phase = np.zeros(E, dtype=np.int8)
        joints = np.asarray(obs.joints)
        arm = min(7, joints.shape[1])  # the finger stops at the rope: judge settling on the arm joints
        q_err = np.abs(joints[:, :arm] - self.q_prev[:, :arm]).max(axis=1)
        c = self.cfg
        if self.total_steps is not None and c.wind_down > 0 and self.steps_done == self.total_steps - c.wind_down:
            for r in self.runners:
                r.wind_down(c.wind_down)
        self.steps_done += 1
        finite = np.isfinite(np.asarray(obs.scene_points)).reshape(E, -1).all(axis=1)
        for e, r in enumerate(self.runners):
            if not finite[e]:  # a diverged environment (its episode is discarded): hold still
                pos[e], yaw[e], grasp[e], phase[e] = r.pos, r.yaw, False, PHASES["idle"]
                continue
            view = self._view(obs, e, r.pos, r.yaw)
            pos[e], yaw[e], grasp[e], phase[e] = r.step(view, float(q_err[e]), self.dt, c.yaw_rate, c.settle_tol, c.max_settle)
        opening = np.where(grasp, c.closed_width, c.open_width).astype(np.float32) if self.gripper else None
        if c.tcp_noise > 0:
            a = c.tcp_noise_corr
            self._noise = a * self._noise + math.sqrt(1 - a * a) * c.tcp_noise * self._noise_rng.standard_normal((E, 3))
            off = self._noise.copy()
            off[:, 2] = np.maximum(off[:, 2], -0.5 * c.tcp_noise)  # never push much below the planned height
            pos = pos + off
        q = solve_tcp_q(self.robot, pos, yaw, self.q_prev, opening)
        self.q_prev = q
        return q, grasp if self.gripper else np.zeros(E, dtype=bool), phase
