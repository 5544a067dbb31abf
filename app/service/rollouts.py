"""Rollouts of a session as jobs: validated batches queued all or nothing, the job body that runs one rollout
(continued from its saved loop state or re-run after a restart, its record stored once), job queries and the
live preview of imagined futures. A part of :class:`app.service.Service` (uses its ``store``, ``quota``,
``backend`` and ``jobs``: :class:`~app.service.jobs.JobPool`)."""

from __future__ import annotations

import functools
import shutil
import time
from pathlib import Path

import numpy as np

from app import goal_edit
from app.schemas import Steering
from app.service.errors import Cancelled, Conflict, ServiceError
from app.service.jobs import Job, RolloutSpec
from app.store import NotFound, check_id, new_id
from defwam.rollout.resume import Checkpointer, NotResumable, load_state, save_state


class Rollouts:
    """Rollout jobs and imagined futures (mixed into :class:`app.service.Service`)."""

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
        A demo session takes no rollouts (:class:`ReadOnly`): fork it first. The jobs of one call are one batch:
        they share ``job.spec.batch`` (a fresh id, also in each rollout's summary; :meth:`trials` summarises it)."""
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
        batch = new_id("b")  # every job of this call: one batch (its trial summary: Service.trials(sid, batch=...))
        specs = [
            RolloutSpec(sid, int(s), gp, goal_name=gn, max_steps=int(max_steps), steering=steer, checkpoint=checkpoint,
                        label=label, batch=batch)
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
                   "checkpoint": ck.name, "checkpoint_ref": spec.checkpoint, "batch": spec.batch, "label": spec.label,
                   "wall_s": round(time.time() - t0, 3), "metrics": metrics,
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

    def session_jobs(self, sid: str, limit: int = 20) -> list[dict]:
        """Public records of the jobs of session ``sid`` (queued, running and finished ones), newest first."""
        jobs = [j.public() for j in self.jobs.list() if j.spec.session_id == sid]
        jobs.sort(key=lambda j: j.get("created") or 0.0, reverse=True)
        return jobs[: max(int(limit), 0)]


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
