"""Closed-loop policy for the diffusion baselines, behind the same ``reset`` / ``act`` interface as DefWAM.

Every replan: observation history [t-1, t] (the reset frame twice at the start, as ``DefWAMPolicy``):
robot points, model scene points (``num_scene_points`` particles; one seeded index set drawn at ``reset``
for full observations, redrawn among the visible particles at each replan for partial views, the same
particles' previous positions forming frame t-1), joints and grasp state -> DDIM sampling of H action
steps (joint targets + grasp) -> the first ``execute_steps`` (DP3: 8 of 16) are executed, one per ``act``.

The policy predicts no scene flow: the ``plan`` dict it reports (the record's ``pred_*`` arrays) holds the
robot points of the planned joints (forward kinematics) as ``pred_robot``, the CURRENT scene points
repeated over the horizon as ``pred_scene`` (``scene_predicted: False``), ``ik_error`` zeros and ``ik_s``
the FK time.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from defwam.config import Config
from defwam.policy.policy import broadcast_goal, rng_from_state, rng_state, select_indices
from defwam.sim.types import Action

from .checkpoint import load_baseline_checkpoint

__all__ = ["DiffusionPolicyConfig", "DiffusionPolicy"]


@dataclass
class DiffusionPolicyConfig(Config):
    """Settings of :class:`DiffusionPolicy`.

    execute_steps: actions executed per sampled sequence before resampling (DP3: 8), 1..H.
    num_inference_steps: DDIM steps (None = the checkpoint's ``num_inference_steps``).
    num_scene_points: scene points given to the model (None = every particle; typically the training data's).
    num_goal_points: goal points given to the model (None = all).
    seed: seed of the point subsampling and of the sampling noise (a torch CPU generator reset at ``reset``).
    device: torch device of the network ("cpu", "cuda", "cuda:N").
    """

    execute_steps: int = 8
    num_inference_steps: int | None = None
    num_scene_points: int | None = None
    num_goal_points: int | None = None
    seed: int = 0
    device: str = "cpu"

    def __post_init__(self):
        if int(self.execute_steps) != self.execute_steps or self.execute_steps < 1:
            raise ValueError(f"DiffusionPolicyConfig.execute_steps must be an integer >= 1, got {self.execute_steps}")
        for name in ("num_inference_steps", "num_scene_points", "num_goal_points"):
            v = getattr(self, name)
            if v is not None and (int(v) != v or v < 1):
                raise ValueError(f"DiffusionPolicyConfig.{name} must be None or an integer >= 1, got {v}")
        if not isinstance(self.device, str) or not (self.device == "cpu" or self.device.startswith("cuda")):
            raise ValueError(f"DiffusionPolicyConfig.device must be 'cpu' or 'cuda[:i]', got {self.device!r}")


class DiffusionPolicy:
    """Closed-loop GC-DP3 / SculptDiff policy for E environments.

    model: a :class:`~defwam.baselines.model.GoalDiffusionPolicy`; robot: the ``RobotModel`` whose points the
    env observes (used for the plan's FK display points and the action dof check); cfg: settings.
    """

    @classmethod
    def from_checkpoint(cls, path, robot, cfg: DiffusionPolicyConfig | None = None, device: str = "cpu") -> "DiffusionPolicy":
        """Load a baseline checkpoint; point counts not set in ``cfg`` come from its data config."""
        model, info = load_baseline_checkpoint(path, device=device)
        pol = cls.from_loaded(model, info, robot, cfg, device)
        return pol

    @classmethod
    def from_loaded(cls, model, info: dict, robot, cfg: DiffusionPolicyConfig | None = None, device: str = "cpu"):
        d = (cfg or DiffusionPolicyConfig()).to_dict()
        d["device"] = str(device)
        dc = info.get("data_config") or {}
        for key in ("num_scene_points", "num_goal_points"):
            if d.get(key) is None and isinstance(dc.get(key), int):
                d[key] = int(dc[key])
        pol = cls(model, robot, DiffusionPolicyConfig.from_dict(d))
        pol.checkpoint_info = info
        return pol

    def __init__(self, model, robot, cfg: DiffusionPolicyConfig | None = None):
        self.cfg = cfg or DiffusionPolicyConfig()
        self.device = torch.device(self.cfg.device)
        self.model = model.to(self.device).eval()
        if self.cfg.execute_steps > model.cfg.horizon:
            raise ValueError(f"execute_steps ({self.cfg.execute_steps}) exceeds the model horizon ({model.cfg.horizon})")
        if robot.dof != model.cfg.dof:
            raise ValueError(f"robot has {robot.dof} joints, the checkpoint was trained for {model.cfg.dof}")
        if torch.device(getattr(robot, "device", "cpu")) != torch.device("cpu") or getattr(robot, "dtype", torch.float32) != torch.float32:
            robot = type(robot)(robot.cfg, device="cpu", dtype=torch.float32)  # FK for display, on the CPU
        self.robot = robot
        self._goal_t: torch.Tensor | None = None
        self._plan: dict | None = None

    # ------------------------------------------------------------------ interface
    def reset(self, observation, goal: np.ndarray) -> None:
        """Start an episode. observation: the env's reset Observation (E envs); goal: (N_g, 3) or (E, N_g, 3)."""
        obs = observation
        E = obs.robot_points.shape[0]
        g = broadcast_goal(goal, E)
        if obs.joints.shape[1] != self.model.cfg.dof:
            raise ValueError(f"observation has {obs.joints.shape[1]} joints, the model {self.model.cfg.dof}")
        self._rng = np.random.default_rng(int(self.cfg.seed))
        self._gen = torch.Generator().manual_seed(int(self.cfg.seed))
        gidx = select_indices(self._rng, np.arange(g.shape[1]), self.cfg.num_goal_points)
        self._goal_np = np.ascontiguousarray(g[:, gidx])
        self._goal_t = torch.from_numpy(self._goal_np).to(self.device)
        N_s = obs.scene_points.shape[1]
        self._full_index = np.stack([select_indices(self._rng, np.arange(N_s), self.cfg.num_scene_points) for _ in range(E)])
        self._prev = self._snapshot(obs)
        self._plan = None
        self.num_envs = E

    @property
    def goal_model(self) -> np.ndarray:
        """(E, G, 3) the subsampled goal the model sees."""
        return self._goal_np

    def loop_state(self) -> dict:
        """The episode state a resumed rollout needs (``defwam.rollout.resume``): random generators, subsampled
        goal and scene indices, the previous frame, the current plan and its step."""
        if self._goal_t is None:
            raise RuntimeError("call reset(observation, goal) first")
        return {"rng": rng_state(self._rng), "gen": self._gen.get_state().numpy().copy(), "goal": self._goal_np,
                "full_index": self._full_index, "prev": self._prev, "plan": self._plan,
                "plan_step": int(getattr(self, "_plan_step", 0)), "num_envs": int(self.num_envs)}

    def load_loop_state(self, state: dict) -> None:
        """Continue the episode saved by :meth:`loop_state` (after :meth:`reset` with the same goal)."""
        self._rng = rng_from_state(state["rng"])
        self._gen = torch.Generator()
        self._gen.set_state(torch.from_numpy(np.asarray(state["gen"], np.uint8).copy()))
        self._goal_np = np.ascontiguousarray(state["goal"], np.float32)
        self._goal_t = torch.from_numpy(self._goal_np).to(self.device)
        self._full_index = np.asarray(state["full_index"], np.int64)
        self._prev = {k: np.array(v, np.float32, copy=True) for k, v in dict(state["prev"]).items()}
        self._plan = state["plan"]
        self._plan_step = int(state["plan_step"])
        self.num_envs = int(state["num_envs"])

    @staticmethod
    def _snapshot(obs) -> dict:
        return {"robot": np.array(obs.robot_points, np.float32, copy=True),
                "scene": np.array(obs.scene_points, np.float32, copy=True),
                "joints": np.array(obs.joints, np.float32, copy=True),
                "grasp": np.array(obs.grasp, bool, copy=True).astype(np.float32)}

    def _scene_index(self, obs) -> np.ndarray:
        vis = np.asarray(obs.visible, dtype=bool)
        if vis.all():
            return self._full_index
        out = []
        k = self.cfg.num_scene_points if self.cfg.num_scene_points is not None else vis.shape[1]
        for e in range(vis.shape[0]):
            cand = np.flatnonzero(vis[e])
            out.append(select_indices(self._rng, cand if cand.size else np.arange(vis.shape[1]), k))
        return np.stack(out)

    def plan(self, observation) -> dict:
        """Sample H actions from ``observation`` (advances the noise generator). Dict of numpy arrays, leading E:
        ``q`` (E, H, dof), ``grasp`` (E, H) bool, ``pred_robot`` (E, H, N_r, 3) FK points of ``q``,
        ``pred_scene`` (E, H, S, 3) current scene repeated, ``scene_index`` (E, S), ``width`` (E, H) (2 x finger
        joint; NaN for the paddle), ``ik_error`` zeros, ``predict_s``, ``ik_s`` (FK time), ``scene_predicted``."""
        if self._goal_t is None:
            raise RuntimeError("call reset(observation, goal) before act / plan")
        obs = observation
        E = obs.robot_points.shape[0]
        if E != self.num_envs:
            raise ValueError(f"observation has {E} environments, reset had {self.num_envs}")
        dev = self.device
        sidx = self._scene_index(obs)
        ar = np.arange(E)[:, None]
        cur = self._snapshot(obs)
        prev = self._prev

        def pair(a, b):
            return torch.from_numpy(np.stack([a, b], 1)).to(dev)

        batch = {"robot_hist": pair(prev["robot"], cur["robot"]),
                 "scene_hist": pair(prev["scene"][ar, sidx], cur["scene"][ar, sidx]),
                 "goal": self._goal_t,
                 "joints_hist": pair(prev["joints"], cur["joints"]),
                 "grasp_hist": pair(prev["grasp"], cur["grasp"])}
        t0 = time.perf_counter()
        q, grasp = self.model.predict_actions(batch, self._gen, self.cfg.num_inference_steps)
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        t1 = time.perf_counter()
        q = q.float().cpu()
        grasp = grasp.cpu().numpy().astype(bool)
        H = q.shape[1]
        if self.robot.kind != "gripper":
            grasp[:] = False
        with torch.no_grad():
            pts = self.robot.fk_points(q.reshape(E * H, -1)).reshape(E, H, -1, 3).numpy().astype(np.float32)
        width = (2 * q[..., -1]).numpy().astype(np.float32) if self.robot.kind == "gripper" else np.full((E, H), np.nan, np.float32)
        t2 = time.perf_counter()
        scene_now = cur["scene"][ar, sidx]
        return {
            "pred_robot": pts,
            "pred_scene": np.repeat(scene_now[:, None], H, axis=1),
            "scene_index": sidx.astype(np.int64),
            "q": q.numpy().astype(np.float32),
            "ik_error": np.zeros((E, H), np.float32),
            "grasp": grasp,
            "width": width,
            "predict_s": t1 - t0,
            "ik_s": t2 - t1,
            "scene_predicted": False,
        }

    def act(self, observation):
        """One env step: ``(Action, info)``; resamples every ``execute_steps`` calls. info: ``replanned``,
        ``plan_step``, ``t`` and, on replans, ``plan`` (see :meth:`plan`), ``robot_flow`` (E, H, N_r, 3) (FK
        points of the plan minus the current points), ``scene_flow`` (zeros) and ``scene_index``."""
        obs = observation
        info: dict = {"t": int(getattr(obs, "t", 0)), "replanned": False}
        if self._plan is None or self._plan_step >= min(self.cfg.execute_steps, self._plan["q"].shape[1]):
            self._plan = self.plan(obs)
            self._plan_step = 0
            info["replanned"] = True
            info["plan"] = self._plan
            info["robot_flow"] = self._plan["pred_robot"] - np.asarray(obs.robot_points, np.float32)[:, None]
            info["scene_flow"] = np.zeros_like(self._plan["pred_scene"])
            info["scene_index"] = self._plan["scene_index"]
        i = self._plan_step
        action = Action(joint_targets=self._plan["q"][:, i], grasp=self._plan["grasp"][:, i])
        info["plan_step"] = i
        self._plan_step += 1
        self._prev = self._snapshot(obs)
        return action, info
