"""The service layer: sessions, rollout jobs and screenshots. The UI (viser) and the API (FastAPI) call this.

- :class:`Service` owns a :class:`~app.store.SessionStore` (sessions on disk), a :class:`JobPool` (rollouts in
  background worker threads with progress, cancellation and per-job error capture) and an optional
  screenshot renderer (set by ``defwam serve``; see :mod:`app.screenshot`).
- The simulator / policy / model are reached only through :mod:`app.backend`, so this module holds no
  knowledge of their internals.
"""

from __future__ import annotations

import dataclasses
import threading
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from app import goal_edit, presets
from app.store import NotFound, SessionStore, StoreError, check_id, new_id

TASKS = ("rope", "rope-hang", "granular")


class ServiceError(ValueError):
    """A request the service refuses (bad input); the message says why (maps to HTTP 4xx)."""


class RendererUnavailable(ServiceError):
    """No headless screenshot renderer is running (maps to HTTP 503)."""


class Cancelled(Exception):
    """Raised inside a rollout when its job was cancelled."""


@dataclass
class SteeringSpec:
    """Inference-time steering settings (paper Sec. III-B)."""

    enabled: bool = False
    """Steer: sample K perturbed histories, imagine D steps ahead, keep the first collision-free one."""
    num_samples: int = 8
    """K, number of perturbed histories (1-64)."""
    sigma: float = 0.01
    """Std of the global 3D offset added to the previous robot points, metres (0-0.2)."""
    depth: int = 2
    """D, autoregressive imagination steps (1-16)."""

    def __post_init__(self) -> None:
        if not (1 <= int(self.num_samples) <= 64):
            raise ServiceError(f"steering.num_samples must be in [1, 64], got {self.num_samples}")
        if not (0.0 <= float(self.sigma) <= 0.2) or not np.isfinite(self.sigma):
            raise ServiceError(f"steering.sigma must be in [0, 0.2] m, got {self.sigma}")
        if not (1 <= int(self.depth) <= 16):
            raise ServiceError(f"steering.depth must be in [1, 16], got {self.depth}")


@dataclass
class RolloutSpec:
    """One closed-loop rollout to run for a session."""

    session_id: str
    """The session whose scene (task, scene config) is rolled out."""
    seed: int
    """Environment reset seed (initial state)."""
    goal: np.ndarray
    """Goal points ``(N_s, 3) float32``, metres."""
    goal_name: str = "session"
    """Where the goal came from (``session``, a preset name, ``custom``)."""
    max_steps: int = 40
    """Control steps (10 Hz) to run (1-2000)."""
    steering: SteeringSpec = field(default_factory=SteeringSpec)
    """Steering settings."""
    checkpoint: str | None = None
    """Checkpoint directory name under the checkpoint dir (None: newest for the task)."""
    label: str = ""
    """Free text shown in the UI."""

    def __post_init__(self) -> None:
        check_id(self.session_id, "session id")
        if not (1 <= int(self.max_steps) <= 2000):
            raise ServiceError(f"max_steps must be in [1, 2000], got {self.max_steps}")
        if not (0 <= int(self.seed) < 2**31):
            raise ServiceError(f"seed must be in [0, 2^31), got {self.seed}")


@dataclass
class Job:
    """A rollout job: its status, progress and outcome (everything a client polls)."""

    id: str
    spec: RolloutSpec
    status: str = "queued"  # queued | running | done | failed | cancelled
    progress: float = 0.0
    step: int = 0
    created: float = field(default_factory=time.time)
    started: float | None = None
    finished: float | None = None
    error: str | None = None
    traceback: str | None = None
    rollout_id: str | None = None
    metrics: dict | None = None
    cancel_event: threading.Event = field(default_factory=threading.Event, repr=False)

    def public(self) -> dict:
        s = self.spec
        return {
            "id": self.id,
            "status": self.status,
            "progress": round(float(self.progress), 4),
            "step": self.step,
            "max_steps": s.max_steps,
            "session_id": s.session_id,
            "seed": s.seed,
            "goal_name": s.goal_name,
            "steering": dataclasses.asdict(s.steering),
            "checkpoint": s.checkpoint,
            "created": self.created,
            "started": self.started,
            "finished": self.finished,
            "error": self.error,
            "rollout_id": self.rollout_id,
            "metrics": self.metrics,
        }


