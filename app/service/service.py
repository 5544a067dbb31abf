"""The service layer: sessions, rollout jobs and screenshots. The UI (viser) and the API (FastAPI) call this.

- :class:`Service` owns a :class:`~app.store.SessionStore` (sessions on disk), a :class:`JobPool` (rollouts in
  background worker threads with progress, cancellation and per-job error capture) and an optional
  screenshot renderer (set by ``defwam serve``; see :mod:`app.screenshot`).
- The simulator / policy / model are reached only through :mod:`app.backend`, so this module holds no
  knowledge of their internals.
"""

from __future__ import annotations

import concurrent.futures
import functools
import math
import shutil
import statistics
import threading
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from app import goal_edit
from app.quota import DEFAULT_SESSION_BYTES, DEFAULT_TOTAL_BYTES, DiskQuota, QuotaExceeded
from app.schemas import Steering
from app.store import Damaged, JobStore, NotFound, SessionStore, StoreError, check_id, new_id
from defwam.rollout.resume import Checkpointer, NotResumable, Suspended, load_state, save_state
from defwam.tasks import get_task, presets, task_names


class ServiceError(ValueError):
    """A request the service refuses (bad input); the message says why (maps to HTTP 4xx)."""


def _task(name: str):
    """The registered task ``name`` (``defwam.tasks``), else :class:`ServiceError` listing the names."""
    try:
        return get_task(name)
    except ValueError as exc:
        raise ServiceError(str(exc)) from None


class RendererUnavailable(ServiceError):
    """No headless screenshot renderer is running (maps to HTTP 503)."""


class Cancelled(Exception):
    """Raised inside a rollout when its job was cancelled."""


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
    steering: Steering = field(default_factory=Steering)
    """Steering settings (:class:`app.schemas.Steering`, 1:1 with ``defwam.policy.SteeringConfig``)."""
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
    resumed: bool = False
    """True when the job was queued or running before a restart and re-queued by the new server."""
    note: str | None = None
    """What happened to the job besides its status (re-queued after a shutdown, ...)."""
    attempts: int = 0
    """Times a worker started the job (more than 1: it was interrupted by a server stop or crash)."""
    resumed_from_step: int | None = None
    """The step its rollout was last continued from after a restart (its saved loop state), else None."""
    rerun_after_restart: bool = False
    """True when, after a restart, its rollout had to run again from step 0 (no usable loop state)."""
    restart_history: list = field(default_factory=list)
    """What each restart did: ``{"how": "resumed" | "rerun" | "kept", "step", "reason", "at"}`` (last 20)."""
    restarts: int = 0
    """How many times the job was continued after a server stop or crash (resumed, re-run or kept)."""
    planned_rollout_id: str | None = field(default=None, repr=False)
    """The rollout id its record gets, chosen at its first start (so a restart never stores it twice)."""
    cancel_event: threading.Event = field(default_factory=threading.Event, repr=False)
    user_cancelled: bool = field(default=False, repr=False)
    requeue_on_cancel: bool = field(default=False, repr=False)

    @property
    def finished_status(self) -> bool:
        return self.status in FINISHED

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
            "steering": s.steering.model_dump(),
            "checkpoint": s.checkpoint,
            "label": s.label,
            "created": self.created,
            "started": self.started,
            "finished": self.finished,
            "error": self.error,
            "rollout_id": self.rollout_id,
            "metrics": self.metrics,
            "resumed": self.resumed,
            "note": self.note,
            "attempts": self.attempts,
            "resumed_from_step": self.resumed_from_step,
            "rerun_after_restart": self.rerun_after_restart,
            "restarts": self.restarts,
            "restart_history": list(self.restart_history),
        }

    def record(self) -> dict:
        """What :class:`~app.store.JobStore` keeps on disk (the goal points are stored beside it)."""
        out = self.public()
        out["traceback"] = self.traceback
        out["planned_rollout_id"] = self.planned_rollout_id
        s = self.spec
        out["spec"] = {"session_id": s.session_id, "seed": s.seed, "goal_name": s.goal_name, "max_steps": s.max_steps,
                       "steering": s.steering.model_dump(), "checkpoint": s.checkpoint, "label": s.label}
        return out

    @classmethod
    def from_record(cls, rec: dict, goal: np.ndarray | None) -> "Job":
        sp = rec["spec"]
        spec = RolloutSpec(str(sp["session_id"]), int(sp["seed"]), np.zeros((0, 3), np.float32) if goal is None else goal,
                           goal_name=str(sp.get("goal_name", "session")), max_steps=int(sp.get("max_steps", 40)),
                           steering=Steering.parse(sp.get("steering")), checkpoint=sp.get("checkpoint"),
                           label=str(sp.get("label", "")))
        job = cls(str(rec["id"]), spec)
        for k in ("status", "progress", "step", "created", "started", "finished", "error", "traceback", "rollout_id",
                  "metrics", "resumed", "note", "resumed_from_step", "rerun_after_restart", "planned_rollout_id"):
            if k in rec:
                setattr(job, k, rec[k])
        job.attempts, job.restarts = int(rec.get("attempts") or 0), int(rec.get("restarts") or 0)
        hist = rec.get("restart_history") or []
        job.restart_history = [h for h in hist if isinstance(h, dict)][-20:] if isinstance(hist, list) else []
        if job.planned_rollout_id is not None:
            check_id(job.planned_rollout_id, "rollout id")
        return job

    def restarted(self, how: str, **info) -> None:
        """Book a restart of this job (``how``: resumed / rerun / kept) in its history and counters."""
        self.restarts += 1
        self.restart_history = (self.restart_history + [dict(how=how, at=round(time.time(), 3), **info)])[-20:]


FINISHED = ("done", "failed", "cancelled")


class QueueFull(ServiceError):
    """The job queue is full (HTTP 429); ``retry_after`` estimates when there is room again (seconds)."""

    def __init__(self, msg: str, retry_after: float) -> None:
        super().__init__(msg)
        self.retry_after = retry_after


class Conflict(ServiceError):
    """The request clashes with the stored state: an existing id, a quota reached (HTTP 409)."""


class ReadOnly(Conflict):
    """A write to a demo session: demos stay as shipped for every user; fork one and edit the copy (HTTP 409)."""


