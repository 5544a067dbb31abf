"""FastAPI routes: a thin face over :class:`app.service.Service` (OpenAPI docs at ``/docs``).

Every body is a pydantic model; point clouds are checked for shape, NaN/inf, emptiness, size and the
workspace (by the service), and any refusal is a 4xx with a ``detail`` message saying what is wrong.
Nothing is written before all inputs of a request are valid.
"""

from __future__ import annotations

import math
from typing import Literal

from fastapi import FastAPI, File, Request, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from app import goal_edit
from app.service import RendererUnavailable, Service, ServiceError
from app.store import NotFound, StoreError

Vec3 = tuple[float, float, float]


def _finite_cloud(v):
    if v is None:
        return v
    if len(v) == 0:
        raise ValueError("point cloud is empty")
    if len(v) > goal_edit.MAX_POINTS:
        raise ValueError(f"too many points ({len(v)} > {goal_edit.MAX_POINTS})")
    for i, p in enumerate(v):
        if not all(math.isfinite(c) for c in p):
            raise ValueError(f"point {i} contains NaN or inf")
    return v


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class CameraIn(Strict):
    """Camera: position and look-at point in metres (world frame, z up), vertical field of view in degrees."""

    position: Vec3 | None = None
    look_at: Vec3 | None = None
    fov: float | None = Field(None, gt=5, lt=120)

    @field_validator("position", "look_at")
    @classmethod
    def _fin(cls, v):
        if v is not None and not all(math.isfinite(c) for c in v):
            raise ValueError("must be finite")
        return v


class GoalIn(Strict):
    """One goal: exactly one of the session's goal (``session: true``), a preset name, or points (N_s, 3)."""

    session: bool | None = None
    preset: str | None = Field(None, max_length=64)
    points: list[Vec3] | None = None
    name: str | None = Field(None, max_length=64)

    _check_points = field_validator("points")(classmethod(lambda cls, v: _finite_cloud(v)))

    @model_validator(mode="after")
    def _one(self):
        n = sum(x is not None and x is not False for x in (self.session, self.preset, self.points))
        if n != 1:
            raise ValueError("a goal needs exactly one of 'session', 'preset' or 'points'")
        return self


class SessionCreate(Strict):
    task: Literal["rope", "rope-hang", "granular"]
    seed: int = Field(0, ge=0, lt=2**31)
    name: str = Field("", max_length=200)
    notes: str = Field("", max_length=10000)
    goal_preset: str | None = Field(None, max_length=64)
    goal: list[Vec3] | None = None
    scene_config: dict | None = None
    camera: CameraIn | None = None

    _check_goal = field_validator("goal")(classmethod(lambda cls, v: _finite_cloud(v)))


class SessionPatch(Strict):
    name: str | None = Field(None, max_length=200)
    notes: str | None = Field(None, max_length=10000)
    camera: CameraIn | None = None


class GoalPut(Strict):
    points: list[Vec3]
    name: str = Field("custom", max_length=64)

    _check_points = field_validator("points")(classmethod(lambda cls, v: _finite_cloud(v)))


class SteeringIn(Strict):
    enabled: bool = False
    num_samples: int = Field(8, ge=1, le=64)
    sigma: float = Field(0.01, ge=0.0, le=0.2)
    depth: int = Field(2, ge=1, le=16)


class RolloutRequest(Strict):
    """A batch of rollouts: every goal x every seed becomes one job."""

    session_id: str = Field(..., max_length=64)
    goals: list[GoalIn] | None = Field(None, max_length=64)
    seeds: list[int] | None = Field(None, max_length=64)
    max_steps: int = Field(40, ge=1, le=2000)
    steering: SteeringIn = Field(default_factory=SteeringIn)
    checkpoint: str | None = Field(None, max_length=128)
    label: str = Field("", max_length=200)

    @field_validator("seeds")
    @classmethod
    def _seeds(cls, v):
        if v is not None:
            if len(v) == 0:
                raise ValueError("seeds must not be empty")
            if any(s < 0 or s >= 2**31 for s in v):
                raise ValueError("seeds must be in [0, 2^31)")
        return v


