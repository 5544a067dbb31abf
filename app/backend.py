"""The app's only door to the library: simulator, robot, model and policy (``defwam.*``).

:class:`Backend` answers what the service needs: per-task facts (particle count, robot kind, preset
settings), initial states, the checkpoint list and identity (``defwam.policy.find_checkpoints`` /
``CheckpointInfo``: DefWAM and baselines), closed-loop rollouts (with progress callbacks and cancellation between
steps) of any method's policy (``defwam.rollout.rig.open_rig``, the builder ``defwam rollout`` / ``eval`` /
``compare`` use, over ``defwam.policy.from_checkpoint``), and one-shot "imagine" previews (the K steering futures
from a state, the policy's own ``preview``, used by the UI right after a goal edit). Environments, robot models
and loaded checkpoints are cached.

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

from app.schemas import Steering
from defwam.policy.factory import CheckpointInfo, find_checkpoints, from_checkpoint
from defwam.rollout import RolloutConfig, run_rollout
from defwam.sim.scene_spec import SceneConfigError
from defwam.sim.types import Observation
from defwam.tasks import get_task, make_env

MAX_LOADED_CHECKPOINTS = 4
"""Loaded checkpoints kept in memory (least recently used go first; a checkpoint rewritten in place replaces
its older load at once): before, every retrained checkpoint (a new mtime) stayed loaded for the server's life."""


