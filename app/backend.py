"""The app's only door to the library: simulator, robot, model and policy (``defwam.*``).

:class:`Backend` answers what the service needs: per-task facts (particle count, robot kind, preset
settings), initial states, the checkpoint list, closed-loop rollouts (with progress callbacks and
cancellation between steps), and one-shot "imagine" previews (the K steering futures from a state, used by
the UI right after a goal edit). Environments, robot models and loaded checkpoints are cached.

Rollouts are ``defwam.rollout.RolloutRecord`` objects (run by ``defwam.rollout.run_rollout``); their array
layout is documented in ``defwam/rollout/record.py`` and read for display by :mod:`app.timeline`.
"""

from __future__ import annotations

import functools
import json
import threading
from pathlib import Path
from typing import Callable

import numpy as np



SAND_BOX_MARGIN = 0.01


class SceneRejected(ValueError):
    """``Env.reset`` refused a scene_config (the service maps it to HTTP 422)."""


def task_compatible(task: str, checkpoint_task: str | None) -> bool:
    """Can a checkpoint trained for ``checkpoint_task`` drive ``task``? The same task, a rope checkpoint on
    rope-hang (same robot, same particle count), or an unknown task (no ``task`` in config.json: it cannot be
    checked, so it is allowed and fails in the worker if it does not fit)."""
    return checkpoint_task is None or checkpoint_task == task or (task == "rope-hang" and checkpoint_task == "rope")


