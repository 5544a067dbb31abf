"""FastAPI routes: a thin face over :class:`app.service.Service` (OpenAPI docs at ``/docs``).

Every body is a pydantic model (:mod:`app.schemas`); point clouds are checked for shape, NaN/inf, emptiness,
size and the workspace (by the service), and any refusal is a 4xx with a ``detail`` message saying what is
wrong. Nothing is written before all inputs of a request are valid.

Bounded work: request bodies are capped before they are parsed (:class:`app.guard.BodyLimitMiddleware`, 413),
JSON bodies must be sent as ``application/json`` (415 otherwise), their values are counted as they arrive (413
beyond :data:`app.schemas.MAX_JSON_ITEMS`) and they are parsed and validated off the event loop; ``.npy``
uploads are checked on their header and PLY uploads on their counts and line lengths before any point is read;
bodies and uploads from :data:`LARGE_BODY_BYTES` on go to a pool of parser processes with a deadline per
request (:class:`app.parsepool.ParserPool`: the worker is killed and replaced, the request gets 503), so one
costly body cannot hold the others up; a stalled body is a 408 (read timeout); the job queue is bounded (429
with ``Retry-After``); rollout records and screenshots have disk quotas (:mod:`app.quota`: the oldest records of
non-demo sessions are evicted, else 507). Every request passes :class:`app.guard.Guard` (Host / own-Origin allow-list; the
access token when one is set).
"""

from __future__ import annotations

import math
import threading
from typing import Literal

from fastapi import Depends, FastAPI, File, Path, Query, Request, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from pydantic.json_schema import models_json_schema
from starlette.concurrency import run_in_threadpool

from app import goal_edit, recording
from app.guard import READ_TIMEOUT_S, BodyLimitMiddleware, Guard, GuardMiddleware
from app.schemas import (  # noqa: F401 - re-exported for callers of the old names
    BODY_MODELS,
    ERROR_RESPONSES,
    CameraIn,
    GoalIn,
    GoalPut,
    RolloutRequest,
    ScreenshotRequest,
    SessionCreate,
    SessionFork,
    SessionPatch,
    SketchGoal,
    Steering,
    Strict,
    TaskName,
    TextGoalRequest,
    TrialsOut,
    Vec3,
    MAX_JSON_ITEMS,
    check_ply_header,
    parse_json_body,
    parse_upload,
)
from app.schemas import _ID_DOC, ID_PATTERN
from app.parsepool import DEFAULT_TIMEOUT_S as PARSE_TIMEOUT_S
from app.parsepool import DEFAULT_WORKERS as DEFAULT_PARSERS
from app.parsepool import ParserError, ParserPool, ParserUnavailable
from app.quota import QuotaExceeded
from app.service import Conflict, NotInstalled, QueueFull, RendererUnavailable, Service, ServiceError
from app.store import Damaged, NotFound, StoreError

MAX_BODY_BYTES = 16 * 1024 * 1024
"""Default cap on JSON request bodies (a 200,000-point goal at full float precision is ~13 MB)."""
MAX_UPLOAD_BYTES = 64 * 1024 * 1024
"""Default cap on goal file uploads (multipart)."""


LARGE_BODY_BYTES = 256 * 1024
"""JSON bodies and uploads from this size on are parsed in a parser process (the GIL stays free for the event
loop, the UI and every other request; a worker missing its deadline is killed and replaced)."""


