"""The closed-loop DefWAM policy (paper Sec. III-A: action extraction via IK; III-B: steering).

One interface for every method (:class:`Policy`): ``reset(observation, goal)`` then
``act(observation) -> (Action, info)`` once per 10 Hz env step, so rollout and evaluation code never branch
on the method (baselines implement the same two calls).

:class:`DefWAMPolicy`, every replanning step:

1. history: robot points and model scene points of the previous and current observation, frames
   [t-1, t] (at the first step after ``reset`` the reset frame is used twice: zero velocity);
2. predict H steps of robot and scene flow (or, with steering, K perturbed samples rolled D steps deep,
   see :mod:`defwam.policy.steering`, and the chosen sample's depth-0 flow);
3. IK targets ``P_t + flow_h`` for h = 1..H, solved by ``DLSIK`` warm-started from the current joints and
   then from each previous step's solution;
4. grasp (gripper only): the command of plan step h is read from the predicted gripper width's change over
   that step, w(t+h+1) - w(t+h) (w(t) observed): closing -> closed, opening -> open, no change -> closed
   iff w(t+h+1) < ``RobotConfig.grasp_threshold``. The command sent after frame t+h first shows in frame
   t+h+1, and a closing finger needs two frames to cross the threshold, so thresholding the width alone
   reads each grasp / release late (``grasp_rule="threshold"`` keeps that rule);
4b. multimodal predictors (``predict_modes``, the ``wta`` head): the first plan takes the most likely mode;
   later plans take, among modes with probability >= ``mode_min_prob``, the one whose robot path continues
   the previous plan best (``mode_select="consistent"``), so the gripper does not flip between beads;
5. receding horizon: the plan's first ``execute_steps`` (k) actions are executed, one per ``act`` call,
   then it replans from the newest observation.

Scene points for the model: ``num_scene_points`` particles (None = all). With full observations one seeded
index set is drawn at ``reset`` and kept; with partial views (``observation.visible`` not all True) the
set is redrawn at every replan among the particles visible at t (padded with repeats when too few), and
the same particles' positions at t-1 form the previous frame (as ``PlayDataset(visible_only=True)``).
The goal is subsampled once at ``reset`` to ``num_goal_points`` (None = all).
"""

from __future__ import annotations

import time
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from defwam.robot.ik import DLSIK
from defwam.sim.types import Action

from .config import PolicyConfig, SteeringConfig
from .steering import Predictor, steer

__all__ = ["Policy", "PolicyConfig", "DefWAMPolicy", "grasp_commands", "select_indices"]


@runtime_checkable
class Policy(Protocol):
    """The policy interface: ``reset(observation, goal)``; ``act(observation) -> (Action, info)``."""

    def reset(self, observation, goal: np.ndarray) -> None:
        ...

    def act(self, observation) -> tuple[Any, dict]:
        ...


def broadcast_goal(goal, E: int) -> np.ndarray:
    """A policy's goal as (E, N_g, 3) float32 from (N_g, 3) or (E, N_g, 3); ValueError on a bad shape or NaN."""
    g = np.asarray(goal, dtype=np.float32)
    if g.ndim == 2:
        g = np.broadcast_to(g, (E, *g.shape))
    if g.ndim != 3 or g.shape[0] != E or g.shape[2] != 3:
        raise ValueError(f"goal must be (N_g, 3) or (E={E}, N_g, 3), got {np.asarray(goal).shape}")
    if not np.all(np.isfinite(g)):
        raise ValueError("goal contains NaN or inf")
    return g


