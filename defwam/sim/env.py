"""The batched environment: robot (kinematic, defwam.robot) + a world's simulator + observations.

What is simulated (rope, rope + stand, sand) is the ``world`` (``defwam.sim.worlds``) the Env is built with;
``defwam.tasks`` builds the world for each task name (``defwam.tasks.make_env(name, **overrides)``).

Control at 10 Hz. Per ``step``: joint targets are approached at most ``joint_speed`` (arm, rad/s) and
``finger_speed`` (finger, m/s); ONE batched FK call at the new joints gives the collider boxes (fingers /
paddle blade) and the robot points; the simulator interpolates every box pose between the frame's start
and end over its substeps (so colliders move smoothly and carry a velocity for friction); then grasping is
updated and the observation is assembled.

Grasp (gripper): ``Action.grasp`` True drives the finger toward 0 (closed), False toward
``joint_targets[:, -1]``. When the pads would squeeze beads (any bead between the pads at the start of
the frame, or beads already held) the finger stops at one bead radius (pad gap = rope diameter). At the
end of a frame with grasp True and pad gap <= 2 r + ``rope.grasp_margin``, the beads between the pads
(inside the pads' footprint, padded by r / 2) are attached kinematically to the frame midway between the
pads and follow it rigidly; grasp False releases them at once. Open or closing fingers push beads they
touch (box contact with friction).
"""

from __future__ import annotations

import numpy as np
import torch

from defwam.robot.model import RobotConfig, RobotModel
from defwam.sim.camera import DepthCamera
from defwam.sim.config import EnvConfig
from defwam.sim.obstacles import Obstacle, matrix_to_quat_xyzw, sample_obstacle_points
from defwam.sim.types import Action, Observation
from defwam.sim.worlds import World

FRAME_DT = 0.1