class JobPool:
    """Background worker threads running jobs; each job's exception is caught and stored on the job."""

    def __init__(self, workers: int = 1) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self._ex = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="defwam-job")
        self._jobs: dict[str, Job] = {}
        self._lock = threading.Lock()
        self._listeners: list[Callable[[Job], None]] = []

    def add_listener(self, fn: Callable[[Job], None]) -> None:
        """``fn(job)`` is called (from the worker thread) on every status/progress change."""
        self._listeners.append(fn)

    def notify(self, job: Job) -> None:
        for fn in list(self._listeners):
            try:
                fn(job)
            except Exception:
                pass

    def submit(self, job: Job, fn: Callable[[Job], None]) -> Job:
        with self._lock:
            self._jobs[job.id] = job

        def run() -> None:
            if job.cancel_event.is_set():
                job.status, job.finished = "cancelled", time.time()
                self.notify(job)
                return
            job.status, job.started = "running", time.time()
            self.notify(job)
            try:
                fn(job)
                job.status = "done"
                job.progress = 1.0
            except Cancelled:
                job.status = "cancelled"
            except BaseException as exc:  # noqa: BLE001 - a failing rollout must never take the server down
                job.status = "failed"
                job.error = f"{type(exc).__name__}: {exc}"
                job.traceback = traceback.format_exc()
            finally:
                job.finished = time.time()
                self.notify(job)

        self._ex.submit(run)
        return job

    def get(self, job_id: str) -> Job:
        with self._lock:
            job = self._jobs.get(job_id)
        if job is None:
            raise NotFound(f"job {job_id!r} not found")
        return job

    def list(self) -> list[Job]:
        with self._lock:
            return list(self._jobs.values())

    def cancel(self, job_id: str) -> Job:
        job = self.get(job_id)
        job.cancel_event.set()
        if job.status == "queued":
            job.status = "cancelled"
            job.finished = time.time()
            self.notify(job)
        return job

    def shutdown(self) -> None:
        for j in self.list():
            j.cancel_event.set()
        self._ex.shutdown(wait=False, cancel_futures=True)


def camera_default(task: str) -> dict:
    """Default camera for a task: position, look_at (metres), fov (degrees)."""
    return {"position": [0.9, -0.45, 0.38], "look_at": [0.5, 0.02, 0.1], "fov": 50.0}


def validate_camera(cam: dict | None, task: str) -> dict:
    """Fill defaults and check a camera dict (finite 3-vectors, position != look_at, fov in (5, 120) deg)."""
    out = camera_default(task)
    if cam:
        for k in ("position", "look_at"):
            if cam.get(k) is not None:
                v = np.asarray(cam[k], dtype=np.float64)
                if v.shape != (3,) or not np.isfinite(v).all():
                    raise ServiceError(f"camera.{k} must be 3 finite numbers, got {cam[k]!r}")
                out[k] = v.tolist()
        if cam.get("fov") is not None:
            f = float(cam["fov"])
            if not (5.0 < f < 120.0):
                raise ServiceError(f"camera.fov must be in (5, 120) degrees, got {f}")
            out["fov"] = f
    if np.linalg.norm(np.subtract(out["position"], out["look_at"])) < 1e-6:
        raise ServiceError("camera.position and camera.look_at must differ")
    return out