class JobPool:
    """Background worker threads running jobs; each job's exception is caught and stored on the job.

    Bounded: at most ``max_pending`` jobs queued or running (:class:`QueueFull` beyond), and at most
    ``max_history`` finished jobs kept (the oldest are dropped, from memory and disk). With a ``store``
    (:class:`~app.store.JobStore`) every job is written to disk on each status change (and at most once a
    second while it runs), so :meth:`restore` can bring them back after a restart.
    """

    MAX_ATTEMPTS = 5
    """A job that was running at this many server stops / crashes is failed at the next start, not continued."""

    def __init__(self, workers: int = 1, *, max_pending: int = 256, max_history: int = 500, store=None) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        if max_pending < 1:
            raise ValueError(f"max_pending must be >= 1, got {max_pending}")
        if max_history < 0:
            raise ValueError(f"max_history must be >= 0, got {max_history}")
        self.workers, self.max_pending, self.max_history = int(workers), int(max_pending), int(max_history)
        self._ex = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="defwam-job")
        self._jobs: dict[str, Job] = {}
        self._futures: dict[str, object] = {}
        self._lock = threading.RLock()
        self._io_lock = threading.Lock()
        self._listeners: list[Callable[[Job], None]] = []
        self._store = store
        self._last_saved: dict[str, float] = {}
        self._durations: list[float] = []
        self._closing = False

    def add_listener(self, fn: Callable[[Job], None]) -> None:
        """``fn(job)`` is called (from the worker thread) on every status/progress change."""
        self._listeners.append(fn)

    def notify(self, job: Job) -> None:
        for fn in list(self._listeners):
            try:
                fn(job)
            except Exception:
                pass
        if job.status == "running" and time.time() - self._last_saved.get(job.id, 0.0) > 1.0:
            self._save(job)

    def _save(self, job: Job, goal: bool = False) -> None:
        if self._store is None:
            return
        with self._io_lock:
            if job.id not in self._jobs:  # pruned meanwhile
                return
            try:
                self._store.save(job.id, job.record(), job.spec.goal if goal else None)
                self._last_saved[job.id] = time.time()
            except Exception:  # a full disk must not kill the worker; the job still runs in memory
                pass

    def persist(self, job: Job) -> None:
        """Write the job's record now (no-op without a store)."""
        self._save(job)

    def loop_path(self, job: Job) -> Path | None:
        """Where the job's rollout loop state is saved (None without a store: then it is not saved)."""
        return None if self._store is None else self._store.loop_path(job.id)

    def _changed(self, job: Job) -> None:
        """A status change: listeners, disk, and (for a finished job) history pruning."""
        for fn in list(self._listeners):
            try:
                fn(job)
            except Exception:
                pass
        self._save(job)
        if job.finished_status:
            if self._store is not None:
                self._store.drop_goal(job.id)
                self._store.drop_loop(job.id)
            self._prune()

    def pending(self) -> int:
        with self._lock:
            return sum(j.status in ("queued", "running") for j in self._jobs.values())

    def retry_after(self, n_new: int = 1) -> float:
        """Seconds until ``n_new`` more jobs would fit, from the mean duration of the last finished jobs."""
        with self._lock:
            mean = statistics.fmean(self._durations) if self._durations else 10.0
            excess = self.pending() + n_new - self.max_pending
        return float(min(3600.0, max(1.0, math.ceil(mean * max(1, math.ceil(excess / self.workers))))))

    def submit_many(self, jobs: list[Job], fn: Callable[[Job], None]) -> list[Job]:
        """Queue all ``jobs`` or none: :class:`QueueFull` when they do not fit in ``max_pending``."""
        with self._lock:
            if self._closing:
                raise QueueFull("the server is shutting down", 5.0)
            if len(jobs) > self.max_pending:
                raise ServiceError(f"batch of {len(jobs)} jobs is larger than the job queue ({self.max_pending})")
            pending = self.pending()
            if pending + len(jobs) > self.max_pending:
                raise QueueFull(f"job queue full: {pending} jobs queued or running, {len(jobs)} more would exceed the "
                                f"limit of {self.max_pending}; retry later", self.retry_after(len(jobs)))
            for job in jobs:
                self._jobs[job.id] = job
        for job in jobs:
            self._save(job, goal=True)
            self._start(job, fn)
        return jobs

    def submit(self, job: Job, fn: Callable[[Job], None]) -> Job:
        return self.submit_many([job], fn)[0]

    def _start(self, job: Job, fn: Callable[[Job], None]) -> None:
        def run() -> None:
            if self._closing:
                return
            if job.cancel_event.is_set():
                job.status, job.finished = "cancelled", time.time()
                self._changed(job)
                return
            job.status, job.started = "running", time.time()
            job.attempts += 1
            self._changed(job)
            try:
                fn(job)
                job.status = "done"
                job.progress = 1.0
            except Suspended as exc:  # a shutdown: the loop state was saved at exc.step (or before)
                job.status, job.started = "queued", None
                job.note = (f"interrupted by a server shutdown at step {exc.step}; "
                            + ("its loop state was saved there and the next server continues from it" if exc.saved else
                               "re-queued; the next server continues from its last saved loop state or re-runs it"))
                self._changed(job)
                return
            except Cancelled:
                if job.requeue_on_cancel and not job.user_cancelled:
                    job.status, job.note = "queued", f"interrupted by a server shutdown at step {job.step}; re-queued"
                    job.step, job.progress, job.started = 0, 0.0, None
                    self._changed(job)
                    return
                job.status = "cancelled"
            except BaseException as exc:  # noqa: BLE001 - a failing rollout must never take the server down
                job.status = "failed"
                job.error = f"{type(exc).__name__}: {exc}"
                job.traceback = traceback.format_exc()
            job.finished = time.time()
            if job.status == "done" and job.started:
                with self._lock:
                    self._durations = (self._durations + [job.finished - job.started])[-20:]
            self._changed(job)

        try:
            self._futures[job.id] = self._ex.submit(run)
        except RuntimeError:  # executor shut down
            pass

    def _prune(self) -> None:
        with self._lock:
            done = sorted((j for j in self._jobs.values() if j.finished_status), key=lambda j: (j.finished or 0.0, j.created))
            drop = done[: max(0, len(done) - self.max_history)]
            for j in drop:
                del self._jobs[j.id]
                self._futures.pop(j.id, None)
                self._last_saved.pop(j.id, None)
        if self._store is not None:
            with self._io_lock:
                for j in drop:
                    self._store.delete(j.id)

    def get(self, job_id: str) -> Job:
        with self._lock:
            job = self._jobs.get(job_id)
        if job is None:
            raise NotFound(f"job {job_id!r} not found")
        return job

    def list(self) -> list[Job]:
        with self._lock:
            return list(self._jobs.values())

    def counts(self) -> dict[str, int]:
        with self._lock:
            out = {s: 0 for s in ("queued", "running", "done", "failed", "cancelled")}
            for j in self._jobs.values():
                out[j.status] = out.get(j.status, 0) + 1
            return out

    def cancel(self, job_id: str) -> Job:
        job = self.get(job_id)
        if job.finished_status:
            return job
        job.user_cancelled = True
        job.cancel_event.set()
        if job.status == "queued":
            job.status = "cancelled"
            job.finished = time.time()
            self._changed(job)
        return job

    def restore(self, fn: Callable[[Job], None], resume: bool = True) -> dict:
        """Load the jobs on disk after a restart: queued ones and ones that were running when the server stopped
        or died are re-queued (``resume``; else failed; ``fn`` continues a running one from its saved loop state
        or re-runs it), finished ones are kept as history, never run again.
        Returns counts ``{"resumed", "failed", "kept", "unreadable"}``."""
        out = {"resumed": 0, "failed": 0, "kept": 0, "unreadable": 0}
        if self._store is None:
            return out
        records, bad = self._store.load_all()
        out["unreadable"] = len(bad)
        requeue: list[Job] = []
        for rec in records:
            try:
                job = Job.from_record(rec, self._store.goal(rec["id"]))
            except Exception:
                out["unreadable"] += 1
                continue
            with self._lock:
                self._jobs[job.id] = job
            if job.status == "running":
                if resume and job.attempts >= self.MAX_ATTEMPTS:  # it may be what brings the server down
                    job.status, job.finished = "failed", time.time()
                    job.error = (f"interrupted: the server stopped while this job was running, {job.attempts} times "
                                 f"(the limit is {self.MAX_ATTEMPTS}); not continued again, submit it again")
                    out["failed"] += 1
                    self._changed(job)
                elif not resume or len(job.spec.goal) == 0:
                    job.status, job.finished = "failed", time.time()
                    job.error = (f"interrupted: the server stopped while this job was running (step {job.step}/"
                                 f"{job.spec.max_steps}); " + ("submit it again" if not resume else
                                                               "its goal file is missing, so it cannot resume"))
                    out["failed"] += 1
                    self._changed(job)
                else:
                    job.status, job.started, job.resumed = "queued", None, True
                    job.note = (f"interrupted at step {job.step} while running (the server died); re-queued: it "
                                "continues from its last saved loop state or runs again from the start")
                    requeue.append(job)
            elif job.status == "queued":
                if not resume or len(job.spec.goal) == 0:
                    job.status, job.finished = "failed", time.time()
                    job.error = ("interrupted: queued when the server stopped and not resumed" if not resume else
                                 "interrupted: queued when the server stopped; its goal file is missing, so it cannot resume")
                    out["failed"] += 1
                    self._changed(job)
                else:
                    job.resumed = True
                    requeue.append(job)
            else:
                out["kept"] += 1
        for job in requeue[: self.max_pending]:
            self._save(job)
            self._start(job, fn)
            out["resumed"] += 1
        for job in requeue[self.max_pending:]:
            job.status, job.finished, job.error = "failed", time.time(), "interrupted: the job queue is full after the restart"
            out["failed"] += 1
            self._changed(job)
        self._prune()
        return out

    def shutdown(self, timeout: float = 10.0) -> None:
        """Stop: no new jobs; running jobs are interrupted at their next step and put back in the queue (on
        disk, so the next server resumes them), queued ones stay queued; waits up to ``timeout`` s."""
        with self._lock:
            self._closing = True
            running = [j for j in self._jobs.values() if j.status == "running"]
            futs = [self._futures[j.id] for j in running if j.id in self._futures]
        for j in running:
            j.requeue_on_cancel = True
            j.cancel_event.set()
        self._ex.shutdown(wait=False, cancel_futures=True)
        if futs:
            concurrent.futures.wait(futs, timeout=timeout)