class BodyParser:
    """Parses JSON bodies and goal uploads off the event loop: small ones (< ``large_bytes``) in a worker thread,
    larger ones in a :class:`app.parsepool.ParserPool` of ``workers`` lazily started ``spawn`` processes, each
    tied to this process's life (:mod:`app.lifeline`), with a deadline of ``timeout`` seconds per request (the
    worker is killed and replaced after it; the request gets 503). Work is bounded before it starts: JSON
    bodies are counted while they arrive (:data:`app.schemas.MAX_JSON_ITEMS` values at most, 413 beyond),
    ``.npy`` uploads are checked on their header, PLY uploads on their counts and line lengths. If parser
    processes cannot start here, bodies are parsed in threads from then on."""

    def __init__(self, large_bytes: int | None = LARGE_BODY_BYTES, *, workers: int = DEFAULT_PARSERS,
                 timeout: float = PARSE_TIMEOUT_S, max_items: int = MAX_JSON_ITEMS) -> None:
        self.large_bytes = large_bytes
        self.workers, self.timeout, self.max_items = int(workers), float(timeout), int(max_items)
        self._pool: ParserPool | None = None
        self._lock = threading.Lock()

    def _executor(self) -> ParserPool:
        with self._lock:
            if self._pool is None:
                self._pool = ParserPool(self.workers, self.timeout)  # its workers die with this process
            return self._pool

    async def run(self, fn, *args, size: int):
        """``fn(*args)`` in a parser process when ``size >= large_bytes`` (else, or when no process can start
        here, in a worker thread). :class:`app.parsepool.ParseTimeout` / ``ParserBusy`` pass through (503)."""
        if self.large_bytes is not None and size >= self.large_bytes:
            try:
                return await self._executor().run(fn, *args)
            except ParserUnavailable:  # no parser process here (e.g. a __main__ that cannot be re-imported)
                with self._lock:
                    if self._pool is not None and not self._pool.available:
                        self._pool.shutdown()
                        self._pool, self.large_bytes = None, None  # threads from now on
        return await run_in_threadpool(fn, *args)

    async def parse(self, model, raw: bytes):
        status, value = await self.run(parse_json_body, model.__name__, raw, self.max_items, size=len(raw))
        if status == "err":
            raise RequestValidationError(value)
        return value

    async def read(self, request: Request) -> bytes:
        """The request body, its values counted per chunk as it arrives (:func:`app.schemas.json_items`): 413
        as soon as there are more than ``max_items``, before the rest is read or anything is parsed."""
        from starlette.exceptions import HTTPException

        chunks, items = [], 1
        async for chunk in request.stream():
            items += chunk.count(b",")
            if items > self.max_items:
                raise HTTPException(413, f"request body holds more than {self.max_items} JSON values (the limit "
                                         "per request); refused before parsing")
            chunks.append(chunk)
        return b"".join(chunks)

    async def upload(self, filename: str, data: bytes, max_points: int = goal_edit.MAX_POINTS):
        """Points ``(N, 3)`` of an uploaded goal file (:func:`app.schemas.parse_upload`); GoalError when unusable."""
        status, value = await self.run(parse_upload, filename, data, max_points, size=len(data))
        if status == "err":
            raise goal_edit.GoalError(value)
        return value

    def shutdown(self) -> None:
        with self._lock:
            if self._pool is not None:
                self._pool.shutdown()
                self._pool = None


def check_json_content_type(content_type: str | None) -> None:
    """415 unless ``content_type`` is ``application/json`` (parameters such as ``charset`` allowed). Bodies sent
    as ``text/plain`` (which a page of another site may send without a CORS preflight) are never parsed."""
    mt = (content_type or "").split(";", 1)[0].strip().lower()
    if mt != "application/json":
        from starlette.exceptions import HTTPException

        got = f"got {content_type[:80]!r}" if content_type else "none was given"
        raise HTTPException(415, f"unsupported media type: the body must be JSON sent with 'Content-Type: "
                                 f"application/json' ({got})")


def json_body(model):
    """A dependency giving the request body as ``model``, parsed and validated off the event loop (415 before
    anything is read unless it is sent as ``application/json``)."""

    async def dep(request: Request):
        check_json_content_type(request.headers.get("content-type"))
        parser = getattr(request.app.state, "body_parser", None) or BodyParser(None)
        raw = await parser.read(request)
        return await parser.parse(model, raw)

    return Depends(dep)


