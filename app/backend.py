"""The app's only door to the library: simulator, robot, model and policy (``defwam.*``).

:class:`Backend` answers what the service needs: per-task facts (particle count, robot kind, preset
settings), initial states, the checkpoint list, closed-loop rollouts (with progress callbacks and
cancellation between steps), and one-shot "imagine" previews (the K steering futures from a state, used by
the UI right after a goal edit). Environments, robot models and loaded checkpoints are cached.

Rollout arrays (what a session's ``rollouts/<rid>.npz`` holds; T = executed steps, K samples, F = D*H
imagined frames per sample):

- ``scene (T+1, N_s, 3) float32``, ``robot (T+1, N_r, 3) float32``, ``joints (T+1, dof) float32``,
  ``grasp (T+1,) bool`` - executed frames 0..T (frame 0 = the reset state), metres.
- ``actions (T, dof) float32`` joint targets sent at step t; ``action_grasp (T,) bool``.
- ``goal (N_s, 3) float32``; ``obstacle_points (N_o, 3) float32``.
- ``goal_distance (T+1,) float32`` Chamfer (mean convention, m) of the scene to the goal per frame;
  ``l2 (T+1,)`` per-particle L2 (rope tasks; NaN for sand).
- ``imagined_scene (T, K, F, N_s, 3) float16``, ``imagined_robot (T, K, F, N_r, 3) float16`` - the
  imagined futures computed at step t (absolute points; frame f = depth f // H, horizon step f % H + 1).
- ``scene_collision (T, K, F, N_s) bool``, ``robot_collision (T, K, F, N_r) bool``; ``chosen (T,) int16``
  executed sample; ``fallback (T,) bool`` every sample collided.
"""

from __future__ import annotations

import functools
import json
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np



SAND_BOX_MARGIN = 0.01


def _chamfer(a: np.ndarray, b: np.ndarray) -> float:
    from scipy.spatial import cKDTree

    da, _ = cKDTree(b).query(a)
    db, _ = cKDTree(a).query(b)
    return float((da.mean() + db.mean()) / 2)