def camera_default(task: str) -> dict:
    """Default camera for a task: position, look_at (metres), fov (degrees)."""
    return {"position": [0.9, -0.45, 0.38], "look_at": [0.5, 0.02, 0.1], "fov": 50.0}


CAMERA_MAX_M = 100.0
"""A camera farther than this from the world origin (metres, per axis) is refused: the scene spans ~1 m."""


def validate_camera(cam: dict | None, task: str) -> dict:
    """Fill defaults and check a camera dict (finite 3-vectors, position != look_at, fov in (5, 120) deg)."""
    out = camera_default(task)
    if cam:
        for k in ("position", "look_at"):
            if cam.get(k) is not None:
                v = np.asarray(cam[k], dtype=np.float64)
                if v.shape != (3,) or not np.isfinite(v).all() or np.abs(v).max() > CAMERA_MAX_M:
                    raise ServiceError(f"camera.{k} must be 3 finite numbers within {CAMERA_MAX_M:g} m of the origin, "
                                       f"got {cam[k]!r}"[:300])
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
        torch_threads: torch intra-op threads in each rollout worker (default 1; 0 or None: torch's setting).
        device: torch / warp device for rollouts.
        max_pending_jobs: jobs queued or running at once; more answer :class:`QueueFull` (HTTP 429).
        job_history: finished jobs kept (memory and disk); the oldest are dropped.
        max_sessions: session quota; creating one more answers :class:`Conflict` (HTTP 409).
        max_rollouts_per_session: rollouts stored per session (done + pending); more answer :class:`Conflict`.
        persist_jobs: keep job records under ``<sessions_dir>/.jobs/`` so they survive a restart.
        resume_jobs: on start, re-queue jobs that were queued or running when the last server stopped or died
            (else mark them failed): a running one continues from its saved loop state, else runs again from
            step 0 with the same seed (``_run_job``); one whose rollout record was already stored is just done.
        session_quota_bytes / total_quota_bytes: disk quotas of rollout records + screenshots, per session and
            in total (:class:`app.quota.DiskQuota`).
        quota_evict: make room by evicting the oldest records of non-demo sessions (else, or when that cannot
            make room, :class:`app.quota.QuotaExceeded`, HTTP 507).
    """

    def __init__(
        self,
        sessions_dir: str | Path = "sessions",
        checkpoint_dir: str | Path = "static/checkpoints",
        *,
        workers: int = 1,
        backend=None,
        torch_threads: int | None = 1,
        device: str = "cpu",
        max_pending_jobs: int = 256,
        job_history: int = 500,
        max_sessions: int = 1000,
        max_rollouts_per_session: int = 1000,
        persist_jobs: bool = True,
        resume_jobs: bool = True,
        session_quota_bytes: int = DEFAULT_SESSION_BYTES,
        total_quota_bytes: int = DEFAULT_TOTAL_BYTES,
        quota_evict: bool = True,
    ) -> None:
        for name, v in (("max_sessions", max_sessions), ("max_rollouts_per_session", max_rollouts_per_session)):
            if int(v) < 1:
                raise ValueError(f"{name} must be >= 1, got {v}")
        self.store = SessionStore(sessions_dir)
        self.quota = DiskQuota(self.store, session_quota_bytes, total_quota_bytes, evict=quota_evict)
        self.max_sessions, self.max_rollouts_per_session = int(max_sessions), int(max_rollouts_per_session)
        self.checkpoint_dir = Path(checkpoint_dir)
        if backend is None:
            from app.backend import Backend

            backend = Backend(device=device, torch_threads=torch_threads)
        self.backend = backend
        self.jobs = JobPool(workers, max_pending=max_pending_jobs, max_history=job_history,
                            store=JobStore(self.store.root / ".jobs") if persist_jobs else None)
        self._renderer = None
        self._render_lock = threading.Lock()
        self.started = time.time()
        self._create_lock = threading.Lock()
        self.restored = self.jobs.restore(self._run_job, resume=resume_jobs)
        """What :meth:`JobPool.restore` did at start: counts of resumed / failed / kept / unreadable jobs."""

    # --- tasks, presets, checkpoints --------------------------------------------------------------------
    def tasks(self) -> list[dict]:
        """Per task: name, particle count, robot kind, preset names, checkpoints."""
        out = []
        for t in task_names():
            info = self.backend.task_info(t)
            out.append(dict(info, name=t, presets=get_task(t).preset_names(), checkpoints=self.checkpoints(t)))
        return out

    def task_info(self, task: str) -> dict:
        """Facts about ``task``: ``num_particles``, ``robot`` kind, ``particle_radius`` (m), ``preset_kwargs``."""
        return self.backend.task_info(_task(task).name)

    def checkpoints(self, task: str | None = None) -> list[dict]:
        """Checkpoints under the checkpoint dir (newest first), optionally only those for ``task``."""
        return self.backend.list_checkpoints(self.checkpoint_dir, task)

    def resolve_checkpoint(self, task: str, name: str | None) -> Path:
        """The checkpoint directory for ``name`` (validated), or the default one for ``task``.

        A named checkpoint must be a checkpoint directory (config.json + model.safetensors) whose
        ``CheckpointInfo`` accepts ``task`` (``accepts_task``: its own task, a rope checkpoint on rope-hang, or
        a checkpoint that names no task and so cannot be checked). Anything else is refused (:class:`ServiceError`)."""
        if name:
            if not _safe_name(name):
                raise ServiceError(f"invalid checkpoint name {name!r}")
            p = (self.checkpoint_dir / name).resolve()
            if not p.is_relative_to(self.checkpoint_dir.resolve()) or not p.is_dir():
                raise ServiceError(f"checkpoint {name!r} not found in {self.checkpoint_dir}")
            try:
                info = self.backend.checkpoint_info(p)
            except FileNotFoundError:
                raise ServiceError(f"checkpoint {name!r} is not a checkpoint (needs config.json and model.safetensors)") from None
            except ValueError as exc:
                raise ServiceError(f"checkpoint {name!r}: config.json cannot be read ({exc})"[:500]) from None
            if not info.accepts_task(task):
                raise ServiceError(f"checkpoint {name!r} was trained for task {info.task!r} and cannot drive a "
                                   f"{task!r} session; choose one of {[c['name'] for c in self.checkpoints(task)]}")
            return p
        cks = self.checkpoints(task)
        if not cks:
            raise ServiceError(f"no checkpoint for task {task!r} in {self.checkpoint_dir}")
        return Path(cks[0]["path"])

    def _check_predicts_scene(self, path: Path, what: str) -> None:
        method = self.backend.checkpoint_info(path).spec
        try:
            method.require_scene(what, prefix=f"checkpoint {path.name!r}: ")
        except ValueError as exc:  # the method predicts no scene (the refusal is worded by the method registry)
            raise ServiceError(str(exc)) from None

    def preset(self, task: str, name: str, obstacles: list[dict] | None = None, **kw) -> np.ndarray:
        """Preset goal ``name`` for ``task`` with the task's particle count ``(N_s, 3)`` (``obstacles``: the
        session's, needed by rope-hang's ``hang``)."""
        t = _task(task)
        info = self.backend.task_info(task)
        kwargs = dict(info.get("preset_kwargs", {}), **kw)
        if name == "hang":
            kwargs = {k: v for k, v in kwargs.items() if k in ("rope_length", "bead_radius", "box")}
        try:
            return t.make_preset(name, info["num_particles"], obstacles=obstacles, **kwargs)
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
        t = _task(task)
        if not (0 <= int(seed) < 2**31):
            raise ServiceError(f"seed must be in [0, 2^31), got {seed}")
        if session_id is not None:
            check_id(session_id, "session id")
            if self.store.exists(session_id):
                raise Conflict(f"session {session_id!r} already exists")
        from app.backend import SceneRejected
        from app.schemas import SCENE_MARGIN, SceneConfigError, validate_scene_config

        try:
            scene_config = validate_scene_config(task, scene_config, self.backend.scene_facts(task))
        except SceneConfigError as exc:
            raise ServiceError(str(exc)) from None
        cam = validate_camera(camera, task)
        if goal is not None:
            goal_pts, gname = self.validate_goal(task, goal), "custom"
        elif goal_preset is not None and goal_preset not in t.preset_names():
            raise ServiceError(f"unknown preset {goal_preset!r} for task {task!r}; choose one of {t.preset_names()}")
        if self.store.count() >= self.max_sessions:
            raise Conflict(f"session quota reached ({self.max_sessions} sessions); delete some first")
        try:
            init = self.backend.initial_state(task, int(seed), scene_config or None)
        except SceneRejected as exc:
            raise ServiceError(str(exc)) from None
        if "center" in scene_config or "yaw" in scene_config:
            # a rope longer than the workspace is wide pokes out a little even when centred (as the simulator's
            # own random scenes do); more than SCENE_MARGIN beyond it is refused
            lo, hi = self.workspace()
            sp = init["arrays"]["scene_points"]
            if ((sp[:, :2] < lo[:2] - SCENE_MARGIN) | (sp[:, :2] > hi[:2] + SCENE_MARGIN)).any():
                raise ServiceError(f"scene_config: the rope does not fit: at center={scene_config.get('center')} it lies more "
                                   f"than {SCENE_MARGIN} m outside the workspace x[{lo[0]:g}, {hi[0]:g}] y[{lo[1]:g}, {hi[1]:g}] m; "
                                   "move the centre inwards or turn the rope (yaw)")
        if goal is None:
            gname = goal_preset or t.preset_names()[0]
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
        with self._create_lock:  # quota check and creation together
            if self.store.count() >= self.max_sessions:
                raise Conflict(f"session quota reached ({self.max_sessions} sessions); delete some first")
            try:
                sid = self.store.create(meta, init["arrays"], goal_pts, sid=session_id)
            except StoreError as exc:
                if "already exists" in str(exc):
                    raise Conflict(str(exc)) from None
                raise
        return self.get_session(sid)

    def list_sessions(self) -> list[dict]:
        """Summaries of all sessions; a damaged one (unreadable session.json) is listed as ``{"id", "broken":
        true, "error"}`` instead of failing the whole list."""
        return [m if m.get("broken") else self._summary(m) for m in self.store.list_entries()]

    @staticmethod
    def _summary(m: dict) -> dict:
        return {k: m.get(k) for k in ("id", "name", "task", "seed", "notes", "goal_name", "created", "updated", "demo", "demo_order")} | {
            "num_rollouts": len(m.get("rollouts", []))
        }

    def get_session(self, sid: str) -> dict:
        """The session's meta (session.json); arrays via :meth:`session_arrays`."""
        return self.store.meta(sid)

    def session_arrays(self, sid: str) -> dict[str, np.ndarray]:
        """Initial state arrays plus ``goal`` (:class:`Damaged` when the session's files cannot be read)."""
        self.store.meta(sid)  # a session with an unreadable session.json is damaged as a whole
        arr = self.store.state(sid)
        arr["goal"] = self.store.goal(sid)
        return arr

    def _writable(self, sid: str) -> dict:
        """The meta of ``sid``, which may be changed; :class:`ReadOnly` for a demo session."""
        meta = self.store.meta(sid)
        if meta.get("demo"):
            raise ReadOnly(f"session {sid!r} is a demo and stays as shipped: fork it (POST /api/sessions/{sid}/fork, "
                           f"or edit it in the inspector, which forks it) and change the copy")
        return meta

    def fork_session(self, sid: str, name: str | None = None) -> dict:
        """A working copy of session ``sid`` (a demo, typically): everything it holds, not a demo, ``forked_from``
        set. Counts toward the session quota."""
        src = self.store.meta(sid)

        def edit(m):
            for k in ("demo", "demo_order"):
                m.pop(k, None)
            m["forked_from"] = sid
            m["name"] = (name or f"{src.get('name') or sid} (copy)")[:200]
            m["created"] = m["updated"] = time.time()

        with self._create_lock:
            if self.store.count() >= self.max_sessions:
                raise Conflict(f"session quota reached ({self.max_sessions} sessions); delete some first")
            with self.quota.admit(None, self.quota.usage(sid), kind="copy", what=f"a copy of the records of session {sid!r}"):
                new = self.store.copy(sid, edit)
        return self.get_session(new)

    def set_goal(self, sid: str, points, goal_name: str = "custom") -> dict:
        meta = self._writable(sid)
        pts = self.validate_goal(meta["task"], points)
        self.store.set_goal(sid, pts)
        return self.store.update_meta(sid, lambda m: m.update(goal_name=goal_name, updated=time.time()))

    def update_session(self, sid: str, *, name: str | None = None, notes: str | None = None, camera: dict | None = None) -> dict:
        meta = self._writable(sid)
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
        try:
            demo = bool(self.store.meta(sid).get("demo"))
        except Damaged:
            demo = False  # a damaged session can still be deleted
        if demo:
            raise ReadOnly(f"session {sid!r} is a demo and stays as shipped (regenerate demos with python -m app.demo)")
        self.store.delete(sid)

    def rollout(self, sid: str, rid: str):
        """(summary from session.json, ``defwam.rollout.RolloutRecord``) of a session's rollout."""
        from defwam.rollout import RolloutRecord

        summary = self.store.rollout_summary(sid, rid)
        d = self.store.listed_rollout_dir(sid, rid)
        try:
            return summary, RolloutRecord.load(d)
        except FileNotFoundError as exc:
            raise NotFound(f"rollout {rid!r} of session {sid!r}: a record file is missing ({exc.filename or exc})") from None
        except Exception as exc:  # truncated npz / json
            raise Damaged(f"rollout {rid!r} of session {sid!r} is damaged: {type(exc).__name__}: {exc}"[:400]) from None

    def rollout_file(self, sid: str, rid: str, fname: str) -> bytes:
        """The bytes of a rollout's ``record.npz`` or ``record.json`` (:class:`NotFound` when missing)."""
        if fname not in ("record.npz", "record.json"):
            raise ServiceError(f"rollout files are record.npz and record.json, got {fname!r}")
        npz, js = self.store.rollout_files(sid, rid)
        p = npz if fname == "record.npz" else js
        if not p.is_file():
            raise NotFound(f"rollout {rid!r} of session {sid!r}: {fname} is missing")
        try:
            return p.read_bytes()
        except OSError as exc:
            raise NotFound(f"rollout {rid!r}: {fname} cannot be read ({exc})") from None

    # --- rollouts -------------------------------------------------------------------------------------
    def submit_rollouts(
        self,
        sid: str,
        *,
        goals: list[dict] | None = None,
        seeds: list[int] | None = None,
        max_steps: int = 40,
        steering: Steering | dict | None = None,
        checkpoint: str | None = None,
        label: str = "",
    ) -> list[Job]:
        """Queue one job per (goal, seed). A goal is ``{"session": true}``, ``{"preset": name}`` or
        ``{"points": [[x,y,z],...]}``; default: the session's goal. Seeds default to the session's seed.
        ``steering``: :class:`~app.schemas.Steering` (or its dict); steering needs a checkpoint that predicts
        the scene (DefWAM methods). All inputs are validated before any job is queued (all or nothing).
        A demo session takes no rollouts (:class:`ReadOnly`): fork it first."""
        meta = self._writable(sid)
        task = meta["task"]
        if goals is not None and len(goals) == 0:
            raise ServiceError("goals must not be empty (omit it for the session's goal)")
        goals = [{"session": True}] if goals is None else list(goals)
        seeds = [meta["seed"]] if seeds is None else list(seeds)
        if not seeds:
            raise ServiceError("seeds must not be empty (omit it for the session's seed)")
        n_jobs = len(goals) * len(seeds)
        if n_jobs > min(256, self.jobs.max_pending):
            raise ServiceError(f"batch too large: {len(goals)} goals x {len(seeds)} seeds > {min(256, self.jobs.max_pending)} jobs")
        pending_here = sum(j.spec.session_id == sid and j.status in ("queued", "running") for j in self.jobs.list())
        stored = len(meta.get("rollouts", []))
        if stored + pending_here + n_jobs > self.max_rollouts_per_session:
            raise Conflict(f"session {sid!r} would exceed {self.max_rollouts_per_session} rollouts ({stored} stored, "
                           f"{pending_here} pending, {n_jobs} requested); use a new session")
        steer = _steering(steering)
        self.quota.check(sid, "rollout", "a new rollout record")  # 507 now when its record could not be kept
        ck_path = self.resolve_checkpoint(task, checkpoint)  # refused now, not in the worker
        if steer.enabled:
            self._check_predicts_scene(ck_path, "steering")
        checkpoint = Path(ck_path).resolve().relative_to(self.checkpoint_dir.resolve()).as_posix()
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
        return self.jobs.submit_many([Job(new_id("j"), sp) for sp in specs], self._run_job)

    CHECKPOINT_EVERY = 10
    """A running rollout saves its loop state after at least this many steps (more when saving would cost over
    10 % of its time); a restarted server continues it from there (:mod:`defwam.rollout.resume`)."""

    def _run_job(self, job: Job) -> None:
        spec = job.spec
        meta = self.store.meta(spec.session_id)
        task = meta["task"]
        ck = self.resolve_checkpoint(task, spec.checkpoint)
        again = job.attempts > 1  # it ran before and was interrupted by a server stop or crash
        if job.planned_rollout_id is None:
            job.planned_rollout_id = new_id("r")
            self.jobs.persist(job)
        rid = job.planned_rollout_id
        if again and self._adopt_record(job, rid):
            return
        fingerprint = {"job": job.id, "checkpoint": ck.name, "weights_mtime": _weights_mtime(ck),
                       "steering": spec.steering.model_dump(), "scene_config": meta.get("scene_config") or {}}
        loop_path = self.jobs.loop_path(job)
        resume = None
        if again:
            resume, reason = self._saved_loop(loop_path, fingerprint)
            cause = (job.note or "interrupted by a server restart").split(";")[0]
            if resume is not None:
                step = int(resume["clocks"]["step"])
                job.resumed_from_step, job.step, job.progress = step, step, min(step / spec.max_steps, 1.0)
                job.restarted("resumed", step=step)
                job.note = f"{cause}; continued from step {step} (its saved loop state)"
            else:
                job.rerun_after_restart, job.step, job.progress = True, 0, 0.0
                job.restarted("rerun", reason=reason)
                job.note = f"{cause}; run again from step 0 with the same seed ({reason})"
            self.jobs.persist(job)

        checkpointer = None
        if loop_path is not None:
            checkpointer = Checkpointer(lambda st: save_state(loop_path, dict(st, app=fingerprint)),
                                        every=self.CHECKPOINT_EVERY, stop=lambda: _shutting_down(job))

        def on_step(t: int) -> None:
            job.step = t
            job.progress = min(t / spec.max_steps, 1.0)
            self.jobs.notify(job)
            # a shutdown stops the loop at the checkpointer (which saves its state there first)
            if job.cancel_event.is_set() and (checkpointer is None or not _shutting_down(job)):
                raise Cancelled()
        t0 = time.time()
        run = functools.partial(
            self.backend.rollout, task=task, seed=spec.seed, scene_config=meta.get("scene_config") or None,
            goal=spec.goal, max_steps=spec.max_steps, steering=spec.steering, checkpoint=ck, on_step=on_step,
            checkpointer=checkpointer)
        try:
            rec = run(resume=resume)
        except NotResumable as exc:  # the saved state does not fit after all: run it from the start
            job.resumed_from_step, job.rerun_after_restart, job.step = None, True, 0
            job.restart_history[-1] = dict(job.restart_history[-1], how="rerun", step=None, reason=str(exc)[:300])
            job.note = f"{cause}; run again from step 0 with the same seed (its saved loop state does not fit: {exc})"[:500]
            self.jobs.persist(job)
            rec = run(resume=None)
        restart = None
        if job.restarts:
            restart = {"restarts": job.restarts, "resumed_from_step": job.resumed_from_step,
                       "rerun_after_restart": job.rerun_after_restart, "history": list(job.restart_history)}
        rec.config["app"] = {"session_id": spec.session_id, "goal_name": spec.goal_name, "label": spec.label,
                             "job_id": job.id, **({"restart": restart} if restart else {})}
        fm = dict(rec.summary.get("final_metrics", {}))
        metrics = {"final_distance": rec.summary.get("final_distance"), "initial_distance": rec.summary.get("initial_distance"),
                   "best_distance": rec.summary.get("best_distance"), "success": rec.summary.get("success"),
                   "fallbacks": rec.summary.get("fallbacks"), **fm}
        summary = {"created": time.time(), "seed": spec.seed, "goal_name": spec.goal_name, "steps": rec.num_steps,
                   "frames": int(rec.arrays["scene_points"].shape[0]), "steering": spec.steering.model_dump(),
                   "checkpoint": ck.name, "label": spec.label, "wall_s": round(time.time() - t0, 3), "metrics": metrics,
                   "job_id": job.id, **({"restart": restart} if restart else {})}
        orphan = self.store.rollout_dir(spec.session_id, rid)
        if again and orphan.exists():  # put in place by an earlier run that died before listing it: not a record of its own
            shutil.rmtree(orphan, ignore_errors=True)
        self.store.save_rollout(spec.session_id, rid, lambda d: rec.save(d, imagined_float16=True), summary,
                                admit=lambda n: self.quota.admit(spec.session_id, n, "rollout", "the rollout record"))
        job.rollout_id = rid
        job.metrics = metrics

    def _adopt_record(self, job: Job, rid: str) -> bool:
        """True (and the job is complete) when its rollout record is already listed in its session: the earlier
        run stored it and the server stopped before the job was marked done. Never stored twice."""
        try:
            summary = self.store.rollout_summary(job.spec.session_id, rid)
        except NotFound:
            return False
        job.rollout_id, job.metrics = rid, summary.get("metrics")
        job.step, job.progress = job.spec.max_steps, 1.0
        job.restarted("kept", reason="its rollout record was stored before the server stopped")
        job.note = f"{(job.note or 'interrupted by a server restart').split(';')[0]}; its rollout record was already stored"
        return True

    @staticmethod
    def _saved_loop(path: Path | None, fingerprint: dict) -> tuple[dict | None, str]:
        """(the saved loop state of the job, "") or (None, why it cannot be continued)."""
        if path is None:
            return None, "jobs are not persisted"
        try:
            state = load_state(path)
        except FileNotFoundError:
            return None, "no loop state was saved before the interruption"
        except (NotResumable, OSError) as exc:
            return None, f"its saved loop state is unusable ({exc})"[:300]
        if state.pop("app", None) != fingerprint:
            return None, "its saved loop state belongs to other settings (checkpoint, steering or scene changed)"
        return state, ""

    def imagine(self, task: str, state: dict, goal, steering: Steering | dict | None = None,
                checkpoint: str | None = None) -> dict:
        """K imagined futures from ``state`` (initial-state arrays) toward ``goal`` (validated), no execution.

        Used by the UI's live preview after every goal edit; returns ``SteeringResult.info`` arrays (the
        policy's own ``preview``). A checkpoint that predicts no scene (a diffusion baseline) is refused.
        """
        pts = self.validate_goal(task, goal)
        steer = _steering(steering, enabled=True)
        ck = self.resolve_checkpoint(task, checkpoint)
        self._check_predicts_scene(ck, "a preview of imagined futures")
        return self.backend.imagine(task=task, checkpoint=ck, state=state, goal=pts, steering=steer)

    def job(self, job_id: str) -> dict:
        return self.jobs.get(job_id).public()

    def list_jobs(self, status: str | None = None, session_id: str | None = None, limit: int = 100) -> list[dict]:
        """Public records of the jobs (optionally of one ``status`` / session), newest first, at most ``limit``
        (the pool keeps a bounded history of finished jobs)."""
        if session_id is not None:
            check_id(session_id, "session id")
        jobs = [j for j in self.jobs.list() if (status is None or j.status == status)
                and (session_id is None or j.spec.session_id == session_id)]
        jobs.sort(key=lambda j: j.created, reverse=True)
        return [j.public() for j in jobs[: max(int(limit), 0)]]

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
            self.store.listed_rollout_dir(sid, rollout_id)  # NotFound when its folder is gone
            last = int(rm.get("frames", rm.get("steps", 0) + 1)) - 1
            if not (0 <= step <= last):
                raise ServiceError(f"step must be in [0, {last}] for rollout {rollout_id}, got {step}")
        elif step != 0:
            raise ServiceError("step needs a rollout_id")
        if self._renderer is None:
            raise RendererUnavailable("no screenshot renderer: start with `defwam serve` (viser + headless chromium)")
        if save and not meta.get("demo"):
            self.quota.check(sid, "screenshot", "a new screenshot")  # 507 before rendering when it could not be kept
        with self._render_lock:
            t0 = time.time()
            try:
                png = self._renderer.render(sid, rollout_id, int(step), int(depth), cam, int(width), int(height))
            except (TimeoutError, RuntimeError, OSError) as exc:  # the headless browser died / hung: 503, not 500
                raise RendererUnavailable(f"screenshot renderer failed: {type(exc).__name__}: {exc}"[:400]) from None
            dt = time.time() - t0
        info = {"rollout_id": rollout_id, "step": step, "depth": depth, "camera": cam, "width": width, "height": height,
                "render_s": round(dt, 3), "created": time.time()}
        if save and not meta.get("demo"):  # a demo is rendered, never changed: no copy is kept in it
            name = f"shot-{time.strftime('%Y%m%d-%H%M%S')}-{new_id()[:4]}"
            self.store.save_screenshot(sid, name, png, info,
                                       admit=lambda n: self.quota.admit(sid, n, "screenshot", "the screenshot"))
            info["name"] = name
        return png, info

    def screenshot_png(self, sid: str, name: str) -> bytes:
        """A stored screenshot's PNG bytes (:class:`NotFound` when there is none)."""
        p = self.store.screenshot_path(sid, name)
        if not p.is_file():
            raise NotFound(f"screenshot {name!r} not found")
        return p.read_bytes()

    def save_screenshot(self, sid: str, name: str, png: bytes, info: dict) -> None:
        """Keep ``png`` as screenshot ``name`` of session ``sid`` (listed in session.json with ``info``)."""
        self._writable(sid)
        self.store.save_screenshot(sid, name, png, info,
                                   admit=lambda n: self.quota.admit(sid, n, "screenshot", "the screenshot"))

    def health(self) -> dict:
        """Cheap status: uptime, session count (cached, no session.json read), job counts, renderer, limits."""
        return {
            "status": "ok",
            "uptime_s": round(time.time() - self.started, 1),
            "sessions": self.store.count(),
            "jobs": self.jobs.counts(),
            "renderer": self.can_render,
            "limits": {"max_pending_jobs": self.jobs.max_pending, "job_history": self.jobs.max_history,
                       "max_sessions": self.max_sessions, "max_rollouts_per_session": self.max_rollouts_per_session,
                       "session_quota_bytes": self.quota.session_bytes, "total_quota_bytes": self.quota.total_bytes},
            "disk": {"used_bytes": self.quota.last_total, "evicted": dict(self.quota.evicted)},
        }

    def shutdown(self, timeout: float = 10.0) -> None:
        """Stop the job pool: running jobs are interrupted and re-queued on disk (resumed by the next start)."""
        self.jobs.shutdown(timeout=timeout)

    # --- inspector (issue 17) ---
    def session_jobs(self, sid: str, limit: int = 20) -> list[dict]:
        """Public records of the jobs of session ``sid`` (queued, running and finished ones), newest first."""
        jobs = [j.public() for j in self.jobs.list() if j.spec.session_id == sid]
        jobs.sort(key=lambda j: j.get("created") or 0.0, reverse=True)
        return jobs[: max(int(limit), 0)]

    def checkpoint_card(self, task: str, name: str | None = None) -> dict | None:
        """What the inspector shows next to a checkpoint's name: ``{name, task, method, label, step, val, best_val,
        eval}`` from its ``CheckpointInfo`` (training step, validation losses from config.json; eval numbers,
        e.g. ``{"success_rate": ..., "l2": ...}``, from an ``eval.json`` shipped beside it); None if there is no
        such checkpoint."""
        cks = self.checkpoints(task)
        ck = cks[0] if (name in (None, "", "newest") and cks) else next((c for c in cks if c["name"] == name), None)
        if ck is None:
            return None
        try:
            info = self.backend.checkpoint_info(Path(ck["path"]))
        except (OSError, ValueError):
            return None

        def finite(v):
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

        out = {"name": ck["name"], "task": info.task, "method": info.method, "label": info.label, "step": info.step,
               "val": {k: v for k, v in info.val.items() if finite(v)} or None,
               "best_val": info.best_val if info.best_val is not None and math.isfinite(info.best_val) else None,
               "eval": {k: v for k, v in info.eval.items() if isinstance(v, (int, float, str, bool))} or None}
        return out

    def goal_from_sketch(self, sid: str, points, height: float = 0.02, seed: int = 0) -> np.ndarray:
        """A goal for session ``sid`` from a sketch (what the UI's Sketch mode does; for a REST route too).

        Rope tasks: ``points (M >= 2, 2|3)`` is a stroke on the table; the rope's particles are laid along it
        at the rope's own spacing (:func:`app.sketch.rope_from_stroke`, length from the session's initial rope).
        Granular: ``points (M >= 3, 2|3)`` is a footprint polygon filled up to ``height`` metres
        (:func:`app.sketch.sand_from_footprint`). Returns validated goal points ``(N, 3) float32``.
        """
        from app import sketch

        meta = self.store.meta(sid)
        task = meta["task"]
        try:
            pts = np.asarray(points, dtype=np.float64)
        except (TypeError, ValueError):
            raise ServiceError("sketch points must be a list of [x, y] or [x, y, z] numbers") from None
        if pts.ndim != 2 or pts.shape[1] not in (2, 3) or not (2 <= len(pts) <= 4096):
            raise ServiceError(f"sketch points must be (M, 2|3) with 2 <= M <= 4096, got shape {tuple(pts.shape)}")
        if not np.isfinite(pts).all():
            raise ServiceError("sketch points contain NaN/inf")
        lo, hi = np.asarray(self.workspace()[0]), np.asarray(self.workspace()[1])
        if (pts[:, :2] < lo[:2] - 1e-6).any() or (pts[:, :2] > hi[:2] + 1e-6).any():
            raise ServiceError(f"sketch points must lie inside the workspace x/y {lo[:2].tolist()}..{hi[:2].tolist()}")
        info = self.backend.task_info(task)
        r = float(info.get("particle_radius", 0.005))
        state = self.store.state(sid)
        n = int(info["num_particles"])
        try:
            if get_task(task).sketch == "footprint":
                goal = sketch.sand_from_footprint(pts, n, float(height), r, seed=int(seed))
            else:
                goal = sketch.rope_from_stroke(pts, n, sketch.rope_length(state["scene_points"]), r)
        except ValueError as exc:
            raise ServiceError(f"sketch: {exc}") from None
        goal = goal_edit.keep_sensible(goal, self.workspace(), z_floor=0.5 * r)
        return self.validate_goal(task, goal)