class Env:
    """E batched environments of one world (see module docstring). Build one with ``defwam.tasks.make_env``
    (or ``Env(EnvConfig(task=...), world)``).

    Attributes: cfg, world (``defwam.sim.worlds.World``), task (``cfg.task``, a label), robot
    (defwam.robot.RobotModel, CPU, float64), num_envs, dof, num_scene_points (N_s), num_robot_points (N_r),
    num_obstacle_points (N_o), obstacles (per env list of Obstacle), t.
    """

    def __init__(self, cfg: EnvConfig, world: World):
        if not isinstance(world, World):
            raise TypeError(f"Env: world must be a defwam.sim.worlds.World, got {type(world).__name__}")
        self.cfg = cfg
        self.world = world
        self.task = cfg.task
        self.num_envs = E = cfg.num_envs
        if cfg.device.startswith("cuda"):
            import warp as wp

            if not wp.is_cuda_available():
                raise ValueError(f"device={cfg.device!r}: Warp sees no CUDA device on this machine")
        rkw = {"kind": world.robot_kind}
        if cfg.robot_num_points is not None:
            rkw["num_points"] = cfg.robot_num_points
        self.robot = RobotModel(RobotConfig(**rkw), device="cpu", dtype=torch.float64)
        self.dof = int(self.robot.dof)
        self.num_robot_points = int(self.robot.num_points)
        self.lower = self.robot.lower.numpy().astype(np.float64)
        self.upper = self.robot.upper.numpy().astype(np.float64)
        self.home_q = self.robot.home_q.numpy().astype(np.float64)
        self.is_gripper = world.robot_kind == "gripper"
        self.num_scene_points = world.num_scene_points(cfg)
        self.sim = world.make_sim(cfg, E)
        self.num_obstacle_points = world.num_obstacle_points(cfg)
        self.camera = None
        if cfg.partial:
            self.camera = DepthCamera(cfg.camera, E, cfg.device)
        self.obstacles: list[list[Obstacle]] = [[] for _ in range(E)]
        self.scene_info: list[dict] = [{} for _ in range(E)]
        self.t = 0
        self._ready = False

    # ------------------------------------------------------------------ helpers
    def _fk(self, q: np.ndarray):
        """One batched FK at q (E, dof): robot points (E, N_r, 3) and box poses (pos (E, B, 3), quat xyzw
        (E, B, 4), half (E, B, 3))."""
        qt = torch.from_numpy(q)
        with torch.no_grad():
            pts = self.robot.fk_points(qt).numpy().astype(np.float32)
            boxes = self.robot.collision_boxes(qt)
        T = np.stack([b[1].numpy() for b in boxes], axis=1)  # (E, B, 4, 4)
        half = np.stack([b[2].numpy() for b in boxes], axis=0)  # (B, 3)
        pos = T[..., :3, 3]
        quat = matrix_to_quat_xyzw(T[..., :3, :3])
        return pts, (pos, quat, np.broadcast_to(half, pos.shape).copy(), T)

    def _pad_frame(self, boxes):
        """Midway frame between the finger pads: pos (E, 3), quat xyzw (E, 4), closing axis (E, 3), gap (E,)."""
        pos, quat, half, T = boxes
        c_l, c_r = pos[:, 0], pos[:, 1]
        mid = 0.5 * (c_l + c_r)
        ax = c_r - c_l
        dist = np.linalg.norm(ax, axis=1, keepdims=True)
        ax = ax / np.maximum(dist, 1e-12)
        R = T[:, 0, :3, :3]
        # half thickness of each pad along the closing axis
        th_l = np.sum(np.abs(np.einsum("eji,ej->ei", T[:, 0, :3, :3], ax)) * half[:, 0], axis=1)
        th_r = np.sum(np.abs(np.einsum("eji,ej->ei", T[:, 1, :3, :3], ax)) * half[:, 1], axis=1)
        gap = dist[:, 0] - th_l - th_r
        return mid, matrix_to_quat_xyzw(R), ax, gap, R

    def _between_pads(self, x: np.ndarray, boxes, pad, slack: float) -> np.ndarray:
        """(E, N) bool: beads x (E, N, 3) inside the slab between the pads' inner faces (+ slack) and within
        the pads' footprint (+ slack) in the two other directions. pad = self._pad_frame(boxes)."""
        mid, _, ax, gap, R = pad
        half = boxes[2][:, 0]  # (E, 3) left pad half extents (pads are mirror images)
        d = x - mid[:, None]
        s = np.einsum("enk,ek->en", d, ax)
        ok = np.abs(s) <= (0.5 * gap)[:, None] + slack
        # the two pad axes most orthogonal to the closing axis
        align = np.abs(np.einsum("eji,ej->ei", R, ax))  # (E, 3) |R[:, i] . ax|
        for e_ax in range(3):
            lateral = np.einsum("enk,ek->en", d, R[:, :, e_ax])
            lim = half[:, e_ax][:, None] + slack
            is_closing = (align[:, e_ax] > 0.7)[:, None]
            ok &= is_closing | (np.abs(lateral) <= lim)
        return ok

    # ------------------------------------------------------------------ reset
    def reset(self, seed: int | list[int] = 0, scene_config: dict | None = None) -> Observation:
        """Seeded reset of every environment. seed: int (env i gets seed + i) or a list of E ints.
        scene_config: optional dict of the world's keys (``World.scene_keys``, each described in
        ``defwam.sim.scene_spec``; checked there, not strict: explicit ``particles`` (N_s, 3) or (E, N_s, 3)
        anywhere finite, ``q`` (dof,) or (E, dof) clipped to the joint limits). -> Observation."""
        E = self.num_envs
        seeds = [int(seed) + i for i in range(E)] if np.isscalar(seed) else [int(s) for s in seed]
        if len(seeds) != E:
            raise ValueError(f"reset: got {len(seeds)} seeds for num_envs={E}")
        sc = self.world.validate_scene_config(self.cfg, scene_config, joint_limits=(self.lower, self.upper), num_envs=E)
        rngs = [np.random.default_rng(s) for s in seeds]
        Ns = self.num_scene_points
        parts = np.zeros((E, Ns, 3))
        explicit = None
        if "particles" in sc:
            explicit = np.broadcast_to(sc["particles"], (E, Ns, 3))
        self.obstacles = [[] for _ in range(E)]
        self.scene_info = [{"seed": seeds[e]} for e in range(E)]
        obst_pts = np.zeros((E, self.num_obstacle_points, 3), np.float32)
        for e in range(E):
            rng = rngs[e]
            parts[e], self.obstacles[e], info = self.world.sample(self.cfg, rng, sc, None if explicit is None else explicit[e])
            self.scene_info[e].update(info)
            if self.num_obstacle_points:
                obst_pts[e] = sample_obstacle_points(self.obstacles[e], self.num_obstacle_points, rng)
        self.obstacle_points = obst_pts
        # robot
        q = self.home_q[None].repeat(E, 0)
        if "q" in sc:
            q = np.clip(np.broadcast_to(sc["q"], (E, self.dof)), self.lower, self.upper)
        self.q = q.copy()
        self.grasp_cmd = np.zeros(E, bool)
        self.robot_points, self.boxes = self._fk(self.q)
        self.pad = self._pad_frame(self.boxes) if self.is_gripper else None
        self.sim.set_state(parts)
        self.t = 0
        self._ready = True
        self.world.start(self)
        return self.observe()

    # ------------------------------------------------------------------ step
    def _advance_physics(self, b0, b1, pad0=None, pad1=None) -> None:
        self.world.advance(self.sim, b0, b1, pad0, pad1, FRAME_DT)
        self.sim.step_frame(FRAME_DT)

    def step(self, action: Action) -> Observation:
        """Advance one 0.1 s control frame. action.joint_targets (E, dof), action.grasp (E,)."""
        if not self._ready:
            raise RuntimeError("call reset() before step()")
        if not isinstance(action, Action):
            raise TypeError(f"step expects an Action, got {type(action).__name__}")
        E = self.num_envs
        if action.joint_targets.shape != (E, self.dof):
            raise ValueError(f"Action.joint_targets: expected ({E}, {self.dof}), got {action.joint_targets.shape}")
        tgt = np.clip(action.joint_targets.astype(np.float64), self.lower, self.upper)
        q0 = self.q
        q1 = q0.copy()
        na = self.dof - 1 if self.is_gripper else self.dof
        lim = self.cfg.joint_speed * FRAME_DT
        q1[:, :na] = q0[:, :na] + np.clip(tgt[:, :na] - q0[:, :na], -lim, lim)
        if self.is_gripper:
            grasp = action.grasp.astype(bool)
            ftgt = np.where(grasp, 0.0, tgt[:, -1])
            flim = self.cfg.finger_speed * FRAME_DT
            qf = q0[:, -1] + np.clip(ftgt - q0[:, -1], -flim, flim)
            r = self.cfg.rope.radius
            x = self.sim.positions()
            touching = self._between_pads(x, self.boxes, self.pad, slack=r).any(axis=1) | self.sim.held_mask.any(axis=1)
            stop = grasp & touching & (qf < r)
            qf = np.where(stop, np.maximum(qf, np.minimum(q0[:, -1], r)), qf)
            q1[:, -1] = qf
            self.grasp_cmd = grasp
        q1 = np.clip(q1, self.lower, self.upper)
        pts1, boxes1 = self._fk(q1)
        pad1 = self._pad_frame(boxes1) if self.is_gripper else None
        self._advance_physics(self.boxes, boxes1, self.pad, pad1)
        self.q, self.robot_points, self.boxes, self.pad = q1, pts1, boxes1, pad1
        if self.is_gripper:
            self.sim.release(~self.grasp_cmd)
            _, _, _, gap, _ = pad1
            r = self.cfg.rope.radius
            closed = self.grasp_cmd & (gap <= 2 * r + self.cfg.rope.grasp_margin)
            if closed.any():
                x = self.sim.positions()
                between = self._between_pads(x, boxes1, pad1, slack=0.5 * r) & closed[:, None]
                if between.any():
                    mid, quat, *_ = pad1
                    self.sim.attach(between, mid, quat)
        self.t += 1
        return self.observe()

    # ------------------------------------------------------------------ loop state (resumable rollouts)
    def loop_state(self) -> dict:
        """The dynamic state a resumed rollout needs (``defwam.rollout.resume``): step count, joints, grasp
        command, robot points, collider poses and every array of the simulator (Warp arrays as numpy copies).
        The static parts (obstacles, their points, scene info) are rebuilt by ``reset`` with the same seed /
        scene, so :meth:`load_loop_state` expects a reset env."""
        if not self._ready:
            raise RuntimeError("call reset() first")
        return {"t": int(self.t), "q": self.q.copy(), "grasp_cmd": self.grasp_cmd.copy(),
                "robot_points": self.robot_points.copy(), "boxes": tuple(np.array(b, copy=True) for b in self.boxes),
                "pad": None if self.pad is None else tuple(np.array(p, copy=True) for p in self.pad),
                "sim": _sim_arrays(self.sim)}

    def load_loop_state(self, state: dict) -> None:
        """Put the env (after ``reset`` with the seed / scene of the saved rollout) into ``state`` from
        :meth:`loop_state`; ValueError when it does not fit this env."""
        import warp as wp

        if not self._ready:
            raise RuntimeError("call reset() before load_loop_state()")
        E = self.num_envs
        q = np.asarray(state["q"], np.float64)
        if q.shape != (E, self.dof):
            raise ValueError(f"loop state: q has shape {q.shape}, this env ({E}, {self.dof})")
        sim_state = state["sim"]
        mine = _sim_arrays(self.sim)
        if set(sim_state) != set(mine):
            raise ValueError(f"loop state: simulator arrays differ ({sorted(set(sim_state) ^ set(mine))})")
        for k, cur in mine.items():
            new = np.asarray(sim_state[k])
            if new.shape != cur.shape or new.dtype != cur.dtype:
                raise ValueError(f"loop state: simulator array {k} is {new.shape} {new.dtype}, expected {cur.shape} {cur.dtype}")
        for k, new in sim_state.items():
            cur = getattr(self.sim, k)
            if isinstance(cur, wp.array):
                cur.assign(np.ascontiguousarray(new))
            else:
                setattr(self.sim, k, np.array(new, copy=True))
        self.t = int(state["t"])
        self.q = q.copy()
        self.grasp_cmd = np.asarray(state["grasp_cmd"], bool).copy()
        self.robot_points = np.asarray(state["robot_points"], np.float32).copy()
        self.boxes = tuple(np.array(b, copy=True) for b in state["boxes"])
        self.pad = None if state["pad"] is None else tuple(np.array(p, copy=True) for p in state["pad"])

    # ------------------------------------------------------------------ observe
    def observe(self) -> Observation:
        """The current Observation (no physics)."""
        if not self._ready:
            raise RuntimeError("call reset() first")
        x = self.sim.positions()
        vel = self.sim.velocities()
        E, Ns = self.num_envs, self.num_scene_points
        if self.camera is not None:
            cc = self.cfg.camera
            occ = [(self.robot_points, cc.robot_point_radius)]
            if self.num_obstacle_points:
                occ.append((self.obstacle_points, cc.obstacle_point_radius))
            visible = self.camera.visible(x, self.scene_point_radius, occ)
        else:
            visible = np.ones((E, Ns), bool)
        held = self.world.held(self.sim, E, Ns)
        return Observation(
            robot_points=self.robot_points.copy(),
            scene_points=x.astype(np.float32),
            visible=visible,
            obstacle_points=self.obstacle_points.copy(),
            joints=self.q.astype(np.float32),
            grasp=self.grasp_cmd.copy(),
            held=held,
            particle_vel=vel.astype(np.float32),
            t=self.t,
        )

    @property
    def scene_point_radius(self) -> float:
        """Radius a scene particle is drawn / rasterized with, metres."""
        if self.cfg.camera.scene_point_radius is not None:
            return self.cfg.camera.scene_point_radius
        return self.world.point_radius(self.cfg)

    def obstacles_dict(self) -> list[list[dict]]:
        """Per environment, JSON-friendly obstacle descriptions (type, pose, size) for the UI."""
        return [[o.to_dict() for o in obs] for obs in self.obstacles]

    def random_action(self, rng: np.random.Generator, scale: float = 0.3) -> Action:
        """Joint targets = current joints + uniform noise of ``scale`` rad (finger: random opening), random grasp."""
        E = self.num_envs
        tgt = self.q + rng.uniform(-scale, scale, size=(E, self.dof))
        if self.is_gripper:
            tgt[:, -1] = rng.uniform(0.0, 0.04, size=E)
        return Action(np.clip(tgt, self.lower, self.upper).astype(np.float32), rng.uniform(size=E) < 0.5)



def _sim_arrays(sim) -> dict[str, np.ndarray]:
    """Every Warp / numpy array attribute of a simulator (RopeSim, GranularSim) as a numpy copy: its state."""
    import warp as wp

    out = {}
    for k, v in vars(sim).items():
        if isinstance(v, wp.array):
            out[k] = v.numpy().copy()
        elif isinstance(v, np.ndarray):
            out[k] = v.copy()
    return out