def goal_distances(scene: np.ndarray, goal: np.ndarray, rope: bool) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame Chamfer (mean) and per-particle L2 ``(T,)`` of ``scene (T, N, 3)`` to ``goal (N, 3)``."""
    ch = np.array([_chamfer(s, goal) for s in scene], dtype=np.float32)
    if rope:
        l2 = np.linalg.norm(scene - goal[None], axis=-1).mean(axis=-1).astype(np.float32)
    else:
        l2 = np.full(len(scene), np.nan, dtype=np.float32)
    return ch, l2


class Backend:
    """Adapter over ``defwam.sim`` / ``defwam.robot`` / ``defwam.model`` / ``defwam.policy``.

    Args:
        device: torch / warp device for rollouts ("cpu", "cuda").
        torch_threads: if set, ``torch.set_num_threads`` for rollout work.
    """

    def __init__(self, device: str = "cpu", torch_threads: int | None = None) -> None:
        self.device = device
        self.torch_threads = torch_threads
        self._lock = threading.RLock()
        self._local = threading.local()
        self._models: dict[str, tuple[object, dict]] = {}
        self._robots: dict[str, object] = {}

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
        """Reset the simulator: ``{"arrays": {...}, "obstacles": [dict], "robot": {kind, joint_names}}``."""
        env = self._env(task)
        obs = env.reset(int(seed), scene_config=scene_config)
        arrays = {
            "scene_points": obs.scene_points[0].astype(np.float32),
            "robot_points": obs.robot_points[0].astype(np.float32),
            "obstacle_points": obs.obstacle_points[0].astype(np.float32).reshape(-1, 3),
            "joints": obs.joints[0].astype(np.float32),
        }
        return {"arrays": arrays, "obstacles": self.obstacles(env), "robot": self.robot_meta(task)}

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
        """Checkpoint directories under ``root`` (newest first): name, path, task (from their JSON), mtime."""
        root = Path(root)
        if not root.is_dir():
            return []
        out = []
        for d in root.iterdir():
            if not d.is_dir() or d.name.startswith("."):
                continue
            info = _read_ckpt_info(d)
            if info is None:
                continue
            t = info.get("task")
            if task is not None and t is not None and t != task and not (task == "rope-hang" and t == "rope"):
                continue
            out.append({"name": d.name, "path": str(d), "task": t, "mtime": d.stat().st_mtime,
                        "preset": info.get("preset")})
        # exact task match first, then newest
        out.sort(key=lambda c: (c["task"] != task, -c["mtime"]))
        return out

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
        """A ``defwam.policy.DefWAMPolicy`` for ``task`` with the checkpoint and steering settings."""
        from defwam.policy import DefWAMPolicy, SteeringConfig

        model, _ = self.model(checkpoint)
        robot = self.robot(self.task_info(task)["robot"])
        steer = None
        if steering.get("enabled"):
            steer = SteeringConfig(samples=int(steering["num_samples"]), sigma=float(steering["sigma"]),
                                   depth=int(steering["depth"]), seed=int(seed))
        return DefWAMPolicy(model, robot, steering=steer, device=self.device)

    def rollout(self, *, task: str, seed: int, scene_config: dict | None, goal: np.ndarray, max_steps: int,
                steering: dict, checkpoint: Path, on_step: Callable[[int], None]) -> tuple[dict, dict]:
        """Run one closed-loop rollout; ``on_step(t)`` after each step (it may raise to cancel).

        Returns ``(arrays, info)`` with the arrays listed in the module docstring and ``info["metrics"]``
        (final shape metrics from ``defwam.eval.metrics``).
        """
        import torch

        self._threads()
        env = self._env(task)
        t0 = time.time()
        policy = self.make_policy(task, checkpoint, steering, seed)
        obs = env.reset(int(seed), scene_config=scene_config)
        policy.reset(obs, goal[None].astype(np.float32) if goal.ndim == 2 else goal)
        frames = {"scene": [obs.scene_points[0]], "robot": [obs.robot_points[0]], "joints": [obs.joints[0]], "grasp": [bool(obs.grasp[0])]}
        acts, agr, imag = [], [], []
        with torch.no_grad():
            for t in range(max_steps):
                action, info = policy.act(obs)
                acts.append(np.asarray(action.joint_targets[0], dtype=np.float32))
                agr.append(bool(np.asarray(action.grasp).reshape(-1)[0]))
                imag.append(_imagined_from_info(info, obs))
                obs = env.step(action)
                frames["scene"].append(obs.scene_points[0])
                frames["robot"].append(obs.robot_points[0])
                frames["joints"].append(obs.joints[0])
                frames["grasp"].append(bool(obs.grasp[0]))
                on_step(t + 1)
        arrays = {k: np.asarray(v, dtype=np.float32 if k != "grasp" else bool) for k, v in frames.items()}
        arrays["actions"] = np.asarray(acts, dtype=np.float32)
        arrays["action_grasp"] = np.asarray(agr, dtype=bool)
        arrays["goal"] = np.asarray(goal, dtype=np.float32).reshape(-1, 3)
        arrays["obstacle_points"] = np.asarray(obs.obstacle_points[0], dtype=np.float32).reshape(-1, 3)
        arrays.update(_stack_imagined(imag, arrays["scene"].shape[1], arrays["robot"].shape[1]))
        rope = task != "granular"
        arrays["goal_distance"], arrays["l2"] = goal_distances(arrays["scene"], arrays["goal"], rope)
        from defwam.eval.metrics import shape_metrics

        metrics = shape_metrics(arrays["scene"][-1], arrays["goal"], correspondence=rope, emd_points=512)
        metrics["init_chamfer"] = float(arrays["goal_distance"][0])
        if rope:
            metrics["init_l2"] = float(arrays["l2"][0])
        if "chosen" in arrays and len(arrays["fallback"]):
            metrics["steer_fallback_rate"] = float(arrays["fallback"].mean())
        return arrays, {"metrics": metrics, "rollout_s": time.time() - t0}

    def imagine(self, *, task: str, checkpoint: Path, state: dict[str, np.ndarray], goal: np.ndarray,
                steering: dict, seed: int = 0) -> dict[str, np.ndarray]:
        """The K imagined futures from a static state (history = the same frame twice), for UI previews.

        Returns ``imagined_scene (K, F, N_s, 3)``, ``imagined_robot (K, F, N_r, 3)``, ``scene_collision
        (K, F, N_s)``, ``robot_collision (K, F, N_r)``, ``chosen`` int (F = D*H).
        """
        import torch
        from defwam.policy import SteeringConfig, steer

        self._threads()
        model, _ = self.model(checkpoint)
        dev = torch.device(self.device)
        r = torch.as_tensor(state["robot_points"], dtype=torch.float32, device=dev)
        s = torch.as_tensor(state["scene_points"], dtype=torch.float32, device=dev)
        g = torch.as_tensor(np.asarray(goal, dtype=np.float32), device=dev)[None]
        obst = np.asarray(state.get("obstacle_points", np.zeros((0, 3))), dtype=np.float32).reshape(-1, 3)
        cfg = SteeringConfig(samples=int(steering.get("num_samples", 8)), sigma=float(steering.get("sigma", 0.01)),
                             depth=int(steering.get("depth", 2)), seed=int(seed))
        with torch.no_grad():
            res = steer(model, torch.stack([r, r])[None], torch.stack([s, s])[None], g, [obst], cfg)
        info = res.info(0)
        return _flatten_info(info)


def _read_ckpt_info(d: Path) -> dict | None:
    """The JSON sidecar of a checkpoint directory (any *.json with a config), or None if it is not one."""
    if not any(d.glob("*.safetensors")):
        return None
    for name in ("info.json", "checkpoint.json", "config.json", "meta.json"):
        p = d / name
        if p.is_file():
            try:
                info = json.loads(p.read_text())
            except (OSError, json.JSONDecodeError):
                return {}
            task = info.get("task") or (info.get("extra") or {}).get("task") or (info.get("data") or {}).get("task")
            preset = info.get("preset") or (info.get("config") or {}).get("preset")
            return {"task": task, "preset": preset}
    return {}


def _flatten_info(info: dict) -> dict[str, np.ndarray]:
    """SteeringResult.info(b) -> arrays with (K, D, H, ...) flattened to (K, D*H, ...)."""
    out = {}
    for k in ("imagined_scene", "imagined_robot", "scene_collision", "robot_collision"):
        v = np.asarray(info[k])
        out[k] = v.reshape(v.shape[0], v.shape[1] * v.shape[2], *v.shape[3:])
    out["chosen"] = np.int16(info.get("chosen", 0))
    out["fallback"] = np.bool_(info.get("fallback", False))
    return out


def _imagined_from_info(info: dict, obs) -> dict | None:
    """Per-step imagined futures from a policy's act() info, in the flattened layout, or None."""
    if info is None:
        return None
    st = info.get("steering") if isinstance(info.get("steering"), dict) else info
    if st is not None and "imagined_scene" in st:
        return _flatten_info(st)
    # no steering: the plain prediction is a single imagined future (K=1, D=1)
    sf = info.get("scene_flow")
    rf = info.get("robot_flow")
    if sf is not None and rf is not None:
        sf, rf = np.asarray(sf), np.asarray(rf)
        if sf.ndim == 4:
            sf, rf = sf[0], rf[0]
        im_s = obs.scene_points[0][None] + sf  # (H, N_s, 3)
        im_r = obs.robot_points[0][None] + rf
        return {"imagined_scene": im_s[None], "imagined_robot": im_r[None],
                "scene_collision": np.zeros(im_s.shape[:2], bool)[None], "robot_collision": np.zeros(im_r.shape[:2], bool)[None],
                "chosen": np.int16(0), "fallback": np.bool_(False)}
    return None


def _stack_imagined(per_step: list[dict | None], n_s: int, n_r: int) -> dict[str, np.ndarray]:
    """Stack per-step imagined dicts to (T, K, F, ...) (steps without a plan repeat the last one)."""
    if not per_step or all(p is None for p in per_step):
        return {}
    first = next(p for p in per_step if p is not None)
    K, F = first["imagined_scene"].shape[:2]
    last = first
    rows = []
    for p in per_step:
        if p is not None and p["imagined_scene"].shape[:2] == (K, F):
            last = p
        rows.append(last)
    return {
        "imagined_scene": np.stack([r["imagined_scene"] for r in rows]).astype(np.float16),
        "imagined_robot": np.stack([r["imagined_robot"] for r in rows]).astype(np.float16),
        "scene_collision": np.stack([r["scene_collision"] for r in rows]).astype(bool),
        "robot_collision": np.stack([r["robot_collision"] for r in rows]).astype(bool),
        "chosen": np.array([int(r["chosen"]) for r in rows], dtype=np.int16),
        "fallback": np.array([bool(r["fallback"]) for r in rows], dtype=bool),
    }


__all__ = ["Backend", "goal_distances"]

