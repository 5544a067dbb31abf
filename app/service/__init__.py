"""The service layer: sessions, rollout jobs and screenshots. The UI (viser) and the API (FastAPI) call this.

- :class:`Service` (:mod:`app.service.service`) owns a :class:`~app.store.SessionStore` (sessions on disk), a
  :class:`JobPool` (rollouts in background worker threads with progress, cancellation and per-job error capture)
  and an optional screenshot renderer (set by ``defwam serve``; see :mod:`app.screenshot`). Its methods live in
  one module per part: :mod:`~app.service.catalog` (tasks, presets, goal validation, checkpoints),
  :mod:`~app.service.sessions`, :mod:`~app.service.rollouts` (rollout jobs, imagined futures),
  :mod:`~app.service.screenshots`, :mod:`~app.service.recordings` (a rollout as a ``.viser`` / ``.rrd`` file),
  :mod:`~app.service.trials` (a batch's or a checkpoint's trials as a ``defwam eval``-style summary).
- :mod:`~app.service.jobs`: :class:`RolloutSpec`, :class:`Job`, :class:`JobPool`; :mod:`~app.service.camera`:
  camera defaults and validation; :mod:`~app.service.errors`: the refusals (one per HTTP answer).
- The simulator / policy / model are reached only through :mod:`app.backend`, so this package holds no
  knowledge of their internals.

This module is the package's public surface: everything the faces (``app.api``, ``app.ui``), the CLI, the
benchmarks and the tests import from ``app.service``.
"""

from app.quota import QuotaExceeded
from app.schemas import Steering
from app.service.camera import CAMERA_MAX_M, camera_default, validate_camera
from app.service.errors import Cancelled, Conflict, NotInstalled, QueueFull, ReadOnly, RendererUnavailable, ServiceError
from app.service.jobs import FINISHED, Job, JobPool, RolloutSpec
from app.service.service import Service
from app.store import Damaged, NotFound, StoreError

__all__ = ["Service", "ServiceError", "RendererUnavailable", "StoreError", "NotFound", "Damaged", "QueueFull", "Conflict", "ReadOnly",
           "QuotaExceeded", "NotInstalled",
           "RolloutSpec", "Steering", "Job", "JobPool", "FINISHED", "CAMERA_MAX_M",
           "validate_camera", "camera_default", "Cancelled"]
