"""The service object: :class:`Service`, one thread-safe object that owns the session store, the disk quota, the
job pool, the backend and the screenshot renderer, and offers its parts' methods (:mod:`app.service.catalog`,
:mod:`~app.service.sessions`, :mod:`~app.service.rollouts`, :mod:`~app.service.screenshots`,
:mod:`~app.service.recordings`, :mod:`~app.service.trials`) as one surface."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from app.quota import DEFAULT_SESSION_BYTES, DEFAULT_TOTAL_BYTES, DiskQuota
from app.service.catalog import Catalog
from app.service.jobs import JobPool
from app.service.recordings import Recordings
from app.service.rollouts import Rollouts
from app.service.screenshots import Screenshots
from app.service.sessions import Sessions
from app.service.trials import Trials
from app.store import JobStore, SessionStore


class Service(Catalog, Sessions, Rollouts, Screenshots, Recordings, Trials):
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
        self._recording_lock = threading.Lock()
        self._recording_cache: dict = {}  # (sid, rid, created, format, frame, futures) -> file bytes (a few)
        self.restored = self.jobs.restore(self._run_job, resume=resume_jobs)
        """What :meth:`JobPool.restore` did at start: counts of resumed / failed / kept / unreadable jobs."""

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