def grasp_commands(width, width_now, threshold: float, rule: str = "width-change", eps: float = 0.005):
    """Grasp command (E, H) bool of each plan step from predicted gripper widths.

    width: (E, H) predicted width (metres) at frames t+1 .. t+H; width_now: (E,) observed width at t.
    "width-change": step h closes when the width falls by more than ``eps`` from frame t+h to t+h+1, opens
    when it grows by more than ``eps``, else keeps closed iff the width at t+h+1 is below ``threshold``.
    "threshold": closed iff the width at t+h+1 is below ``threshold``.
    """
    closed = width < threshold
    if rule == "threshold":
        return closed
    before = torch.cat([width_now.reshape(-1, 1).to(width.dtype), width[:, :-1]], dim=1)
    d = width - before
    return torch.where(d < -eps, torch.ones_like(closed), torch.where(d > eps, torch.zeros_like(closed), closed))


def rng_state(rng: np.random.Generator) -> dict:
    """A numpy Generator's bit-generator state (plain ints and strings), for :func:`rng_from_state`."""
    return rng.bit_generator.state


def rng_from_state(state: dict) -> np.random.Generator:
    """The Generator whose state :func:`rng_state` gave (PCG64 / PCG64DXSM / Philox / SFC64 / MT19937 only)."""
    name = state.get("bit_generator") if isinstance(state, dict) else None
    if name not in ("PCG64", "PCG64DXSM", "Philox", "SFC64", "MT19937"):
        raise ValueError(f"unknown bit generator {name!r}")
    bg = getattr(np.random, name)()
    bg.state = state
    return np.random.Generator(bg)


def select_indices(rng: np.random.Generator, candidates: np.ndarray, k: int | None) -> np.ndarray:
    """k particle indices among ``candidates``: sorted subset without replacement, or all plus repeats."""
    n = len(candidates)
    if k is None:
        return np.asarray(candidates, dtype=np.int64)
    if n == 0:
        raise ValueError("no candidate points to select from")
    if n >= k:
        return np.sort(rng.choice(candidates, size=k, replace=False)).astype(np.int64)
    return np.concatenate([candidates, rng.choice(candidates, size=k - n, replace=True)]).astype(np.int64)


