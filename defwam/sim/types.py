"""Action and Observation containers (numpy, leading E = number of batched environments) and the TCP
``Waypoint`` of the scripted motions (``defwam.sim.scripted``) and the play programs (``defwam.data``)."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

FINGER_OPEN = 0.04  # finger joint of an open gripper (one finger), metres


@dataclass
class Action:
    """One control command for E environments.

    joint_targets: (E, dof) float32 joint targets (rad; the gripper's last entry is the opening of ONE finger
        in metres, 0..0.04). The robot moves toward them at most ``EnvConfig.joint_speed`` rad/s.
    grasp: (E,) bool, True = close the gripper (ignored for the paddle). While True the finger target is 0
        (closing at ``finger_speed``, stopping at the rope diameter once it touches beads); while False the
        finger follows ``joint_targets[:, -1]``.
    """

    joint_targets: np.ndarray
    grasp: np.ndarray

    def __post_init__(self) -> None:
        jt = np.asarray(self.joint_targets, dtype=np.float32)
        if jt.ndim == 1:
            jt = jt[None]
        if jt.ndim != 2:
            raise ValueError(f"Action.joint_targets: expected (E, dof), got shape {jt.shape}")
        if not np.all(np.isfinite(jt)):
            raise ValueError("Action.joint_targets: contains NaN or inf")
        g = np.asarray(self.grasp)
        if g.ndim == 0:
            g = np.full((jt.shape[0],), bool(g))
        if g.shape != (jt.shape[0],):
            raise ValueError(f"Action.grasp: expected ({jt.shape[0]},), got shape {g.shape}")
        self.joint_targets = jt
        self.grasp = g.astype(bool)


@dataclass
class Observation:
    """What the environment returns after reset() and every step(); all numpy, leading E.

    robot_points: (E, N_r, 3) float32, robot surface points from FK of the current joints, metres.
    scene_points: (E, N_s, 3) float32, every particle (rope beads / sand), fixed order, metres.
    visible: (E, N_s) bool, camera-visible particles in partial mode (all True otherwise).
    obstacle_points: (E, N_o, 3) float32, points on obstacle surfaces (N_o = 0 without obstacles), metres.
    joints: (E, dof) float32, current joint positions.
    grasp: (E,) bool, current grasp command state (gripper closing/closed); False for the paddle.
    held: (E, N_s) bool, particles attached to the gripper.
    particle_vel: (E, N_s, 3) float32, particle velocities, m/s.
    t: int, control steps since reset.
    """

    robot_points: np.ndarray
    scene_points: np.ndarray
    visible: np.ndarray
    obstacle_points: np.ndarray
    joints: np.ndarray
    grasp: np.ndarray
    held: np.ndarray
    particle_vel: np.ndarray
    t: int

    def __getitem__(self, i: int | slice) -> "Observation":
        """The observation of environment(s) ``i`` (keeps the leading axis)."""
        if isinstance(i, int):
            i = slice(i, i + 1)
        return Observation(**{f.name: (getattr(self, f.name) if f.name == "t" else getattr(self, f.name)[i]) for f in fields(self)})

    def visible_scene_points(self, env: int = 0) -> np.ndarray:
        """(N_visible, 3) float32: the scene points of one environment that are visible."""
        return self.scene_points[env][self.visible[env]]

    def copy(self) -> "Observation":
        return Observation(**{f.name: (getattr(self, f.name) if f.name == "t" else np.array(getattr(self, f.name), copy=True)) for f in fields(self)})


@dataclass
class Waypoint:
    """One TCP target (tool pointing down), for E environments at once or for one.

    Attributes:
        pos: (3,) or (E, 3) TCP position, metres (world frame, z up).
        yaw: rotation of the hand about world z, radians: a float or (E,).
        grasp: gripper command while moving to and holding at this waypoint (closed = True): a bool or (E,).
        phase: primitive id (``defwam.tasks.play.PHASES``; 0 = idle).
        speed: play follower: maximum TCP speed toward this waypoint, m/s.
        hold: play follower: extra control steps to stay at the waypoint once reached.
        settle: play follower: after reaching it, also wait (at most ``max_settle`` steps) until the robot's
            joints are within ``settle_tol`` rad of the targets.
        steps: ``run_plan``: frames to reach it by linear interpolation from the previous target.
        opening: ``run_plan``: finger joint (one finger, m) while not grasping.
    """

    pos: np.ndarray
    yaw: float | np.ndarray
    grasp: bool | np.ndarray
    phase: int = 0
    speed: float = 0.15
    hold: int = 0
    settle: bool = False
    steps: int | None = None
    opening: float = FINGER_OPEN

    def __post_init__(self) -> None:
        pos = np.asarray(self.pos, dtype=np.float64)
        self.pos = pos.reshape(3) if pos.ndim <= 1 else pos
        if self.pos.shape[-1] != 3:
            raise ValueError(f"waypoint pos must be (3,) or (E, 3), got shape {pos.shape}")
        if not np.isfinite(self.pos).all() or not np.isfinite(np.asarray(self.yaw, dtype=np.float64)).all():
            raise ValueError(f"waypoint pos/yaw must be finite, got {self.pos}, {self.yaw}")
        if self.speed <= 0:
            raise ValueError(f"waypoint speed must be positive, got {self.speed}")
        if self.steps is not None and (int(self.steps) != self.steps or self.steps < 1):
            raise ValueError(f"waypoint steps must be None or an int >= 1, got {self.steps}")