_ERR = {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorOut"}}}


def _body_doc(model, quota: bool = False, also_503: str = "") -> dict:
    out = {"requestBody": {"required": True, "content": {"application/json": {
        "schema": {"$ref": f"#/components/schemas/{model.__name__}"}}}},
        "responses": {"415": {"description": "Body not sent as application/json", "content": _ERR},
                      "503": {"description": also_503 + "Parsing the body missed its deadline (the parser process was "
                                             "stopped), or every parser process stayed busy; see Retry-After",
                              "content": _ERR}}}
    if quota:
        out["responses"]["507"] = {"description": "Disk quota of rollout records / screenshots reached and eviction "
                                                  "cannot make room (or is off)", "content": _ERR}
    return out


def _id(what: str):
    """A path parameter holding an id: pattern documented, checked by the store (400 with the rule in words)."""
    return Path(..., max_length=64, description=f"{what} id", json_schema_extra=_ID_DOC)


SID, RID, JID, SHOT = _id("session"), _id("rollout"), _id("job"), _id("screenshot")


def _cam(c: CameraIn | None) -> dict | None:
    return None if c is None else c.model_dump(exclude_none=True)


def create_app(service: Service, *, guard: Guard | None | Literal[False] = None, max_body_bytes: int = MAX_BODY_BYTES,
               max_upload_bytes: int = MAX_UPLOAD_BYTES, large_body_bytes: int | None = LARGE_BODY_BYTES,
               read_timeout: float | None = READ_TIMEOUT_S, parsers: int = DEFAULT_PARSERS,
               parse_timeout: float = PARSE_TIMEOUT_S, max_json_items: int = MAX_JSON_ITEMS) -> FastAPI:
    """The FastAPI application over ``service``.

    Args:
        guard: Host / Origin / token checks (default: loopback only, no token; ``False``: none, for in-process
            use behind another guard).
        max_body_bytes: cap on JSON bodies (413 beyond), checked before parsing.
        max_upload_bytes: cap on goal uploads (413 beyond).
        large_body_bytes: JSON bodies and uploads from this size on are parsed in a parser process (None:
            always a thread).
        read_timeout: a request body pausing longer than this (seconds) is answered 408 (None: no limit).
        parsers: parser processes (started lazily).
        parse_timeout: deadline of one body in a parser process, seconds (then the process is killed, 503).
        max_json_items: most JSON values in one body (413 beyond, counted as it arrives).
    """
    if guard is None:
        guard = Guard("127.0.0.1")
    parser = BodyParser(large_body_bytes, workers=parsers, timeout=parse_timeout, max_items=max_json_items)
    app = FastAPI(title="defwam inspector API", version="0.2.0", responses=ERROR_RESPONSES,
                  description="Sessions, batch rollouts and screenshots of the DefWAM inspector. Every refusal is a 4xx "
                              "with a `detail` message; 422 answers add per-field `errors`.")
    app.state.body_parser = parser
    app.router.on_shutdown.append(parser.shutdown)
    app.add_middleware(BodyLimitMiddleware, max_bytes=max_body_bytes, max_upload_bytes=max_upload_bytes,
                       read_timeout=read_timeout)
    if guard:
        app.add_middleware(GuardMiddleware, guard=guard)  # added last = outermost: checked before the body is read

    def err(status: int, exc: Exception, headers: dict | None = None) -> JSONResponse:
        return JSONResponse({"detail": str(exc)[:2000]}, status_code=status, headers=headers)

    @app.exception_handler(ServiceError)
    async def _svc(_: Request, exc: ServiceError):
        return err(503 if isinstance(exc, RendererUnavailable) else 501 if isinstance(exc, NotInstalled) else 422, exc)

    @app.exception_handler(ParserError)
    async def _parser(_: Request, exc: ParserError):
        return err(503, exc, {"Retry-After": str(int(math.ceil(exc.retry_after)))})

    @app.exception_handler(QuotaExceeded)
    async def _quota(_: Request, exc: QuotaExceeded):
        return err(507, exc)

    @app.exception_handler(QueueFull)
    async def _full(_: Request, exc: QueueFull):
        return err(429, exc, {"Retry-After": str(int(math.ceil(exc.retry_after)))})

    @app.exception_handler(Conflict)
    async def _conflict(_: Request, exc: Conflict):
        return err(409, exc)

    @app.exception_handler(NotFound)
    async def _nf(_: Request, exc: NotFound):
        return err(404, exc)

    @app.exception_handler(Damaged)
    async def _damaged(_: Request, exc: Damaged):
        return err(409, exc)

    @app.exception_handler(StoreError)
    async def _st(_: Request, exc: StoreError):
        return err(400, exc)

    @app.exception_handler(goal_edit.GoalError)
    async def _goal(_: Request, exc: goal_edit.GoalError):
        return err(422, exc)

    from starlette.exceptions import HTTPException as StarletteHTTPException
    from starlette.routing import Match

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        headers = dict(exc.headers or {})
        if exc.status_code == 405:  # Allow: every method of every route on this path (Starlette names only the first)
            methods = set()
            for r in app.router.routes:
                if getattr(r, "methods", None) and r.matches(request.scope)[0] != Match.NONE:
                    methods |= set(r.methods)
            if methods:
                headers["Allow"] = ", ".join(sorted(methods))
        return JSONResponse({"detail": str(exc.detail)}, status_code=exc.status_code, headers=headers or None)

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
    def health(request: Request):
        """Status, counts and limits; with an access token set, a request without it gets only ``{"status": "ok"}``."""
        if guard and guard.token and not guard.token_ok(request.headers, request.url.query)[0]:
            return {"status": "ok"}
        return service.health()

    @app.get("/api/tasks")
    def tasks():
        return service.tasks()

    @app.get("/api/presets")
    def list_presets(task: TaskName | None = None):
        from defwam.tasks import get_task, task_names

        ts = [task] if task else task_names()
        try:
            return {t: get_task(t).preset_names() for t in ts}
        except ValueError as exc:
            raise ServiceError(str(exc)) from None

    @app.get("/api/presets/{task}/{name}")
    def get_preset(task: TaskName, name: str = Path(..., max_length=64),
                   session_id: str | None = Query(None, max_length=64, json_schema_extra=_ID_DOC)):
        from defwam.tasks import get_task

        names = get_task(task).preset_names()
        if name not in names:
            raise NotFound(f"no preset {name!r} for task {task!r}; choose one of {names}")
        obst = service.get_session(session_id).get("obstacles") if session_id else None
        pts = service.preset(task, name, obstacles=obst)
        return {"task": task, "name": name, "points": pts.tolist()}

    @app.get("/api/checkpoints")
    def checkpoints(task: TaskName | None = None):
        return service.checkpoints(task)

    @app.get("/api/sessions")
    def list_sessions():
        """All sessions; a damaged one is listed as ``{"id", "broken": true, "error"}``."""
        return JSONResponse(service.list_sessions())  # plain JSON data: skip FastAPI's slow generic encoder

    @app.post("/api/sessions", status_code=201, openapi_extra=_body_doc(SessionCreate))
    def create_session(body: SessionCreate = json_body(SessionCreate)):
        meta = service.create_session(
            body.task, seed=body.seed, scene_config=body.scene_config, goal=body.goal, goal_preset=body.goal_preset,
            name=body.name, notes=body.notes, camera=_cam(body.camera))
        return meta

    @app.get("/api/sessions/{sid}")
    def get_session(sid: str = SID, arrays: bool = False):
        meta = service.get_session(sid)
        if arrays:
            meta = dict(meta, arrays={k: v.tolist() for k, v in service.session_arrays(sid).items()})
        return meta

    @app.patch("/api/sessions/{sid}", openapi_extra=_body_doc(SessionPatch))
    def patch_session(sid: str = SID, body: SessionPatch = json_body(SessionPatch)):
        return service.update_session(sid, name=body.name, notes=body.notes, camera=_cam(body.camera))

    @app.post("/api/sessions/{sid}/fork", status_code=201, openapi_extra=_body_doc(SessionFork, quota=True))
    def fork_session(sid: str = SID, body: SessionFork = json_body(SessionFork)):
        """A working copy of a session, body ``{}`` or ``{"name": ...}`` (demos are read-only: fork one to edit
        it or launch rollouts)."""
        return service.fork_session(sid, name=body.name)

    @app.delete("/api/sessions/{sid}", status_code=204)
    def delete_session(sid: str = SID):
        service.delete_session(sid)
        return Response(status_code=204)

    @app.get("/api/sessions/{sid}/goal", responses={200: {"content": {
        "application/json": {}, "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
        "text/plain": {"schema": {"type": "string"}}},
        "description": "the goal cloud: JSON points, an .npy file (format=npy) or an ASCII PLY (format=ply)"}})
    def get_goal(sid: str = SID, format: Literal["json", "npy", "ply"] = "json"):
        pts = service.session_arrays(sid)["goal"]
        if format == "npy":
            return Response(goal_edit.to_npy(pts), media_type="application/octet-stream",
                            headers={"Content-Disposition": f'attachment; filename="{sid}-goal.npy"'})
        if format == "ply":
            return Response(goal_edit.to_ply(pts), media_type="text/plain",
                            headers={"Content-Disposition": f'attachment; filename="{sid}-goal.ply"'})
        return {"points": pts.tolist()}

    @app.put("/api/sessions/{sid}/goal", openapi_extra=_body_doc(GoalPut))
    def put_goal(sid: str = SID, body: GoalPut = json_body(GoalPut)):
        return service.set_goal(sid, body.points, goal_name=body.name)

    @app.post("/api/sessions/{sid}/goal/sketch", openapi_extra=_body_doc(SketchGoal))
    def sketch_goal(sid: str = SID, body: SketchGoal = json_body(SketchGoal)):
        """A goal from a sketch on the table (rope: a stroke; sand: a footprint filled to ``height``); with
        ``save`` it becomes the session's goal. Returns the goal points (the task's particle count)."""
        pts = service.goal_from_sketch(sid, body.points, height=body.height, seed=body.seed)
        if body.save:
            service.set_goal(sid, pts, goal_name="sketch")
        return {"points": pts.tolist(), "num_points": len(pts), "saved": body.save}

    @app.post("/api/sessions/{sid}/goal/text", openapi_extra=_body_doc(TextGoalRequest))
    def text_goal(sid: str = SID, body: TextGoalRequest = json_body(TextGoalRequest)):
        """A goal from typed text: a preset name, or a word (A-Z, 0-9, spaces) the rope writes with its whole
        length at its rest spacing (too long a word for the rope: 422 saying how many characters fit) or sand
        raises as ridges; with ``save`` it becomes the session's goal (a demo session: 409, fork it first).
        Returns the goal points (the task's particle count), its name, kind (``preset`` / ``text``) and what was
        measured (``info``: letter height, bead spacing / ridge width, ...)."""
        res = service.goal_from_text(sid, body.text, center=body.center, yaw_deg=body.yaw_deg, scale=body.scale,
                                     seed=body.seed)
        pts = res["points"]
        if body.save:
            service.set_goal(sid, pts, goal_name=res["name"])
        return {"points": pts.tolist(), "num_points": len(pts), "saved": body.save, "name": res["name"],
                "kind": res["kind"], "text": res["text"], "info": res["info"]}

    @app.post("/api/sessions/{sid}/goal/upload", responses={503: {"model": ERROR_RESPONSES[404]["model"],
              "description": "Parsing the file missed its deadline, or every parser process stayed busy"}})
    async def upload_goal(sid: str = SID, file: UploadFile = File(...)):
        """A goal from an ``.npy`` ((N, 3) numbers; checked on its header first) or a PLY file (ASCII or binary;
        vertex count and line lengths checked before any vertex is read); large files are parsed in a parser
        process with a deadline (503 after it)."""
        await run_in_threadpool(service.get_session, sid)  # 404 / 409 before parsing
        filename = (file.filename or "upload")[:200]
        data = await file.read(max_upload_bytes + 1)
        if len(data) > max_upload_bytes:
            raise ServiceError(f"file too large (> {max_upload_bytes} bytes)")
        try:
            pts = await parser.upload(filename, data)
        except goal_edit.GoalError as exc:
            raise ServiceError(str(exc)) from None
        return await run_in_threadpool(service.set_goal, sid, pts, f"upload:{filename[:40]}")

    @app.get("/api/sessions/{sid}/trials", response_model=TrialsOut)
    def get_trials(sid: str = SID,
                   batch: str | None = Query(None, max_length=64, pattern=ID_PATTERN,
                                             description="a batch id (``batch_id`` of POST /api/rollouts)"),
                   checkpoint: str | None = Query(None, min_length=1, max_length=128,
                                                  pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}(/[A-Za-z0-9][A-Za-z0-9._-]{0,127})?$",
                                                  description="a checkpoint name as GET /api/checkpoints lists it")):
        """The trial summary of one batch (``batch``) or of the session's rollouts of one checkpoint
        (``checkpoint``): exactly one of the two (422 otherwise). Per trial: seed, checkpoint, final / initial goal
        distance, final per-particle L2 (cm), grasped, success, steps; aggregates: N, success rate, median / mean /
        quartiles of final over initial and its histogram on fixed bins over [0, 1.5] (``above``: beyond 1.5).
        Jobs still queued or running are counted in ``jobs``, not yet rows. 404: unknown session, batch or
        checkpoint."""
        return service.trials(sid, batch=batch, checkpoint=checkpoint)

    @app.get("/api/sessions/{sid}/rollouts/{rid}")
    def get_rollout(sid: str = SID, rid: str = RID, arrays: bool = False):
        summary, rec = service.rollout(sid, rid)
        out = dict(summary, summary=rec.summary, config=rec.config,
                   arrays_shapes={k: list(v.shape) for k, v in rec.arrays.items()},
                   download={"npz": f"/api/sessions/{sid}/rollouts/{rid}/record.npz",
                             "json": f"/api/sessions/{sid}/rollouts/{rid}/record.json"})
        if arrays:
            out["arrays"] = {k: rec.arrays[k].tolist() for k in ("scene_points", "goal_distance", "steer_chosen")
                             if k in rec.arrays}
        return out

    @app.get("/api/sessions/{sid}/rollouts/{rid}/recording.{fmt}", responses={
        200: {"content": {recording.MEDIA_TYPE: {"schema": {"type": "string", "format": "binary"}}},
              "description": "the rollout with its imagined futures as a recording file: `.viser` (viser's own player: "
                             "the client's `?playbackPath=` page) or `.rrd` (the Rerun viewer)"},
        501: {"model": ERROR_RESPONSES[404]["model"], "description": "`.rrd` without rerun-sdk on this server"}})
    def get_rollout_recording(fmt: Literal["viser", "rrd"], sid: str = SID, rid: str = RID,
                              frame: int | None = Query(None, ge=0, le=4096, description=(
                                  "imagination frame of the futures drawn at every step (default: the last)")),
                              futures: bool = Query(True, description="draw the imagined futures")):
        """A rollout as a recording to share: one frame per executed step (rope / sand, robot, goal, obstacles) with
        the imagined futures of the plan behind it (chosen green, others lilac, colliding points red); the `.rrd`
        also holds the signals (distance, gripper width, grasp command, joints, collision counts per sample)."""
        data, name = service.rollout_recording(sid, rid, fmt, frame=frame, futures=futures)
        return Response(data, media_type=recording.MEDIA_TYPE,
                        headers={"Content-Disposition": f'attachment; filename="{name}"'})

    @app.get("/api/sessions/{sid}/rollouts/{rid}/{fname}", responses={200: {"content": {
        "application/octet-stream": {"schema": {"type": "string", "format": "binary"}}, "application/json": {}},
        "description": "the rollout record: record.npz (arrays) or record.json (summary and config)"}})
    def get_rollout_file(fname: Literal["record.npz", "record.json"], sid: str = SID, rid: str = RID):
        data = service.rollout_file(sid, rid, fname)
        return Response(data, media_type="application/octet-stream" if fname.endswith("npz") else "application/json",
                        headers={"Content-Disposition": f'attachment; filename="{sid}-{rid}-{fname}"'})

    @app.get("/api/sessions/{sid}/screenshots/{name}")
    def get_screenshot(sid: str = SID, name: str = SHOT):
        return Response(service.screenshot_png(sid, name), media_type="image/png")

    @app.post("/api/rollouts", status_code=202, openapi_extra=_body_doc(RolloutRequest, quota=True))
    def post_rollouts(body: RolloutRequest = json_body(RolloutRequest)):
        jobs = service.submit_rollouts(
            body.session_id,
            goals=[g.model_dump(exclude_none=True) for g in body.goals] if body.goals is not None else None,
            seeds=body.seeds, max_steps=body.max_steps, steering=body.steering,
            checkpoint=body.checkpoint, label=body.label)
        return {"job_ids": [j.id for j in jobs], "jobs": [f"/api/jobs/{j.id}" for j in jobs],
                "batch_id": jobs[0].spec.batch, "trials": f"/api/sessions/{body.session_id}/trials?batch={jobs[0].spec.batch}"}

    @app.get("/api/jobs")
    def list_jobs(status: Literal["queued", "running", "done", "failed", "cancelled"] | None = None,
                  session_id: str | None = Query(None, max_length=64, json_schema_extra=_ID_DOC),
                  limit: int = Query(100, ge=1, le=1000, description="newest first")):
        """Jobs, newest first (at most ``limit``; the server keeps a bounded history of finished jobs)."""
        return service.list_jobs(status, session_id, limit)

    @app.get("/api/jobs/{job_id}")
    def get_job(job_id: str = JID):
        out = service.job(job_id)
        if out["rollout_id"]:
            out["rollout"] = f"/api/sessions/{out['session_id']}/rollouts/{out['rollout_id']}"
        return out

    @app.post("/api/jobs/{job_id}/cancel")
    def cancel_job(job_id: str = JID):
        return service.cancel_job(job_id)

    @app.post("/api/screenshots", responses={200: {"content": {"image/png": {}}}, 503: {"model": ERROR_RESPONSES[404]["model"],
              "description": "No screenshot renderer"}}, openapi_extra=_body_doc(ScreenshotRequest, quota=True, also_503="No screenshot renderer. "))
    def post_screenshot(body: ScreenshotRequest = json_body(ScreenshotRequest)):
        png, info = service.screenshot(
            body.session_id, rollout_id=body.rollout_id, step=body.step, depth=body.depth, camera=_cam(body.camera),
            width=body.width, height=body.height, save=body.save)
        headers = {"X-Render-Seconds": str(info["render_s"])}
        if info.get("name"):
            headers["X-Screenshot"] = f"/api/sessions/{body.session_id}/screenshots/{info['name']}"
        return Response(png, media_type="image/png", headers=headers)

    def openapi():
        if app.openapi_schema:
            return app.openapi_schema
        schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        _, defs = models_json_schema([(m, "validation") for m in BODY_MODELS], ref_template="#/components/schemas/{model}")
        comps = schema.setdefault("components", {}).setdefault("schemas", {})
        for name, sch in defs.get("$defs", {}).items():
            comps.setdefault(name, sch)
        if guard and guard.token:
            schema["components"]["securitySchemes"] = {"token": {"type": "http", "scheme": "bearer"}}
            schema["security"] = [{"token": []}]
        app.openapi_schema = schema
        return schema

    app.openapi = openapi
    return app
