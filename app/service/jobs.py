"""Rollout jobs: what one rollout is (:class:`RolloutSpec`), its polled state (:class:`Job`) and the bounded pool
of worker threads that runs, persists, cancels and restores them (:class:`JobPool`). Knows nothing of sessions or
the simulator: the work is the ``fn(job)`` it is given (``Service._run_job``)."""

from __future__ import annotations

import concurrent.futures
import math
import statistics
import threading
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from app.schemas import Steering
from app.service.errors import Cancelled, QueueFull, ServiceError
from app.store import NotFound, check_id
from defwam.rollout.resume import Suspended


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
    batch: str = ""
    """The id of the batch (one ``submit_rollouts`` call) the rollout belongs to: its trial summary groups by it."""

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
            "batch": s.batch,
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
                       "steering": s.steering.model_dump(), "checkpoint": s.checkpoint, "label": s.label, "batch": s.batch}
        return out

    @classmethod
    def from_record(cls, rec: dict, goal: np.ndarray | None) -> "Job":
        sp = rec["spec"]
        spec = RolloutSpec(str(sp["session_id"]), int(sp["seed"]), np.zeros((0, 3), np.float32) if goal is None else goal,
                           goal_name=str(sp.get("goal_name", "session")), max_steps=int(sp.get("max_steps", 40)),
                           steering=Steering.parse(sp.get("steering")), checkpoint=sp.get("checkpoint"),
                           label=str(sp.get("label", "")), batch=str(sp.get("batch", "")))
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
