"""The play-program interface: what a task's scripted play program reads and yields (numpy).

A play program (``defwam.tasks.play_rope``, ``defwam.tasks.play_granular``; ``Task.play_program`` picks one) is a
generator per environment: it is sent the latest privileged :class:`EnvView` of its environment and yields the
next primitive, a list of ``Waypoint`` (``defwam.sim.types``: TCP position, yaw, grasp, primitive id from
:data:`PHASES`). ``defwam.data.play_common.ScriptedPlayPolicy`` runs E programs side by side.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Generator

import numpy as np

from defwam.sim.types import Waypoint

__all__ = ["PHASES", "PHASE_NAMES", "EnvView", "Program", "ProgramFactory", "Waypoint", "wrap_angle"]

#: Primitive ids stored per action in each episode (``phase`` array) and their names (``phase_names``).
PHASES: dict[str, int] = {
    "idle": 0, "approach": 1, "descend": 2, "close": 3, "lift": 4, "drag": 5, "carry": 6, "release": 7,
    "retreat": 8, "displace": 9, "hang_carry": 10, "hang_lower": 11, "around_peg": 12,
    "push": 13, "sweep": 14, "press": 15, "flatten": 16, "reposition": 17, "drop": 18,
}
PHASE_NAMES = {v: k for k, v in PHASES.items()}


@dataclass
class EnvView:
    """Privileged state of one environment handed to its play program (numpy, no leading E).

    scene_points (N_s, 3), held (N_s,) bool, grasp bool, joints (dof,), robot_points (N_r, 3),
    obstacle_points (N_o, 3), t (int step), tcp_pos (3,) the commanded TCP, tcp_yaw float, obstacles (list
    of dicts from ``Env.obstacles`` for this env, may be empty).
    """

    scene_points: np.ndarray
    held: np.ndarray
    grasp: bool
    joints: np.ndarray
    robot_points: np.ndarray
    obstacle_points: np.ndarray
    t: int
    tcp_pos: np.ndarray
    tcp_yaw: float
    obstacles: list = field(default_factory=list)


Program = Generator[list[Waypoint], EnvView, None]
ProgramFactory = Callable[[np.random.Generator, EnvView], Program]


def wrap_angle(a: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    return float((a + math.pi) % (2 * math.pi) - math.pi)