class Service:
    """Sessions, rollout jobs and screenshots behind one object (thread-safe).

    Args:
        sessions_dir: session store root (``sessions/``).
        checkpoint_dir: directory of checkpoints (each a sub-directory loadable by ``defwam.model``).
        workers: rollout worker threads.
        backend: the simulator/policy adapter (default: :class:`app.backend.Backend`).
        torch_threads: torch intra-op threads for rollouts (None: leave torch's setting).
    """

    def __init__(
        self,
        sessions_dir: str | Path = "sessions",
        checkpoint_dir: str | Path = "static/checkpoints",
        *,
        workers: int = 1,
        backend=None,
        torch_threads: int | None = None,
        device: str = "cpu",
    ) -> None:
        self.store = SessionStore(sessions_dir)
        self.checkpoint_dir = Path(checkpoint_dir)
        if backend is None:
            from app.backend import Backend

            backend = Backend(device=device, torch_threads=torch_threads)
        self.backend = backend
        self.jobs = JobPool(workers)
        self._renderer = None
        self._render_lock = threading.Lock()
        self.started = time.time()

    # --- tasks, presets, checkpoints --------------------------------------------------------------------
    def tasks(self) -> list[dict]:
        """Per task: name, particle count, robot kind, preset names, checkpoints."""
        out = []
        for t in TASKS:
            info = self.backend.task_info(t)
            out.append(dict(info, name=t, presets=presets.preset_names(t), checkpoints=self.checkpoints(t)))
        return out

    def checkpoints(self, task: str | None = None) -> list[dict]:
        """Checkpoints under the checkpoint dir (newest first), optionally only those for ``task``."""
        return self.backend.list_checkpoints(self.checkpoint_dir, task)

    def resolve_checkpoint(self, task: str, name: str | None) -> Path:
        """The checkpoint directory for ``name`` (validated), or the newest one for ``task``."""
        if name:
            if not _safe_name(name):
                raise ServiceError(f"invalid checkpoint name {name!r}")
            p = (self.checkpoint_dir / name).resolve()
            if not p.is_relative_to(self.checkpoint_dir.resolve()) or not p.is_dir():
                raise ServiceError(f"checkpoint {name!r} not found in {self.checkpoint_dir}")
            return p
        cks = self.checkpoints(task)
        if not cks:
            raise ServiceError(f"no checkpoint for task {task!r} in {self.checkpoint_dir}")
        return Path(cks[0]["path"])

    def preset(self, task: str, name: str, obstacles: list[dict] | None = None, **kw) -> np.ndarray:
        """Preset goal ``name`` for ``task`` with the task's particle count ``(N_s, 3)`` (``obstacles``: the
        session's, needed by rope-hang's ``hang``)."""
        if task not in TASKS:
            raise ServiceError(f"task must be one of {TASKS}, got {task!r}")
        info = self.backend.task_info(task)
        kwargs = dict(info.get("preset_kwargs", {}), **kw)
        if name == "hang":
            kwargs = {k: v for k, v in kwargs.items() if k in ("rope_length", "bead_radius", "box")}
        try:
            return presets.make_preset(task, name, info["num_particles"], obstacles=obstacles, **kwargs)
        except ValueError as exc:
            raise ServiceError(str(exc)) from None

    def workspace(self) -> np.ndarray:
        return presets.workspace()

    def validate_goal(self, task: str, points) -> np.ndarray:
        """Check goal points for ``task``: shape, finite, count == particle count, inside the workspace."""
        n = self.backend.task_info(task)["num_particles"]
        try:
            return goal_edit.validate_points(points, expected_n=n, box=self.workspace())
        except goal_edit.GoalError as exc:
            raise ServiceError(str(exc)) from None

    # --- sessions -------------------------------------------------------------------------------------
    def create_session(
        self,
        task: str,
        *,
        seed: int = 0,
        scene_config: dict | None = None,
        goal=None,
        goal_preset: str | None = None,
        name: str = "",
        notes: str = "",
        camera: dict | None = None,
        session_id: str | None = None,
    ) -> dict:
        """Create a session: reset the simulator at ``seed`` for its initial state, set the goal, store it.

        The goal is ``goal`` (validated points), or preset ``goal_preset``, or the task's first preset.
        Everything is validated before anything is written.
        """
        if task not in TASKS:
            raise ServiceError(f"task must be one of {TASKS}, got {task!r}")
        if not (0 <= int(seed) < 2**31):
            raise ServiceError(f"seed must be in [0, 2^31), got {seed}")
        if session_id is not None:
            check_id(session_id, "session id")
            if self.store.exists(session_id):
                raise ServiceError(f"session {session_id!r} already exists")
        if scene_config is not None and not isinstance(scene_config, dict):
            raise ServiceError("scene_config must be an object")
        cam = validate_camera(camera, task)
        if goal is not None:
            goal_pts, gname = self.validate_goal(task, goal), "custom"
        elif goal_preset is not None and goal_preset not in presets.preset_names(task):
            raise ServiceError(f"unknown preset {goal_preset!r} for task {task!r}; choose one of {presets.preset_names(task)}")
        init = self.backend.initial_state(task, int(seed), scene_config)
        if goal is None:
            gname = goal_preset or presets.preset_names(task)[0]
            goal_pts = self.preset(task, gname, obstacles=init["obstacles"])
        meta = {
            "name": name or f"{task} seed {seed}",
            "task": task,
            "seed": int(seed),
            "scene_config": scene_config or {},
            "obstacles": init["obstacles"],
            "robot": init["robot"],
            "camera": cam,
            "notes": notes,
            "goal_name": gname,
            "created": time.time(),
            "updated": time.time(),
        }
        sid = self.store.create(meta, init["arrays"], goal_pts, sid=session_id)
        return self.get_session(sid)

    def list_sessions(self) -> list[dict]:
        return [self._summary(m) for m in self.store.list()]

    @staticmethod
    def _summary(m: dict) -> dict:
        return {k: m.get(k) for k in ("id", "name", "task", "seed", "notes", "goal_name", "created", "updated", "demo", "demo_order")} | {
            "num_rollouts": len(m.get("rollouts", []))
        }

    def get_session(self, sid: str) -> dict:
        """The session's meta (session.json); arrays via :meth:`session_arrays`."""
        return self.store.meta(sid)

    def session_arrays(self, sid: str) -> dict[str, np.ndarray]:
        """Initial state arrays plus ``goal``."""
        arr = self.store.state(sid)
        arr["goal"] = self.store.goal(sid)
        return arr

    def set_goal(self, sid: str, points, goal_name: str = "custom") -> dict:
        meta = self.store.meta(sid)
        pts = self.validate_goal(meta["task"], points)
        self.store.set_goal(sid, pts)
        return self.store.update_meta(sid, lambda m: m.update(goal_name=goal_name, updated=time.time()))

    def update_session(self, sid: str, *, name: str | None = None, notes: str | None = None, camera: dict | None = None) -> dict:
        meta = self.store.meta(sid)
        cam = validate_camera(camera, meta["task"]) if camera is not None else None

        def fn(m):
            if name is not None:
                m["name"] = str(name)[:200]
            if notes is not None:
                m["notes"] = str(notes)[:10000]
            if cam is not None:
                m["camera"] = cam
            m["updated"] = time.time()

        return self.store.update_meta(sid, fn)

    def delete_session(self, sid: str) -> None:
        self.store.delete(sid)

    def rollout(self, sid: str, rid: str):
        """(summary from session.json, ``defwam.policy.RolloutRecord``) of a session's rollout."""
        from defwam.policy import RolloutRecord

        summary = self.store.rollout_summary(sid, rid)
        return summary, RolloutRecord.load(self.store.rollout_dir(sid, rid))

    # --- rollouts -------------------------------------------------------------------------------------
    def submit_rollouts(
        self,
        sid: str,
        *,
        goals: list[dict] | None = None,
        seeds: list[int] | None = None,
        max_steps: int = 40,
        steering: dict | None = None,
        checkpoint: str | None = None,
        label: str = "",
    ) -> list[Job]:
        """Queue one job per (goal, seed). A goal is ``{"session": true}``, ``{"preset": name}`` or
        ``{"points": [[x,y,z],...]}``; default: the session's goal. Seeds default to the session's seed.
        All inputs are validated before any job is queued (all or nothing)."""
        meta = self.store.meta(sid)
        task = meta["task"]
        goals = goals or [{"session": True}]
        seeds = [meta["seed"]] if seeds is None else list(seeds)
        if not seeds:
            raise ServiceError("seeds must not be empty")
        if len(goals) * len(seeds) > 256:
            raise ServiceError(f"batch too large: {len(goals)} goals x {len(seeds)} seeds > 256 jobs")
        try:
            steer = SteeringSpec(**(steering or {}))
        except TypeError as exc:
            raise ServiceError(f"steering: {exc}") from None
        if checkpoint:
            self.resolve_checkpoint(task, checkpoint)
        resolved: list[tuple[str, np.ndarray]] = []
        for i, g in enumerate(goals):
            if g.get("points") is not None:
                try:
                    pts = goal_edit.validate_points(
                        g["points"], expected_n=self.backend.task_info(task)["num_particles"],
                        box=self.workspace(), name=f"goals[{i}]")
                except goal_edit.GoalError as exc:
                    raise ServiceError(str(exc)) from None
                resolved.append((g.get("name") or "custom", pts))
            elif g.get("preset"):
                resolved.append((g["preset"], self.preset(task, g["preset"], obstacles=meta.get("obstacles"))))
            else:
                resolved.append((meta.get("goal_name", "session"), self.store.goal(sid)))
        specs = [
            RolloutSpec(sid, int(s), gp, goal_name=gn, max_steps=int(max_steps), steering=steer, checkpoint=checkpoint, label=label)
            for gn, gp in resolved
            for s in seeds
        ]
        return [self.jobs.submit(Job(new_id("j"), sp), self._run_job) for sp in specs]

    def _run_job(self, job: Job) -> None:
        spec = job.spec
        meta = self.store.meta(spec.session_id)
        task = meta["task"]
        ck = self.resolve_checkpoint(task, spec.checkpoint)

        def on_step(t: int) -> None:
            job.step = t
            job.progress = min(t / spec.max_steps, 1.0)
            self.jobs.notify(job)
            if job.cancel_event.is_set():
                raise Cancelled()

        t0 = time.time()
        rec = self.backend.rollout(
            task=task, seed=spec.seed, scene_config=meta.get("scene_config") or None, goal=spec.goal,
            max_steps=spec.max_steps, steering=dataclasses.asdict(spec.steering), checkpoint=ck, on_step=on_step)
        rec.config["app"] = {"session_id": spec.session_id, "goal_name": spec.goal_name, "label": spec.label,
                             "job_id": job.id}
        fm = dict(rec.summary.get("final_metrics", {}))
        metrics = {"final_distance": rec.summary.get("final_distance"), "initial_distance": rec.summary.get("initial_distance"),
                   "best_distance": rec.summary.get("best_distance"), "success": rec.summary.get("success"),
                   "fallbacks": rec.summary.get("fallbacks"), **fm}
        summary = {"created": time.time(), "seed": spec.seed, "goal_name": spec.goal_name, "steps": rec.num_steps,
                   "frames": int(rec.arrays["scene_points"].shape[0]), "steering": dataclasses.asdict(spec.steering),
                   "checkpoint": ck.name, "label": spec.label, "wall_s": round(time.time() - t0, 3), "metrics": metrics}
        rid = new_id("r")
        self.store.save_rollout(spec.session_id, rid, lambda d: rec.save(d, imagined_float16=True), summary)
        job.rollout_id = rid
        job.metrics = metrics

    def imagine(self, task: str, state: dict, goal, steering: dict | None = None, checkpoint: str | None = None) -> dict:
        """K imagined futures from ``state`` (initial-state arrays) toward ``goal`` (validated), no execution.

        Used by the UI's live preview after every goal edit; returns ``SteeringResult.info`` arrays.
        """
        pts = self.validate_goal(task, goal)
        steer = SteeringSpec(**{"enabled": True, **(steering or {})})
        ck = self.resolve_checkpoint(task, checkpoint)
        return self.backend.imagine(task=task, checkpoint=ck, state=state, goal=pts,
                                    steering=dataclasses.asdict(steer))

    def job(self, job_id: str) -> dict:
        return self.jobs.get(job_id).public()

    def cancel_job(self, job_id: str) -> dict:
        return self.jobs.cancel(job_id).public()

    # --- screenshots ----------------------------------------------------------------------------------
    def set_renderer(self, renderer) -> None:
        """Install the renderer: ``renderer.render(session_id, rollout_id, step, depth, camera, width, height) -> png bytes``."""
        self._renderer = renderer

    @property
    def can_render(self) -> bool:
        return self._renderer is not None

    def screenshot(
        self,
        sid: str,
        *,
        rollout_id: str | None = None,
        step: int = 0,
        depth: int = 0,
        camera: dict | None = None,
        width: int = 1280,
        height: int = 720,
        save: bool = True,
    ) -> tuple[bytes, dict]:
        """PNG of session ``sid`` at rollout ``rollout_id`` step ``step`` seen from ``camera`` (validated)."""
        meta = self.store.meta(sid)
        cam = validate_camera(camera if camera is not None else meta.get("camera"), meta["task"])
        if not (64 <= width <= 1920 and 64 <= height <= 1080):
            raise ServiceError(f"width/height must be within 64..1920 x 64..1080, got {width}x{height}")
        if rollout_id is not None:
            rm = self.store.rollout_summary(sid, rollout_id)
            last = int(rm.get("frames", rm.get("steps", 0) + 1)) - 1
            if not (0 <= step <= last):
                raise ServiceError(f"step must be in [0, {last}] for rollout {rollout_id}, got {step}")
        elif step != 0:
            raise ServiceError("step needs a rollout_id")
        if self._renderer is None:
            raise RendererUnavailable("no screenshot renderer: start with `defwam serve` (viser + headless chromium)")
        with self._render_lock:
            t0 = time.time()
            png = self._renderer.render(sid, rollout_id, int(step), int(depth), cam, int(width), int(height))
            dt = time.time() - t0
        info = {"rollout_id": rollout_id, "step": step, "depth": depth, "camera": cam, "width": width, "height": height,
                "render_s": round(dt, 3), "created": time.time()}
        if save:
            name = f"shot-{time.strftime('%Y%m%d-%H%M%S')}-{new_id()[:4]}"
            self.store.save_screenshot(sid, name, png, info)
            info["name"] = name
        return png, info

    def health(self) -> dict:
        jobs = self.jobs.list()
        return {
            "status": "ok",
            "uptime_s": round(time.time() - self.started, 1),
            "sessions": len(self.store.list()),
            "jobs": {s: sum(j.status == s for j in jobs) for s in ("queued", "running", "done", "failed", "cancelled")},
            "renderer": self.can_render,
        }

    def shutdown(self) -> None:
        self.jobs.shutdown()


def _safe_name(name: str) -> bool:
    import re

    return bool(re.match(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}(/[A-Za-z0-9][A-Za-z0-9._-]{0,127})?$", name)) and ".." not in name


__all__ = ["Service", "ServiceError", "RendererUnavailable", "StoreError", "NotFound", "RolloutSpec", "SteeringSpec", "Job", "JobPool",
           "validate_camera", "camera_default", "Cancelled"]