class SceneRejected(ValueError):
    """``Env.reset`` refused a scene_config, or its start does not fit (``Task.check_start``); the service maps
    it to HTTP 422."""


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
        from collections import OrderedDict

        self._models: OrderedDict[str, object] = OrderedDict()  # "path@mtime" -> loaded, LRU order
        self._robots: dict[str, object] = {}
        self._reset_envs: dict[str, object] = {}
        self._reset_lock = threading.Lock()

    # --- facts about tasks -----------------------------------------------------------------------------
    @functools.lru_cache(maxsize=8)
    def task_info(self, task: str) -> dict:
        """num_particles, robot kind, and preset keyword arguments (rope length / sand box) for ``task``."""
        t = get_task(task)
        cfg = t.env_config()
        return {"num_particles": t.num_particles(cfg), "robot": t.robot_kind, "preset_kwargs": t.preset_kwargs(cfg),
                "particle_radius": t.particle_radius(cfg)}

    # --- environments and robots -----------------------------------------------------------------------
    def robot(self, kind: str, num_points: int | None = None):
        key = (kind, num_points)
        with self._lock:
            if key not in self._robots:
                from defwam.robot.model import RobotConfig, RobotModel  # lazy: torch + pytorch-kinematics load at first use, not at server start

                kw = {} if num_points is None else {"num_points": int(num_points)}
                self._robots[key] = RobotModel(RobotConfig(kind=kind, **kw))
            return self._robots[key]

    def initial_state(self, task: str, seed: int, scene_config: dict | None) -> dict:
        """Reset the simulator for a session's start (``scene_config`` checked by ``Task.validate_scene_config``;
        the start then by ``Task.check_start``): ``{"arrays": {...}, "obstacles": [dict], "robot": {kind,
        joint_names}}``.

        Uses one shared environment per task under a lock (UI callbacks run on many pool threads; rollouts
        keep their own per-worker environments)."""
        with self._reset_lock:
            if task not in self._reset_envs:
                self._reset_envs[task] = make_env(task, num_envs=1, device=self.device)
            env = self._reset_envs[task]
            try:
                obs = env.reset(int(seed), scene_config=scene_config)
            except (ValueError, TypeError, IndexError, KeyError) as exc:  # the simulator refuses this scene
                raise SceneRejected(f"scene_config refused by the simulator: {exc}"[:500]) from None
            try:
                get_task(task).check_start(scene_config, obs.scene_points[0])
            except SceneConfigError as exc:
                raise SceneRejected(str(exc)[:500]) from None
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

    # --- checkpoints ---------------------------------------------------------------------------------
    def list_checkpoints(self, root: Path, task: str | None = None) -> list[dict]:
        """The checkpoints under ``root`` (``defwam.policy.find_checkpoints``: DefWAM and baselines, directly
        under it or one level below, e.g. ``rope/checkpoint_best``), with ``task`` only those that accept it:
        name (relative path), path, task, tasks (the tasks it drives), method, label (GC-DP3, ...), preset,
        predicts_scene (steering / previews possible), mtime. Order: exact task, then DefWAM methods before
        baselines (the first is the app's default, and steering / previews need a scene prediction), then
        ``checkpoint_best``, then newest."""
        root = Path(root)
        infos = find_checkpoints(root, task)
        infos.sort(key=lambda i: (i.task != task, not i.predicts_scene))  # stable: keeps best-then-newest
        return [{"name": i.path.relative_to(root).as_posix(), "path": str(i.path), "task": i.task,
                 "tasks": list(i.tasks) if i.tasks is not None else None, "method": i.method, "label": i.label,
                 "preset": i.preset, "predicts_scene": i.predicts_scene, "mtime": i.path.stat().st_mtime}
                for i in infos]

    def checkpoint_info(self, path: Path):
        """The ``defwam.policy.CheckpointInfo`` of a checkpoint directory (FileNotFoundError when it is not one,
        ValueError when its config.json cannot be read)."""
        return CheckpointInfo.load(Path(path))

    def loaded(self, path: Path):
        """The checkpoint at ``path`` loaded by ``defwam.policy.from_checkpoint`` (weights cached by path + mtime)."""
        where = str(Path(path).resolve())
        key = f"{where}@{Path(path).stat().st_mtime}"
        with self._lock:
            if key not in self._models:
                for old in [k for k in self._models if k.rsplit("@", 1)[0] == where]:
                    del self._models[old]  # the same checkpoint, rewritten since
                self._models[key] = from_checkpoint(Path(path), device=self.device)
                while len(self._models) > MAX_LOADED_CHECKPOINTS:
                    self._models.popitem(last=False)
            self._models.move_to_end(key)
            return self._models[key]

    # --- rollouts --------------------------------------------------------------------------------------
    def _threads(self) -> None:
        if self.torch_threads:
            import torch

            torch.set_num_threads(self.torch_threads)

    def rig(self, task: str, checkpoint: Path, steering):
        """The (cached) checkpoint set up to drive ``task`` (``defwam.rollout.rig.Rig``) with ``steering``
        (:class:`app.schemas.Steering`; mapped 1:1 onto ``SteeringConfig``, seeded by each policy): envs cached
        per thread (environments are not thread-safe) observing the robot points the checkpoint observes, the
        shared robot model of those points, full views (the app shows every particle, DefWAM-partial
        checkpoints included). A checkpoint of another task raises ``defwam.policy.TaskMismatch``; steering a
        method that predicts no scene raises ValueError (``Method.require_scene``)."""
        from defwam.rollout.rig import open_rig  # lazy: torch + pytorch-kinematics (the robot), as above

        st = Steering.parse(steering)
        ck = self.loaded(checkpoint)
        envs = getattr(self._local, "envs", None)
        if envs is None:
            envs = self._local.envs = {}
        robot = self.robot(self.task_info(task)["robot"], ck.info.robot_num_points)
        return open_rig(ck, task, sim_device=self.device, partial=False, steer=st.enabled, steering=st.config_kwargs(),
                        envs=envs, robot=robot)

    def make_policy(self, task: str, checkpoint: Path, steering, seed: int):
        """A policy for ``task`` from the (cached) checkpoint, any method, seeded with ``seed`` (see :meth:`rig`)."""
        return self.rig(task, checkpoint, steering).policy(seed)

    def rollout(self, *, task: str, seed: int, scene_config: dict | None, goal: np.ndarray, max_steps: int,
                steering, checkpoint: Path, on_step: Callable[[int], None], checkpointer=None,
                resume: dict | None = None):
        """Run one closed-loop rollout with ``defwam.rollout.run_rollout``; returns its ``RolloutRecord``.

        ``on_step(t)`` is called after every env step (it may raise to cancel the rollout). The run uses the
        full step budget (no early stop) so timelines of one batch line up. ``checkpointer`` /
        ``resume``: save the loop state every few steps / continue from a saved one
        (:mod:`defwam.rollout.resume`; ``NotResumable`` when ``resume`` does not fit this rollout).
        """
        self._threads()
        rig = self.rig(task, checkpoint, steering)
        env, policy = rig.env(1), rig.policy(seed)
        rec = run_rollout(env, policy, np.asarray(goal, dtype=np.float32), task=task,
                          cfg=RolloutConfig(max_steps=int(max_steps), patience=0), seed=int(seed),
                          scene_config=scene_config or None,
                          config={"checkpoint": str(checkpoint)},
                          callback=lambda step, obs, info: on_step(step + 1), checkpointer=checkpointer,
                          resume=resume)
        return rec

    def imagine(self, *, task: str, checkpoint: Path, state: dict[str, np.ndarray], goal: np.ndarray,
                steering, seed: int = 0) -> dict[str, np.ndarray]:
        """The K imagined futures from a static state, for UI previews: the policy's own
        :meth:`~defwam.policy.DefWAMPolicy.preview` right after ``reset`` (history = the state twice; scene and
        goal subsampled, seeded, to the checkpoint's training point counts, as in a rollout).

        Returns ``SteeringResult.info(0)``: ``imagined_scene (K, D, H, S, 3)``, ``imagined_robot``,
        ``scene_collision (K, D, H, S)``, ``robot_collision``, ``chosen``, ``fallback``, ``collision_count``,
        plus ``scene_index (S,)``. ValueError for a checkpoint that predicts no scene (a diffusion baseline).
        """
        self._threads()
        info = self.loaded(checkpoint).info
        info.spec.require_scene("a preview of imagined futures")
        policy = self.make_policy(task, checkpoint, Steering.parse(steering, enabled=True), seed)
        scene = np.asarray(state["scene_points"], dtype=np.float32)[None]
        robot = np.asarray(state["robot_points"], dtype=np.float32)[None]
        joints = np.asarray(state.get("joints", np.zeros(0)), dtype=np.float32)[None]
        n_r = info.robot_num_points
        if n_r is not None and robot.shape[1] != n_r and joints.shape[1]:  # the checkpoint observes other robot points
            import torch

            rm = self.robot(self.task_info(task)["robot"], n_r)
            robot = rm.fk_points(torch.as_tensor(joints, dtype=torch.float32)).numpy().astype(np.float32)
        n = scene.shape[1]
        obs = Observation(robot_points=robot, scene_points=scene, visible=np.ones((1, n), bool),
                          obstacle_points=np.asarray(state.get("obstacle_points", np.zeros((0, 3))), np.float32).reshape(1, -1, 3),
                          joints=joints, grasp=np.zeros(1, bool), held=np.zeros((1, n), bool),
                          particle_vel=np.zeros_like(scene), t=0)
        policy.reset(obs, np.asarray(goal, dtype=np.float32))
        return policy.preview(obs)[0]


__all__ = ["Backend", "SceneRejected"]