class Backend:
    """Adapter over ``defwam.sim`` / ``defwam.robot`` / ``defwam.model`` / ``defwam.policy``.

    Args:
        device: torch / warp device for rollouts ("cpu", "cuda").
        torch_threads: ``torch.set_num_threads`` in each thread that runs rollout / preview work (default 1:
            on a shared 2-core machine more threads made a 60-step rope rollout 30x slower); 0 or None leaves
            torch's own setting.
    """

    def __init__(self, device: str = "cpu", torch_threads: int | None = 1) -> None:
        if torch_threads is not None and int(torch_threads) < 0:
            raise ValueError(f"torch_threads must be >= 0, got {torch_threads}")
        self.device = device
        self.torch_threads = torch_threads
        self._lock = threading.RLock()
        self._local = threading.local()
        self._models: dict[str, tuple[object, dict]] = {}
        self._robots: dict[str, object] = {}
        self._reset_envs: dict[str, object] = {}
        self._reset_lock = threading.Lock()

    # --- facts about tasks -----------------------------------------------------------------------------
    @functools.lru_cache(maxsize=8)
    def task_info(self, task: str) -> dict:
        """num_particles, robot kind, and preset keyword arguments (rope length / sand box) for ``task``."""
        from defwam.sim.config import EnvConfig

        cfg = EnvConfig(task=task)
        if task == "granular":
            g = cfg.granular
            (x0, x1), (y0, y1), (z0, z1) = g.tray_bounds
            box = np.array([[x0 + SAND_BOX_MARGIN, y0 + SAND_BOX_MARGIN, z0], [x1 - SAND_BOX_MARGIN, y1 - SAND_BOX_MARGIN, min(z1, 0.4)]])
            spacing = float((g.dx**3 / g.particles_per_cell) ** (1 / 3))
            kw = {"grain_spacing": spacing, "size": float(min(x1 - x0, y1 - y0) - 2 * SAND_BOX_MARGIN), "box": box.tolist(),
                  "center": (float(g.tray_center[0]), float(g.tray_center[1]))}
            return {"num_particles": int(g.num_particles), "robot": cfg.robot_kind, "preset_kwargs": kw,
                    "particle_radius": spacing / 2}
        r = cfg.rope
        kw = {"rope_length": float(r.length), "bead_radius": float(r.radius)}
        return {"num_particles": int(r.num_particles), "robot": cfg.robot_kind, "preset_kwargs": kw,
                "particle_radius": float(r.radius)}

    @functools.lru_cache(maxsize=8)
    def scene_facts(self, task: str) -> dict:
        """What ``scene_config`` may hold for ``task`` (see :func:`app.schemas.validate_scene_config`): allowed
        keys, rope shapes / sand piles, particle count, robot dof and joint limits, the workspace box and where
        explicit particles may lie (workspace for ropes, the sand tray for granular), stand ranges (m)."""
        from defwam.sim.config import WORKSPACE, EnvConfig
        from defwam.sim.scenes import PILE_SHAPES, ROPE_SHAPES

        cfg = EnvConfig(task=task)
        info = self.task_info(task)
        rm = self.robot(info["robot"])
        ws = np.array(WORKSPACE, dtype=np.float64).T  # (2, 3)
        keys = ["particles", "q"] + (["pile"] if task == "granular" else ["shape", "center", "yaw"])
        if task == "rope-hang":
            keys.append("stand")
        if task == "granular":
            (x0, x1), (y0, y1), (z0, z1) = cfg.granular.tray_bounds
            pbox = [[x0, y0, z0], [x1, y1, z1]]
        else:
            from app.schemas import SCENE_MARGIN

            pbox = (ws + np.array([[-SCENE_MARGIN, -SCENE_MARGIN, 0.0], [SCENE_MARGIN, SCENE_MARGIN, 0.0]])).tolist()
        return {"keys": keys, "shapes": list(ROPE_SHAPES) + ["random"], "piles": list(PILE_SHAPES) + ["random"],
                "num_particles": info["num_particles"], "dof": int(rm.dof),
                "q_lower": rm.lower.numpy().astype(np.float64).tolist(), "q_upper": rm.upper.numpy().astype(np.float64).tolist(),
                "workspace": ws.tolist(), "particle_box": pbox,
                "stand": {"height": (0.05, 0.35), "peg_length": (0.03, 0.2)}}  # as checked by defwam.sim.scenes.make_stand

    # --- environments and robots -----------------------------------------------------------------------
    def _env(self, task: str):
        """A per-thread cached single environment for ``task`` (environments are not thread-safe)."""
        envs = getattr(self._local, "envs", None)
        if envs is None:
            envs = self._local.envs = {}
        if task not in envs:
            from defwam.sim import make_env

            envs[task] = make_env(task, num_envs=1, device=self.device)
        return envs[task]

    def robot(self, kind: str):
        with self._lock:
            if kind not in self._robots:
                from defwam.robot import RobotConfig, RobotModel

                self._robots[kind] = RobotModel(RobotConfig(kind=kind))
            return self._robots[kind]

    def initial_state(self, task: str, seed: int, scene_config: dict | None) -> dict:
        """Reset the simulator: ``{"arrays": {...}, "obstacles": [dict], "robot": {kind, joint_names}}``.

        Uses one shared environment per task under a lock (UI callbacks run on many pool threads; rollouts
        keep their own per-worker environments)."""
        with self._reset_lock:
            if task not in self._reset_envs:
                from defwam.sim import make_env

                self._reset_envs[task] = make_env(task, num_envs=1, device=self.device)
            env = self._reset_envs[task]
            try:
                obs = env.reset(int(seed), scene_config=scene_config)
            except (ValueError, TypeError, IndexError, KeyError) as exc:  # the simulator refuses this scene
                raise SceneRejected(f"scene_config refused by the simulator: {exc}"[:500]) from None
            obstacles = self.obstacles(env)
        arrays = {
            "scene_points": obs.scene_points[0].astype(np.float32),
            "robot_points": obs.robot_points[0].astype(np.float32),
            "obstacle_points": obs.obstacle_points[0].astype(np.float32).reshape(-1, 3),
            "joints": obs.joints[0].astype(np.float32),
        }
        return {"arrays": arrays, "obstacles": obstacles, "robot": self.robot_meta(task)}

    def robot_meta(self, task: str) -> dict:
        kind = self.task_info(task)["robot"]
        rm = self.robot(kind)
        return {"kind": kind, "joint_names": list(rm.joint_names), "urdf": str(rm.urdf_path)}

    @staticmethod
    def obstacles(env) -> list[dict]:
        obs = getattr(env, "obstacles", None)
        if obs is None:
            return []
        if callable(obs):
            obs = obs()
        if obs and isinstance(obs[0], (list, tuple)):  # per-environment lists
            obs = obs[0]
        out = []
        for o in obs or []:
            d = o.to_dict() if hasattr(o, "to_dict") else dict(o)
            out.append(json.loads(json.dumps(d, default=lambda v: np.asarray(v).tolist())))
        return out

    # --- checkpoints -----------------------------------------------------------------------------------
    def list_checkpoints(self, root: Path, task: str | None = None) -> list[dict]:
        """Checkpoint directories under ``root`` and one level below (e.g. ``rope/checkpoint_best`` as written
        by ``defwam train``): name (relative path), path, task (from config.json), mtime. Order: exact task
        match first, then ``checkpoint_best`` before others, then newest."""
        root = Path(root)
        if not root.is_dir():
            return []
        cands = []
        for d in sorted(root.iterdir()):
            if not d.is_dir() or d.name.startswith("."):
                continue
            if (d / "config.json").is_file():
                cands.append(d)
            else:
                cands.extend(c for c in sorted(d.iterdir()) if c.is_dir() and not c.name.startswith(".") and (c / "config.json").is_file())
        out = []
        for d in cands:
            info = _read_ckpt_info(d)
            if info is None:
                continue
            t = info.get("task")
            if task is not None and not task_compatible(task, t):
                continue
            out.append({"name": d.relative_to(root).as_posix(), "path": str(d), "task": t, "mtime": d.stat().st_mtime,
                        "preset": info.get("preset")})
        out.sort(key=lambda c: (c["task"] != task, Path(c["path"]).name != "checkpoint_best", -c["mtime"]))
        return out

    def checkpoint_info(self, path: Path) -> dict | None:
        """``{"task", "preset"}`` of a checkpoint directory (from its config.json), or None if it is not one."""
        return _read_ckpt_info(Path(path))

    def model(self, path: Path):
        """Load (cached by path + mtime) a checkpoint with ``defwam.model.load_checkpoint``."""
        key = f"{Path(path).resolve()}@{Path(path).stat().st_mtime}"
        with self._lock:
            if key not in self._models:
                from defwam.model import load_checkpoint

                model, info = load_checkpoint(str(path), device=self.device)
                model.eval()
                self._models[key] = (model, info)
            return self._models[key]

    # --- rollouts --------------------------------------------------------------------------------------
    def _threads(self) -> None:
        if self.torch_threads:
            import torch

            torch.set_num_threads(self.torch_threads)

    def make_policy(self, task: str, checkpoint: Path, steering: dict, seed: int):
        """A ``defwam.policy.DefWAMPolicy`` for ``task`` with the (cached) checkpoint and steering settings."""
        from defwam.policy import DefWAMPolicy, PolicyConfig, SteeringConfig
        from defwam.policy.policy import find_key

        model, info = self.model(checkpoint)
        robot = self.robot(self.task_info(task)["robot"])
        steer = bool(steering.get("enabled"))
        scfg = SteeringConfig(samples=int(steering.get("num_samples", 8)), sigma=float(steering.get("sigma", 0.01)),
                              depth=int(steering.get("depth", 2)), seed=int(seed))
        cfg = PolicyConfig(num_scene_points=find_key(info, "num_scene_points"), num_goal_points=find_key(info, "num_goal_points"),
                           steer=steer, steering=scfg, seed=int(seed), device=self.device)
        return DefWAMPolicy(model, robot, cfg)

    def rollout(self, *, task: str, seed: int, scene_config: dict | None, goal: np.ndarray, max_steps: int,
                steering: dict, checkpoint: Path, on_step: Callable[[int], None]):
        """Run one closed-loop rollout with ``defwam.rollout.run_rollout``; returns its ``RolloutRecord``.

        ``on_step(t)`` is called after every env step (it may raise to cancel the rollout). The run uses the
        full step budget (no early stop) so timelines of one batch line up.
        """
        from defwam.rollout import RolloutConfig, run_rollout

        self._threads()
        env = self._env(task)
        policy = self.make_policy(task, checkpoint, steering, seed)
        rec = run_rollout(env, policy, np.asarray(goal, dtype=np.float32), task=task,
                          cfg=RolloutConfig(max_steps=int(max_steps), patience=0), seed=int(seed),
                          scene_config=scene_config or None,
                          config={"checkpoint": str(checkpoint)},
                          callback=lambda step, obs, info: on_step(step + 1))
        return rec

    def imagine(self, *, task: str, checkpoint: Path, state: dict[str, np.ndarray], goal: np.ndarray,
                steering: dict, seed: int = 0) -> dict[str, np.ndarray]:
        """The K imagined futures from a static state (history = the same frame twice), for UI previews.

        The scene and goal are subsampled (seeded, as the policy does) to the checkpoint's training
        ``num_scene_points`` / ``num_goal_points`` when it has them. Returns ``SteeringResult.info(0)``:
        ``imagined_scene (K, D, H, S, 3)``, ``imagined_robot``, ``scene_collision (K, D, H, S)``,
        ``robot_collision``, ``chosen``, ``fallback``, ``collision_count``, plus ``scene_index (S,)``.
        """
        import torch
        from defwam.policy import SteeringConfig, steer
        from defwam.policy.policy import find_key, select_indices

        self._threads()
        model, info = self.model(checkpoint)
        dev = torch.device(self.device)
        rng = np.random.default_rng(int(seed))
        scene = np.asarray(state["scene_points"], dtype=np.float32)
        goal = np.asarray(goal, dtype=np.float32)
        gidx = select_indices(rng, np.arange(len(goal)), find_key(info, "num_goal_points"))
        sidx = select_indices(rng, np.arange(len(scene)), find_key(info, "num_scene_points"))
        r = torch.as_tensor(state["robot_points"], dtype=torch.float32, device=dev)
        s = torch.as_tensor(scene[sidx], device=dev)
        g = torch.as_tensor(goal[gidx], device=dev)[None]
        obst = np.asarray(state.get("obstacle_points", np.zeros((0, 3))), dtype=np.float32).reshape(-1, 3)
        cfg = SteeringConfig(samples=int(steering.get("num_samples", 8)), sigma=float(steering.get("sigma", 0.01)),
                             depth=int(steering.get("depth", 2)), seed=int(seed))
        with torch.no_grad():
            res = steer(model, torch.stack([r, r])[None], torch.stack([s, s])[None], g, [obst], cfg)
        out = res.info(0)
        out["scene_index"] = sidx
        return out


def _find(d, key: str):
    """First non-dict value of ``key`` in a nested dict (breadth-first), or None."""
    todo = [d]
    while todo:
        cur = todo.pop(0)
        if isinstance(cur, dict):
            if key in cur and not isinstance(cur[key], dict):
                return cur[key]
            todo.extend(v for v in cur.values() if isinstance(v, dict))
    return None


def _read_ckpt_info(d: Path) -> dict | None:
    """Task / preset of a checkpoint directory (config.json + model.safetensors), or None if it is not one."""
    cfg = d / "config.json"
    if not cfg.is_file() or not (d / "model.safetensors").is_file():
        return None
    try:
        info = json.loads(cfg.read_text())
    except (OSError, json.JSONDecodeError):
        return {"task": None, "preset": None, "broken": True}
    return {"task": _find(info, "task"), "preset": _find(info.get("model_config", {}), "preset")}


__all__ = ["Backend", "SceneRejected", "task_compatible"]