class DefWAMPolicy:
    """Closed-loop DefWAM (or any :class:`~defwam.policy.steering.Predictor`) policy for E environments.

    predictor: object with ``predict(robot_hist, scene_hist, goal)`` (e.g. ``DefWAM`` in eval mode).
    robot: the ``defwam.robot.RobotModel`` whose points the environment observes.
    cfg: :class:`PolicyConfig`.
    ik: a ``defwam.robot.DLSIK`` (default: ``DLSIK(robot)`` with its default ``IKConfig``).
    steering / device: shortcuts overriding ``cfg`` (``steering`` given -> ``cfg.steer = True``).
    """

    def __init__(self, predictor: Predictor, robot, cfg: PolicyConfig | None = None, ik=None, *,
                 steering: SteeringConfig | None = None, device: str | None = None):
        self.predictor = predictor
        cfg = cfg or PolicyConfig()
        if steering is not None or device is not None:  # keyword shortcuts (the app uses them)
            d = cfg.to_dict()
            if steering is not None:
                d["steer"], d["steering"] = True, steering.to_dict()
            if device is not None:
                d["device"] = str(device)
            cfg = PolicyConfig.from_dict(d)
        self.cfg = cfg
        self.device = torch.device(self.cfg.device)
        if torch.device(getattr(robot, "device", "cpu")) != self.device or getattr(robot, "dtype", torch.float32) != torch.float32:
            # RobotModel.to() works in place; build our own float32 copy on our device so a robot shared with
            # the env (the Env keeps a float64 CPU one) stays as it is
            robot = type(robot)(robot.cfg, device=self.device, dtype=torch.float32)
        self.robot = robot
        if ik is None:
            ik = DLSIK(self.robot)
        self.ik = ik
        self.is_gripper = self.robot.kind == "gripper"
        self._gen = torch.Generator().manual_seed(int(self.cfg.steering.seed))
        self._goal_model: torch.Tensor | None = None
        self._plan: dict | None = None

    # ------------------------------------------------------------------ interface
    def reset(self, observation, goal: np.ndarray) -> None:
        """Start an episode. observation: the env's reset Observation (E envs); goal: (N_g, 3) or (E, N_g, 3)."""
        obs = observation
        E = obs.robot_points.shape[0]
        g = broadcast_goal(goal, E)
        self._rng = np.random.default_rng(int(self.cfg.seed))
        self._gen = torch.Generator().manual_seed(int(self.cfg.steering.seed))
        gidx = select_indices(self._rng, np.arange(g.shape[1]), self.cfg.num_goal_points)
        self._goal_np = np.ascontiguousarray(g[:, gidx])
        self._goal_model = torch.from_numpy(self._goal_np).to(self.device)
        N_s = obs.scene_points.shape[1]
        if self.cfg.subgoal_distance:
            if self.cfg.num_goal_points is not None or self.cfg.num_scene_points is not None or g.shape[1] != N_s:
                raise ValueError(f"PolicyConfig.subgoal_distance needs one goal point per scene particle and every "
                                 f"particle (goal {g.shape[1]} points, scene {N_s}; num_goal_points "
                                 f"{self.cfg.num_goal_points}, num_scene_points {self.cfg.num_scene_points})")
        self._full_index = np.stack([select_indices(self._rng, np.arange(N_s), self.cfg.num_scene_points) for _ in range(E)])
        self._prev_robot = np.array(obs.robot_points, dtype=np.float32, copy=True)
        self._prev_scene = np.array(obs.scene_points, dtype=np.float32, copy=True)
        self._plan = None
        self._mode = None
        self.num_envs = E

    @property
    def goal_model(self) -> np.ndarray:
        """(E, G, 3) the subsampled goal the model sees."""
        return self._goal_np

    def loop_state(self) -> dict:
        """The episode state a resumed rollout needs (``defwam.rollout.resume``): random generators, subsampled
        goal and scene indices, the previous frame, the current plan and its step, the chosen mode."""
        if self._goal_model is None:
            raise RuntimeError("call reset(observation, goal) first")
        return {"rng": rng_state(self._rng), "gen": self._gen.get_state().numpy().copy(), "goal": self._goal_np,
                "full_index": self._full_index, "prev_robot": self._prev_robot, "prev_scene": self._prev_scene,
                "plan": self._plan, "plan_step": int(getattr(self, "_plan_step", 0)),
                "mode": None if self._mode is None else self._mode.cpu().numpy(), "num_envs": int(self.num_envs)}

    def load_loop_state(self, state: dict) -> None:
        """Continue the episode saved by :meth:`loop_state` (after :meth:`reset` with the same goal)."""
        self._rng = rng_from_state(state["rng"])
        self._gen = torch.Generator()
        self._gen.set_state(torch.from_numpy(np.asarray(state["gen"], np.uint8).copy()))
        self._goal_np = np.ascontiguousarray(state["goal"], np.float32)
        self._goal_model = torch.from_numpy(self._goal_np).to(self.device)
        self._full_index = np.asarray(state["full_index"], np.int64)
        self._prev_robot = np.array(state["prev_robot"], np.float32, copy=True)
        self._prev_scene = np.array(state["prev_scene"], np.float32, copy=True)
        self._plan = state["plan"]
        self._plan_step = int(state["plan_step"])
        self._mode = None if state["mode"] is None else torch.as_tensor(np.asarray(state["mode"])).to(self.device)
        self.num_envs = int(state["num_envs"])

    def model_goal(self, observation) -> torch.Tensor:
        """(E, G, 3) the goal the model is given at ``observation``: the goal, or with ``cfg.subgoal_distance``
        the goal pulled toward the current particles (point i toward particle i) so that its mean per-point
        distance to them is at most that distance."""
        d_max = self.cfg.subgoal_distance
        if not d_max:
            return self._goal_model
        s = torch.from_numpy(np.asarray(observation.scene_points, dtype=np.float32)).to(self.device)
        d = self._goal_model - s
        mean = d.norm(dim=-1).mean(dim=1).clamp(min=1e-9)  # (E,)
        f = (float(d_max) / mean).clamp(max=1.0)[:, None, None]
        return s + f * d

    def _scene_index(self, obs) -> np.ndarray:
        vis = np.asarray(obs.visible, dtype=bool)
        if vis.all():
            return self._full_index
        out = []
        for e in range(vis.shape[0]):
            cand = np.flatnonzero(vis[e])
            if cand.size == 0:
                cand = np.arange(vis.shape[1])
            k = self.cfg.num_scene_points if self.cfg.num_scene_points is not None else vis.shape[1]
            out.append(select_indices(self._rng, cand, k))
        return np.stack(out)

    def _history(self, obs):
        """(scene_index (E, S), robot_hist (E, 2, N_r, 3), scene_hist (E, 2, S, 3)) the model sees at ``obs``:
        frames [t-1, t] (the reset frame twice right after ``reset``), S model scene points."""
        if self._goal_model is None:
            raise RuntimeError("call reset(observation, goal) before act / plan / preview")
        E = obs.robot_points.shape[0]
        if E != self.num_envs:
            raise ValueError(f"observation has {E} environments, reset had {self.num_envs}")
        dev = self.device
        sidx = self._scene_index(obs)
        ar = np.arange(E)[:, None]
        cur_r = torch.from_numpy(np.asarray(obs.robot_points, dtype=np.float32)).to(dev)
        prev_r = torch.from_numpy(self._prev_robot).to(dev)
        cur_s = torch.from_numpy(np.asarray(obs.scene_points, dtype=np.float32)[ar, sidx]).to(dev)
        prev_s = torch.from_numpy(self._prev_scene[ar, sidx]).to(dev)
        return sidx, torch.stack([prev_r, cur_r], 1), torch.stack([prev_s, cur_s], 1)

    def preview(self, observation, steering: SteeringConfig | None = None) -> list[dict]:
        """The K steering futures the policy would imagine at ``observation`` (its history and subsampled points,
        as :meth:`plan` sees them), without acting: no IK, no state change (the offsets come from a generator
        seeded with ``steering.seed``, so the same call gives the same futures). ``steering`` defaults to
        ``cfg.steering``. Returns one dict per env: :meth:`SteeringResult.info` (``imagined_robot (K, D, H, N_r,
        3)``, ``imagined_scene (K, D, H, S, 3)``, ``robot_collision``, ``scene_collision``, ``chosen``,
        ``fallback``, ``collision_count``, ``deltas``) plus ``scene_index (S,)``. The app's live preview."""
        cfg = steering or self.cfg.steering
        sidx, robot_hist, scene_hist = self._history(observation)
        E = robot_hist.shape[0]
        obst = [np.asarray(observation.obstacle_points[e], dtype=np.float32).reshape(-1, 3) for e in range(E)]
        with torch.no_grad():
            res = steer(self.predictor, robot_hist, scene_hist, self.model_goal(observation), obst, cfg,
                        torch.Generator().manual_seed(int(cfg.seed)))
        return [dict(res.info(e), scene_index=sidx[e]) for e in range(E)]

    def plan(self, observation) -> dict:
        """Predict and solve IK from ``observation`` (no state change except the steering generator).

        Returns a dict of numpy arrays (leading E): ``pred_robot`` (E, H, N_r, 3) IK targets,
        ``pred_scene`` (E, H, S, 3), ``scene_index`` (E, S), ``q`` (E, H, dof), ``grasp`` (E, H) bool,
        ``width`` (E, H) (NaN for the paddle), ``ik_error`` (E, H), ``predict_s``, ``ik_s`` floats, and with
        steering ``steering``: list of E :meth:`SteeringResult.info` dicts.
        """
        obs = observation
        dev = self.device
        sidx, robot_hist, scene_hist = self._history(obs)
        E = robot_hist.shape[0]
        cur_r, cur_s = robot_hist[:, 1], scene_hist[:, 1]
        t0 = time.perf_counter()
        steer_info = None
        mode_info = None
        goal = self.model_goal(obs)
        with torch.no_grad():
            if self.cfg.steer:
                obst = [np.asarray(obs.obstacle_points[e], dtype=np.float32) for e in range(E)]
                res = steer(self.predictor, robot_hist, scene_hist, goal, obst, self.cfg.steering, self._gen)
                r_flow, s_flow = res.robot_flow, res.scene_flow
                steer_info = [res.info(e) for e in range(E)]
            elif self._multimodal():
                r_flow, s_flow, mode_info = self._predict_mode(robot_hist, scene_hist, cur_r, goal)
            else:
                r_flow, s_flow = self.predictor.predict(robot_hist, scene_hist, goal)
            if dev.type == "cuda":
                torch.cuda.synchronize(dev)
            t1 = time.perf_counter()
            targets = cur_r[:, None] + r_flow.to(cur_r.dtype)
            if self.cfg.min_robot_z is not None:  # table constraint: lift a step's targets out of the table
                lift = (float(self.cfg.min_robot_z) - targets[..., 2].amin(dim=2)).clamp(min=0.0)  # (E, H)
                targets = targets + torch.stack([torch.zeros_like(lift), torch.zeros_like(lift), lift], -1)[:, :, None]
            pred_scene = cur_s[:, None] + s_flow.to(cur_s.dtype)
            q0 = torch.from_numpy(np.asarray(obs.joints, dtype=np.float32)).to(dev)
            ik = self.ik.solve(targets, q0)
            H = targets.shape[1]
            if self.is_gripper:
                width = self.robot.gripper_width(targets.reshape(E * H, *targets.shape[2:])).reshape(E, H)
                grasp = grasp_commands(width, self.robot.gripper_width(cur_r), float(self.robot.cfg.grasp_threshold),
                                       self.cfg.grasp_rule, float(self.cfg.grasp_change_eps))
            else:
                width = torch.full((E, H), float("nan"), device=dev)
                grasp = torch.zeros(E, H, dtype=torch.bool, device=dev)
            if dev.type == "cuda":
                torch.cuda.synchronize(dev)
            t2 = time.perf_counter()
        out = {
            "pred_robot": targets.cpu().numpy().astype(np.float32),
            "pred_scene": pred_scene.cpu().numpy().astype(np.float32),
            "scene_index": sidx.astype(np.int64),
            "q": ik.q.cpu().numpy().astype(np.float32),
            "ik_error": ik.point_error.cpu().numpy().astype(np.float32),
            "grasp": grasp.cpu().numpy().astype(bool),
            "width": width.cpu().numpy().astype(np.float32),
            "predict_s": t1 - t0,
            "ik_s": t2 - t1,
        }
        if goal is not self._goal_model:
            out["model_goal"] = goal.cpu().numpy().astype(np.float32)  # (E, G, 3) the sub-goal of this plan
        if steer_info is not None:
            out["steering"] = steer_info
        if mode_info is not None:
            out.update(mode_info)
        return out

    def _multimodal(self) -> bool:
        cfg = getattr(self.predictor, "cfg", None)
        return hasattr(self.predictor, "predict_modes") and int(getattr(cfg, "modes", 1)) > 1

    def _predict_mode(self, robot_hist, scene_hist, cur_r, goal=None):
        """All modes -> the chosen one per env: (robot_flow (E,H,N_r,3), scene_flow (E,H,S,3), info)."""
        goal = self._goal_model if goal is None else goal
        out = self.predictor.predict_modes(robot_hist, scene_hist, goal)
        rf, sf, logits = out["robot_flow"], out["scene_flow"], out["mode_logits"]  # (E, K, H, N, 3)
        E, K = logits.shape
        prob = torch.softmax(logits.float(), dim=1)
        mode = prob.argmax(dim=1)
        prev = self._plan
        if self.cfg.mode_select == "consistent" and prev is not None and self._mode is not None:
            s = int(self._plan_step)  # plan steps executed since the previous plan
            H = rf.shape[2]
            if s < H:
                old = torch.as_tensor(prev["pred_robot"][:, s:], device=rf.device)  # (E, H-s, N_r, 3)
                new = cur_r[:, None, None] + rf[:, :, : H - s]  # (E, K, H-s, N_r, 3)
                cost = (new - old[:, None]).norm(dim=-1).mean(dim=(2, 3))  # (E, K) metres
                allowed = (prob >= float(self.cfg.mode_min_prob)) | (torch.arange(K, device=rf.device)[None] == mode[:, None])
                mode = cost.masked_fill(~allowed, float("inf")).argmin(dim=1)
        info = {}
        if self.cfg.mode_switch_margin is not None:
            # predicted scene at the plan's end per mode -> symmetric Chamfer to the goal (E, K)
            end = scene_hist[:, 1][:, None] + sf[:, :, -1]  # (E, K, S, 3)
            g = goal[:, None].expand(-1, K, -1, -1)
            dd = torch.cdist(end.reshape(E * K, *end.shape[2:]).float(), g.reshape(E * K, *g.shape[2:]).float())
            pd = 0.5 * (dd.min(dim=2).values.mean(dim=1) + dd.min(dim=1).values.mean(dim=1)).view(E, K)
            allowed = (prob >= float(self.cfg.mode_min_prob)) | (torch.arange(K, device=rf.device)[None] == mode[:, None])
            best = pd.masked_fill(~allowed, float("inf")).argmin(dim=1)
            ar = torch.arange(E, device=rf.device)
            switch = pd[ar, best] < pd[ar, mode] - float(self.cfg.mode_switch_margin)
            mode = torch.where(switch, best, mode)
            info["mode_pred_distance"] = pd.cpu().numpy().astype(np.float32)
        self._mode = mode
        ar = torch.arange(E, device=rf.device)
        info.update({"mode": mode.cpu().numpy().astype(np.int64), "mode_prob": prob.cpu().numpy().astype(np.float32)})
        return rf[ar, mode], sf[ar, mode], info

    def act(self, observation):
        """One env step: returns ``(Action, info)``; replans every ``execute_steps`` calls.

        info: ``replanned`` (bool), ``plan_step`` (int, index into the current plan), ``t`` (obs.t) and, on
        replanning steps, ``plan`` (the dict of :meth:`plan`, all environments), ``robot_flow`` (E, H, N_r, 3)
        and ``scene_flow`` (E, H, S, 3) predicted flows, ``scene_index`` (E, S) (which particles the S
        model points are) and, with steering, ``steering``: environment 0's :meth:`SteeringResult.info`.
        """
        obs = observation
        info: dict = {"t": int(getattr(obs, "t", 0)), "replanned": False}
        if self._plan is None or self._plan_step >= min(self.cfg.execute_steps, self._plan["q"].shape[1]):
            self._plan = self.plan(obs)
            self._plan_step = 0
            info["replanned"] = True
            info["plan"] = self._plan
            # convenience views of environment 0 (the app's inspector reads these)
            info["robot_flow"] = self._plan["pred_robot"] - np.asarray(obs.robot_points, np.float32)[:, None]
            ar = np.arange(self._plan["scene_index"].shape[0])[:, None]
            info["scene_flow"] = self._plan["pred_scene"] - np.asarray(obs.scene_points, np.float32)[ar, self._plan["scene_index"]][:, None]
            info["scene_index"] = self._plan["scene_index"]
            if "steering" in self._plan:
                info["steering"] = self._plan["steering"][0]
        i = self._plan_step
        action = Action(joint_targets=self._plan["q"][:, i], grasp=self._plan["grasp"][:, i])
        info["plan_step"] = i
        self._plan_step += 1
        self._prev_robot = np.array(obs.robot_points, dtype=np.float32, copy=True)
        self._prev_scene = np.array(obs.scene_points, dtype=np.float32, copy=True)
        return action, info