class ScreenshotRequest(Strict):
    session_id: str = Field(..., max_length=64)
    rollout_id: str | None = Field(None, max_length=64)
    step: int = Field(0, ge=0)
    depth: int = Field(0, ge=0, le=64)
    camera: CameraIn | None = None
    width: int = Field(1280, ge=64, le=1920)
    height: int = Field(720, ge=64, le=1080)
    save: bool = True


def _cam(c: CameraIn | None) -> dict | None:
    return None if c is None else c.model_dump(exclude_none=True)


def create_app(service: Service) -> FastAPI:
    """The FastAPI application over ``service``."""
    app = FastAPI(title="defwam inspector API", version="0.1.0",
                  description="Sessions, batch rollouts and screenshots of the DefWAM inspector.")

    @app.exception_handler(ServiceError)
    async def _svc(_: Request, exc: ServiceError):
        return JSONResponse({"detail": str(exc)}, status_code=503 if isinstance(exc, RendererUnavailable) else 422)

    @app.exception_handler(NotFound)
    async def _nf(_: Request, exc: NotFound):
        return JSONResponse({"detail": str(exc)}, status_code=404)

    @app.exception_handler(StoreError)
    async def _st(_: Request, exc: StoreError):
        return JSONResponse({"detail": str(exc)}, status_code=400)

    @app.exception_handler(RequestValidationError)
    async def _val(_: Request, exc: RequestValidationError):
        msgs = []
        for e in exc.errors():
            loc = ".".join(str(x) for x in e.get("loc", ()) if x != "body")
            msgs.append(f"{loc}: {e.get('msg')}" if loc else str(e.get("msg")))
        return JSONResponse({"detail": "; ".join(msgs)[:2000], "errors": [
            {"loc": list(map(str, e.get("loc", ()))), "msg": str(e.get("msg"))} for e in exc.errors()[:20]]},
            status_code=422)

    @app.get("/api/health")
    def health():
        return service.health()

    @app.get("/api/tasks")
    def tasks():
        return service.tasks()

    @app.get("/api/presets")
    def list_presets(task: str | None = None):
        from app import presets

        ts = [task] if task else list(presets.TASKS)
        try:
            return {t: presets.preset_names(t) for t in ts}
        except ValueError as exc:
            raise ServiceError(str(exc)) from None

    @app.get("/api/presets/{task}/{name}")
    def get_preset(task: str, name: str, session_id: str | None = None):
        obst = service.get_session(session_id).get("obstacles") if session_id else None
        pts = service.preset(task, name, obstacles=obst)
        return {"task": task, "name": name, "points": pts.tolist()}

    @app.get("/api/checkpoints")
    def checkpoints(task: str | None = None):
        return service.checkpoints(task)

    @app.get("/api/sessions")
    def list_sessions():
        return service.list_sessions()

    @app.post("/api/sessions", status_code=201)
    def create_session(body: SessionCreate):
        meta = service.create_session(
            body.task, seed=body.seed, scene_config=body.scene_config, goal=body.goal, goal_preset=body.goal_preset,
            name=body.name, notes=body.notes, camera=_cam(body.camera))
        return meta

    @app.get("/api/sessions/{sid}")
    def get_session(sid: str, arrays: bool = False):
        meta = service.get_session(sid)
        if arrays:
            meta = dict(meta, arrays={k: v.tolist() for k, v in service.session_arrays(sid).items()})
        return meta

    @app.patch("/api/sessions/{sid}")
    def patch_session(sid: str, body: SessionPatch):
        return service.update_session(sid, name=body.name, notes=body.notes, camera=_cam(body.camera))

    @app.delete("/api/sessions/{sid}", status_code=204)
    def delete_session(sid: str):
        service.delete_session(sid)
        return Response(status_code=204)

    @app.get("/api/sessions/{sid}/goal")
    def get_goal(sid: str, format: Literal["json", "npy", "ply"] = "json"):
        pts = service.session_arrays(sid)["goal"]
        if format == "npy":
            return Response(goal_edit.to_npy(pts), media_type="application/octet-stream",
                            headers={"Content-Disposition": f'attachment; filename="{sid}-goal.npy"'})
        if format == "ply":
            return Response(goal_edit.to_ply(pts), media_type="text/plain",
                            headers={"Content-Disposition": f'attachment; filename="{sid}-goal.ply"'})
        return {"points": pts.tolist()}

    @app.put("/api/sessions/{sid}/goal")
    def put_goal(sid: str, body: GoalPut):
        return service.set_goal(sid, body.points, goal_name=body.name)

    @app.post("/api/sessions/{sid}/goal/upload")
    async def upload_goal(sid: str, file: UploadFile = File(...)):
        data = await file.read(64 * 1024 * 1024 + 1)
        if len(data) > 64 * 1024 * 1024:
            raise ServiceError("file too large (> 64 MiB)")
        try:
            pts = goal_edit.load_points_file(file.filename or "upload", data)
        except goal_edit.GoalError as exc:
            raise ServiceError(str(exc)) from None
        return service.set_goal(sid, pts, goal_name=f"upload:{(file.filename or '')[:40]}")

    @app.get("/api/sessions/{sid}/rollouts/{rid}")
    def get_rollout(sid: str, rid: str, arrays: bool = False):
        summary, rec = service.rollout(sid, rid)
        out = dict(summary, summary=rec.summary, config=rec.config,
                   arrays_shapes={k: list(v.shape) for k, v in rec.arrays.items()},
                   download={"npz": f"/api/sessions/{sid}/rollouts/{rid}/record.npz",
                             "json": f"/api/sessions/{sid}/rollouts/{rid}/record.json"})
        if arrays:
            out["arrays"] = {k: rec.arrays[k].tolist() for k in ("scene_points", "goal_distance", "steer_chosen")
                             if k in rec.arrays}
        return out

    @app.get("/api/sessions/{sid}/rollouts/{rid}/{fname}")
    def get_rollout_file(sid: str, rid: str, fname: Literal["record.npz", "record.json"]):
        npz, js = service.store.rollout_files(sid, rid)
        p = npz if fname == "record.npz" else js
        return Response(p.read_bytes(), media_type="application/octet-stream" if fname.endswith("npz") else "application/json",
                        headers={"Content-Disposition": f'attachment; filename="{sid}-{rid}-{fname}"'})

    @app.get("/api/sessions/{sid}/screenshots/{name}")
    def get_screenshot(sid: str, name: str):
        p = service.store.screenshot_path(sid, name)
        if not p.is_file():
            raise NotFound(f"screenshot {name!r} not found")
        return Response(p.read_bytes(), media_type="image/png")

    @app.post("/api/rollouts", status_code=202)
    def post_rollouts(body: RolloutRequest):
        jobs = service.submit_rollouts(
            body.session_id,
            goals=[g.model_dump(exclude_none=True) for g in body.goals] if body.goals else None,
            seeds=body.seeds, max_steps=body.max_steps, steering=body.steering.model_dump(),
            checkpoint=body.checkpoint, label=body.label)
        return {"job_ids": [j.id for j in jobs], "jobs": [f"/api/jobs/{j.id}" for j in jobs]}

    @app.get("/api/jobs")
    def list_jobs():
        return [j.public() for j in service.jobs.list()]

    @app.get("/api/jobs/{job_id}")
    def get_job(job_id: str):
        out = service.job(job_id)
        if out["rollout_id"]:
            out["rollout"] = f"/api/sessions/{out['session_id']}/rollouts/{out['rollout_id']}"
        return out

    @app.post("/api/jobs/{job_id}/cancel")
    def cancel_job(job_id: str):
        return service.cancel_job(job_id)

    @app.post("/api/screenshots", responses={200: {"content": {"image/png": {}}}})
    def post_screenshot(body: ScreenshotRequest):
        png, info = service.screenshot(
            body.session_id, rollout_id=body.rollout_id, step=body.step, depth=body.depth, camera=_cam(body.camera),
            width=body.width, height=body.height, save=body.save)
        headers = {"X-Render-Seconds": str(info["render_s"])}
        if info.get("name"):
            headers["X-Screenshot"] = f"/api/sessions/{body.session_id}/screenshots/{info['name']}"
        return Response(png, media_type="image/png", headers=headers)

    return app
