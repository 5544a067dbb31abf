"""A trial summary: the rollouts of one batch (one ``submit_rollouts`` call: every goal x seed, sharing a batch id)
or a session's rollouts of one checkpoint, as ``defwam eval`` reports a run: one row per trial (seed, checkpoint,
final / initial goal distance, final per-particle L2 in cm, grasped, success, steps) and the aggregates (N, success
rate, median / mean / quartiles of final over initial, a histogram of it on fixed bins over [0, 1.5] plus the count
above). A part of :class:`app.service.Service` (uses its ``store``, ``jobs`` and ``checkpoints``)."""

from __future__ import annotations

import math
import threading

import numpy as np

from app.service.errors import ServiceError
from app.store import NotFound, check_id
from defwam.tasks import get_task

RATIO_BINS = tuple(round(0.1 * i, 1) for i in range(16))
"""Histogram edges of final / initial goal distance: 15 bins of 0.1 over [0, 1.5] (the last one closed); a trial
above 1.5 is counted in ``above`` (so the counts and ``above`` sum to the trials with a ratio)."""


def _num(v) -> float | None:
    """``v`` as a finite float, else None (JSON has no NaN)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    return float(v)


def _int(v) -> int | None:
    return v if isinstance(v, int) and not isinstance(v, bool) else None


def _str(v) -> str | None:
    return v if isinstance(v, str) and v else None


def histogram(ratios: list[float]) -> dict:
    """``{"edges", "counts", "above"}`` of the finite ``ratios`` on :data:`RATIO_BINS`."""
    edges = np.asarray(RATIO_BINS)
    r = np.asarray(ratios, np.float64)
    counts, _ = np.histogram(r[r <= edges[-1]], bins=edges)
    return {"edges": list(RATIO_BINS), "counts": [int(c) for c in counts], "above": int((r > edges[-1]).sum())}


def aggregate(rows: list[dict]) -> dict:
    """N, success rate (over trials whose task defines success; None when none does), grasp rate, final / initial
    (median, mean, quartiles, min, max, histogram) and mean / median final L2 (cm) of per-trial ``rows``."""
    ratios = [r["final_over_initial"] for r in rows if r["final_over_initial"] is not None]
    succ = [bool(r["success"]) for r in rows if r["success"] is not None]
    grasp = [bool(r["grasped"]) for r in rows if r["grasped"] is not None]
    l2 = [r["final_l2_cm"] for r in rows if r["final_l2_cm"] is not None]

    def stats(v: list[float]) -> dict | None:
        if not v:
            return None
        a = np.asarray(v, np.float64)
        q1, med, q3 = (float(x) for x in np.percentile(a, [25, 50, 75]))
        return {"n": int(a.size), "mean": float(a.mean()), "median": med, "q1": q1, "q3": q3,
                "min": float(a.min()), "max": float(a.max())}

    return {"n": len(rows), "successes": int(sum(succ)) if succ else None,
            "success_rate": float(np.mean(succ)) if succ else None, "success_n": len(succ),
            "grasp_rate": float(np.mean(grasp)) if grasp else None,
            "final_over_initial": stats(ratios), "final_l2_cm": stats(l2), "histogram": histogram(ratios)}


class Trials:
    """Trial summaries of a session's rollouts (mixed into :class:`app.service.Service`)."""

    def trials(self, sid: str, *, batch: str | None = None, checkpoint: str | None = None) -> dict:
        """The trials of batch ``batch`` (a ``submit_rollouts`` call) or of checkpoint ``checkpoint`` (its name as
        listed by :meth:`checkpoints`) in session ``sid``: exactly one of the two. Returns ``{"session_id",
        "batch", "checkpoint", "rows", "summary", "jobs"}``: ``rows`` one per stored rollout (oldest first),
        ``summary`` from :func:`aggregate`, ``jobs`` the batch's jobs still known to the pool by status (queued /
        running ones are not rows yet) and ``complete`` (none of them queued or running).

        :class:`NotFound` for an unknown session, a batch with no job or rollout in it, or a checkpoint neither
        listed for the session's task nor used by one of its rollouts; :class:`ServiceError` for a bad query."""
        if (batch is None) == (checkpoint is None):
            raise ServiceError("give exactly one of batch (a batch id from POST /api/rollouts) or checkpoint (a name)")
        meta = self.store.meta(sid)
        if batch is not None:
            check_id(batch, "batch id")
            ours = [r for r in meta.get("rollouts", []) if r.get("batch") == batch]
            jobs = [j for j in self.jobs.list() if j.spec.session_id == sid and j.spec.batch == batch]
            if not ours and not jobs:
                raise NotFound(f"no trials of batch {batch!r} in session {sid!r}")
        else:
            ours = [r for r in meta.get("rollouts", []) if _of_checkpoint(r, checkpoint)]
            listed = {c["name"] for c in self.checkpoints(meta["task"])}
            if not ours and checkpoint not in listed:
                raise NotFound(f"checkpoint {checkpoint!r} is not one of task {meta['task']!r} ({sorted(listed)}) and "
                               f"drove no rollout of session {sid!r}")
            jobs = [j for j in self.jobs.list() if j.spec.session_id == sid
                    and (j.spec.checkpoint == checkpoint or (j.spec.checkpoint or "").rsplit("/", 1)[-1] == checkpoint)]
        grips = get_task(meta["task"]).robot_kind == "gripper"
        rows = [self._trial_row(sid, r, grips) for r in sorted(ours, key=lambda r: _num(r.get("created")) or 0.0)]
        counts = {s: 0 for s in ("queued", "running", "done", "failed", "cancelled")}
        errors = []
        for j in jobs:
            counts[j.status] = counts.get(j.status, 0) + 1
            if j.status == "failed" and len(errors) < 10:
                errors.append({"job_id": j.id, "seed": j.spec.seed, "error": (j.error or "")[:300]})
        return {"session_id": sid, "task": meta["task"], "batch": batch, "checkpoint": checkpoint, "rows": rows,
                "summary": aggregate(rows), "jobs": {**counts, "total": len(jobs), "errors": errors},
                "complete": counts["queued"] + counts["running"] == 0}

    def _trial_row(self, sid: str, r: dict, grips: bool = True) -> dict:
        """One trial from a rollout's summary (its own ``metrics``) and, for ``grasped``, its record's ``held``
        array (did the gripper hold a particle at some step; None for a robot that cannot grasp (the paddle) or a
        record without it)."""
        m = r.get("metrics") if isinstance(r.get("metrics"), dict) else {}
        fd, i0 = _num(m.get("final_distance")), _num(m.get("initial_distance"))
        l2 = _num(m.get("l2"))
        s = m.get("success")
        return {"rollout_id": r["id"], "seed": _int(r.get("seed")),
                "checkpoint": _str(r.get("checkpoint_ref")) or _str(r.get("checkpoint")),
                "goal_name": _str(r.get("goal_name")), "batch": _str(r.get("batch")), "job_id": _str(r.get("job_id")),
                "initial_distance": i0, "final_distance": fd,
                "final_over_initial": fd / i0 if fd is not None and i0 else None,
                "final_l2_cm": 100.0 * l2 if l2 is not None else None,
                "grasped": self._grasped(sid, r["id"]) if grips else None,
                "success": s if isinstance(s, bool) else None, "steps": _int(r.get("steps"))}

    def _grasped(self, sid: str, rid: str) -> bool | None:
        """True when rollout ``rid`` held a particle at some step (only its ``held`` array is read, then cached)."""
        cache = self.__dict__.setdefault("_grasp_cache", {})
        lock = self.__dict__.setdefault("_grasp_lock", threading.Lock())
        with lock:
            if (sid, rid) in cache:
                return cache[(sid, rid)]
        try:
            npz, _ = self.store.rollout_files(sid, rid)
            with np.load(npz, allow_pickle=False) as z:
                out = bool(np.asarray(z["held"]).any()) if "held" in z.files else None
        except (NotFound, OSError, ValueError, KeyError):
            return None  # a missing / damaged record: its other numbers still count
        with lock:
            if len(cache) > 10000:
                cache.clear()
            cache[(sid, rid)] = out
        return out


def _of_checkpoint(r: dict, name: str) -> bool:
    """Rollout summary ``r`` was driven by checkpoint ``name`` (its listed name; older summaries keep only the
    checkpoint directory's own name)."""
    ref = r.get("checkpoint_ref")
    if ref:
        return ref == name
    return r.get("checkpoint") == name.rsplit("/", 1)[-1]
