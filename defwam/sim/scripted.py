"""Scripted motions (privileged state): TCP waypoint plans turned into joint-target Actions by IK.

Used by ``defwam sim --record`` to show the physics, and by the tests. A plan is a list of ``Waypoint``s;
between waypoints the TCP moves linearly over ``steps`` control frames; each frame's joint targets come
from ``RobotModel.solve_tcp`` warm-started at the current joints (batched over E).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from defwam.sim.types import FINGER_OPEN, Action, Waypoint  # noqa: F401 - FINGER_OPEN, Waypoint: public here too

def run_plan(env, plan: list[Waypoint], on_step=None) -> list:
    """Execute a plan on env (already reset); returns the list of Observations (one per frame, after
    each step). on_step(obs) is called after every step."""
    robot = env.robot
    E = env.num_envs
    with torch.no_grad():
        T = robot.tcp_pose(torch.from_numpy(env.q)).numpy()
    cur = T[:, :3, 3].copy()
    observations = []
    for wp_ in plan:
        start = cur.copy()
        if wp_.steps is None:
            raise ValueError("run_plan needs Waypoint.steps (frames to reach each waypoint)")
        for k in range(1, wp_.steps + 1):
            a = k / wp_.steps
            pos = start * (1 - a) + np.asarray(wp_.pos) * a
            with torch.no_grad():
                opening = None
                if env.is_gripper:
                    opening = torch.full((E,), float(wp_.opening), dtype=torch.float64)
                q = robot.solve_tcp(torch.from_numpy(pos), torch.from_numpy(np.asarray(wp_.yaw, np.float64)),
                                    torch.from_numpy(env.q), opening=opening).numpy()
            obs = env.step(Action(q.astype(np.float32), np.asarray(wp_.grasp, bool)))
            observations.append(obs)
            if on_step is not None:
                on_step(obs)
        cur = np.asarray(wp_.pos, np.float64).copy()
    return observations


def _tangent_yaw(x: np.ndarray, k: int) -> float:
    a, b = max(k - 2, 0), min(k + 2, len(x) - 1)
    t = x[b] - x[a]
    return math.atan2(t[1], t[0])


def _wrap_yaw(yaw: np.ndarray) -> np.ndarray:
    """Fingers are symmetric: keep yaw in (-pi/2, pi/2] so the wrist turns the short way."""
    return (yaw + math.pi / 2) % math.pi - math.pi / 2


def grasp_lift_drag_release(env, obs, bead: int | None = None, lift: float = 0.12, drag=(0.0, 0.12)) -> list[Waypoint]:
    """Rope: grasp bead ``bead`` (default a third along), lift, drag by ``drag`` (dx, dy), lower, release."""
    E = env.num_envs
    N = env.num_scene_points
    k = N // 3 if bead is None else int(bead)
    x = obs.scene_points
    p = x[:, k].astype(np.float64)
    yaw = _wrap_yaw(np.array([_tangent_yaw(x[e], k) for e in range(E)]))
    z_grasp = 0.009
    up = np.array([0, 0, 1.0])
    no, yes = np.zeros(E, bool), np.ones(E, bool)
    d = np.array([drag[0], drag[1], 0.0])
    return [
        Waypoint(p + 0.08 * up, yaw, no, steps=12),
        Waypoint(np.c_[p[:, :2], np.full(E, z_grasp)], yaw, no, steps=6),
        Waypoint(np.c_[p[:, :2], np.full(E, z_grasp)], yaw, yes, steps=6),
        Waypoint(np.c_[p[:, :2], np.full(E, lift)], yaw, yes, steps=10),
        Waypoint(np.c_[p[:, :2] + d[:2], np.full(E, lift)], yaw, yes, steps=12),
        Waypoint(np.c_[p[:, :2] + d[:2], np.full(E, 0.04)], yaw, yes, steps=6),
        Waypoint(np.c_[p[:, :2] + d[:2], np.full(E, 0.04)], yaw, no, steps=5),
        Waypoint(np.c_[p[:, :2] + d[:2], np.full(E, 0.15)], yaw, no, steps=8),
    ]


def hang_on_peg(env, obs) -> list[Waypoint]:
    """Rope-hang: grasp the rope's middle, lift it, carry the hanging strands across the peg just above its
    top (they catch on the peg), lower on the far side and release, leaving the rope draped over the peg."""
    E = env.num_envs
    N = env.num_scene_points
    k = N // 2
    x = obs.scene_points
    p = x[:, k].astype(np.float64)
    yaw = _wrap_yaw(np.array([_tangent_yaw(x[e], k) for e in range(E)]))
    pegs = [next(o for o in env.obstacles[e] if o.name == "peg") for e in range(E)]
    peg_c = np.stack([o.position for o in pegs])
    peg_top = peg_c[:, 2] + np.array([o.size[0] for o in pegs])
    axis = np.stack([o.rotation[:, 2] for o in pegs])
    n = np.stack([-axis[:, 1], axis[:, 0], np.zeros(E)], axis=1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    side = np.sign(np.einsum("ek,ek->e", x.mean(axis=1) - peg_c, n))
    side[side == 0] = 1.0
    n *= side[:, None]  # n points from the peg toward the rope
    yaw_peg = _wrap_yaw(np.arctan2(axis[:, 1], axis[:, 0]))  # fingers close across the peg axis
    z_grasp, z_carry = 0.009, peg_top + 0.05
    near = np.c_[(peg_c + 0.10 * n)[:, :2], z_carry]
    far = np.c_[(peg_c - 0.07 * n)[:, :2], z_carry]
    down = far - np.c_[np.zeros((E, 2)), np.full(E, 0.08)]
    no, yes = np.zeros(E, bool), np.ones(E, bool)
    return [
        Waypoint(p + np.array([0, 0, 0.08]), yaw, no, steps=12),
        Waypoint(np.c_[p[:, :2], np.full(E, z_grasp)], yaw, no, steps=6),
        Waypoint(np.c_[p[:, :2], np.full(E, z_grasp)], yaw, yes, steps=6),
        Waypoint(np.c_[p[:, :2], z_carry], yaw, yes, steps=10),
        Waypoint(near, yaw_peg, yes, steps=12),
        Waypoint(far, yaw_peg, yes, steps=16),
        Waypoint(down, yaw_peg, yes, steps=8),
        Waypoint(down, yaw_peg, no, steps=5),
        Waypoint(down + np.array([0, 0, 0.15]), yaw_peg, no, steps=8),
        Waypoint(down + np.array([0, 0, 0.15]), yaw_peg, no, steps=10),
    ]


def push_stroke(env, obs, direction: float = math.pi / 2, depth: float = 0.012, length: float = 0.16) -> list[Waypoint]:
    """Granular: lower the paddle (blade across the push) behind the sand's centre of mass, push by
    ``length`` along ``direction`` (radians about z) with the blade's lower edge ``depth`` above the floor, lift."""
    E = env.num_envs
    g = env.cfg.granular
    com = obs.scene_points.mean(axis=1).astype(np.float64)
    d = np.array([math.cos(direction), math.sin(direction), 0.0])
    yaw = np.full(E, _wrap_yaw(np.array([direction - math.pi / 2]))[0])  # blade (hand x) perpendicular to d
    start = com - d * (0.5 * length)
    lo_b = np.array(g.tray_bounds)[:2]
    start[:, :2] = np.clip(start[:, :2], lo_b[:, 0] + 0.02, lo_b[:, 1] - 0.02)
    end = start + d * length
    end[:, :2] = np.clip(end[:, :2], lo_b[:, 0] + 0.02, lo_b[:, 1] - 0.02)
    z0 = g.tray_floor + depth
    no = np.zeros(E, bool)
    return [
        Waypoint(np.c_[start[:, :2], np.full(E, 0.12)], yaw, no, steps=10),
        Waypoint(np.c_[start[:, :2], np.full(E, z0)], yaw, no, steps=8),
        Waypoint(np.c_[end[:, :2], np.full(E, z0)], yaw, no, steps=16),
        Waypoint(np.c_[end[:, :2], np.full(E, 0.12)], yaw, no, steps=6),
    ]