def _shutting_down(job: Job) -> bool:
    """The server is stopping and wants ``job`` back in the queue (not a cancel by a user)."""
    return job.cancel_event.is_set() and job.requeue_on_cancel and not job.user_cancelled


def _weights_mtime(ck: Path) -> float | None:
    """Modification time of a checkpoint's newest file (its weights rewritten -> another policy)."""
    try:
        return max(p.stat().st_mtime for p in Path(ck).iterdir() if p.is_file())
    except (OSError, ValueError):
        return None


def _steering(value, **defaults) -> Steering:
    """``value`` (a :class:`~app.schemas.Steering`, a dict or None) as a ``Steering``; ServiceError when invalid."""
    try:
        return Steering.parse(value, **defaults)
    except ValueError as exc:
        raise ServiceError(str(exc)) from None


def _safe_name(name: str) -> bool:
    import re

    return bool(re.match(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}(/[A-Za-z0-9][A-Za-z0-9._-]{0,127})?$", name)) and ".." not in name


__all__ = ["Service", "ServiceError", "RendererUnavailable", "StoreError", "NotFound", "Damaged", "QueueFull", "Conflict", "ReadOnly",
           "QuotaExceeded",
           "RolloutSpec", "Steering", "Job", "JobPool",
           "validate_camera", "camera_default", "Cancelled"]
