"""Shared request / response schemas of the service (pydantic) and the input checks the REST API and the UI share.

- Request bodies (:class:`SessionCreate`, :class:`GoalPut`, :class:`RolloutRequest`, ...): strict (unknown
  fields refused), point clouds checked for shape, NaN/inf, emptiness and size.
- Error bodies (:class:`ErrorOut`, :class:`ValidationErrorOut`): every 4xx answer is ``{"detail": str}``;
  422 answers add ``errors`` (one entry per field) when the problem is in the request's shape.
- ``SessionCreate.scene_config``: its JSON schema is the tasks' own (``Task.scene_schema()``, generated from
  ``defwam.sim.scene_spec``); the service checks it with ``Task.validate_scene_config``.
- :func:`check_ply_header`: the header of an uploaded ``.ply`` checked line by line with clear messages
  (before :func:`app.goal_edit.load_points_file` reads the vertices).

Pure Python + numpy + pydantic; of ``defwam`` only the task registry (names, presets, scene schemas: cheap).
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

import numpy as np
from pydantic import AliasChoices, BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic import Strict as StrictMode

from app import goal_edit
from defwam.tasks import get_task, task_names

Num = Annotated[float, StrictMode()]
"""A JSON number (int or float; booleans and numeric strings are refused, as the schema says)."""
Vec3 = tuple[Num, Num, Num]


def _no_bool(v):
    if isinstance(v, bool):
        raise ValueError("must be an integer, not a boolean")
    return v


Int = Annotated[int, BeforeValidator(_no_bool)]
"""A JSON integer (``true`` / ``false`` are refused; ``3.0`` is accepted as 3, as JSON Schema allows)."""
Seed = Annotated[int, Field(ge=0, lt=2**31), BeforeValidator(_no_bool)]  # Field first: OpenAPI gets minimum / exclusiveMaximum
Bool = Annotated[bool, StrictMode()]
"""A JSON boolean (no 0 / 1 / "yes")."""
TaskName = Literal[tuple(task_names())]  # type: ignore[valid-type]
"""A registered task name (``defwam.tasks``): validated (422 otherwise) and listed as an enum in OpenAPI."""
ID_PATTERN = r"^[a-z0-9][a-z0-9_-]{0,63}$"
"""Session / rollout / job / screenshot ids (as :data:`app.store.ID_RE`)."""
_ID_DOC = {"pattern": ID_PATTERN}  # documented; checked by the store (400 "invalid ... id" with the rule in words)
SessionId = Annotated[str, Field(max_length=64, description="a session id", json_schema_extra=_ID_DOC)]


# ---------------------------------------------------------------------------------------------- errors
class ErrorOut(BaseModel):
    """Any refused request (400 bad id, 401 no token, 403 origin/host, 404 unknown, 408 stalled body, 409
    conflict / damaged data / quota, 413 body too large, 415 body not sent as application/json, 429 queue full,
    503 renderer missing)."""

    detail: str = Field(..., description="What is wrong, in words")


class FieldError(BaseModel):
    loc: list[str] = Field(..., description="Where: 'body' then the field path")
    msg: str = Field(..., description="What is wrong with that field")


class ValidationErrorOut(BaseModel):
    """422: the request is well-formed HTTP but its content is invalid."""

    detail: str = Field(..., description="All problems joined with '; '")
    errors: list[FieldError] = Field(default_factory=list, description="Per-field problems (request shape errors)")


ERROR_RESPONSES = {
    400: {"model": ErrorOut, "description": "Invalid id"},
    401: {"model": ErrorOut, "description": "Missing or wrong token (non-loopback binds)"},
    403: {"model": ErrorOut, "description": "Foreign Origin or Host header"},
    404: {"model": ErrorOut, "description": "Unknown session / rollout / job / screenshot"},
    408: {"model": ErrorOut, "description": "Request body stalled longer than the read timeout"},
    409: {"model": ErrorOut, "description": "Damaged session data, an existing id, or a quota reached"},
    413: {"model": ErrorOut, "description": "Request body larger than the server's cap"},
    422: {"model": ValidationErrorOut, "description": "Invalid input (the message says which field and why)"},
    429: {"model": ErrorOut, "description": "Job queue full (see the Retry-After header, seconds)"},
}


# ---------------------------------------------------------------------------------------------- requests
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


_CLOUD = {"minItems": 1, "maxItems": goal_edit.MAX_POINTS}  # in the schema; checked (with clearer words) by _finite_cloud
_LIST = {"fail_fast": True}
"""Every list of a body model stops at its first bad item: a body of 500,000 bad items costs one error, not
500,000 (pydantic collects them all otherwise: seconds of CPU)."""


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class CameraIn(Strict):
    """Camera: position and look-at point in metres (world frame, z up), vertical field of view in degrees."""

    position: Vec3 | None = None
    look_at: Vec3 | None = None
    fov: Num | None = Field(None, gt=5, lt=120)

    @field_validator("position", "look_at")
    @classmethod
    def _fin(cls, v):
        if v is not None and not all(math.isfinite(c) for c in v):
            raise ValueError("must be finite")
        return v


class GoalIn(Strict):
    """One goal: exactly one of the session's goal (``session: true``), a preset name, or points (N_s, 3)."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"oneOf": [
        {"required": ["session"], "properties": {"session": {"const": True}}},
        {"required": ["preset"], "properties": {"preset": {"type": "string"}}},
        {"required": ["points"], "properties": {"points": {"type": "array"}}}]})

    session: Bool | None = None
    preset: str | None = Field(None, min_length=1, max_length=64)
    points: list[Vec3] | None = Field(None, max_length=goal_edit.MAX_POINTS, json_schema_extra=_CLOUD, **_LIST)
    name: str | None = Field(None, max_length=64)

    _check_points = field_validator("points")(classmethod(lambda cls, v: _finite_cloud(v)))

    @model_validator(mode="after")
    def _one(self):
        n = sum(x is not None and x is not False for x in (self.session, self.preset, self.points))
        if n != 1:
            raise ValueError("a goal needs exactly one of 'session', 'preset' or 'points'")
        return self


_SCENE_SCHEMAS = {t: get_task(t).scene_schema() for t in task_names()}
"""Each task's ``scene_config`` schema (``Task.scene_schema()``): the one source of its keys, enums and ranges."""


def _scene_props() -> dict:
    """Every task's ``scene_config`` keys in one object schema, each described with the tasks that take it (the
    per-task key sets are :class:`SessionCreate`'s ``allOf``)."""
    props: dict = {}
    for t, sch in _SCENE_SCHEMAS.items():
        for k, v in sch["properties"].items():
            props.setdefault(k, (v, []))[1].append(t)
    return {k: {**v, "description": f"{' / '.join(ts)}: {v['description']}"} for k, (v, ts) in props.items()}


class SessionCreate(Strict):
    """A new session: the task, the reset seed (initial state), optional scene settings and goal."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"allOf": [
        {"if": {"properties": {"task": {"const": t}}, "required": ["task"]},
         "then": {"properties": {"scene_config": {"anyOf": [{"type": "object", "propertyNames": {"enum": list(sch["properties"])}},
                                                             {"type": "null"}]},
                                 "goal_preset": {"anyOf": [{"enum": get_task(t).preset_names()}, {"type": "null"}]}}}}
        for t, sch in _SCENE_SCHEMAS.items()]})

    task: TaskName
    seed: Int = Field(0, ge=0, lt=2**31)
    name: str = Field("", max_length=200)
    notes: str = Field("", max_length=10000)
    goal_preset: str | None = Field(None, min_length=1, max_length=64)
    goal: list[Vec3] | None = Field(None, max_length=goal_edit.MAX_POINTS, json_schema_extra=_CLOUD, **_LIST)
    scene_config: dict | None = Field(
        None, json_schema_extra={"additionalProperties": False, "properties": _scene_props()},
        description="Scene settings, keys by task (" + "; ".join(f"{t}: {', '.join(sch['properties'])}" for t, sch in _SCENE_SCHEMAS.items())
        + "). Checked by the task: known keys, types, finite numbers, inside the workspace / sand tray, joints inside their limits.")
    camera: CameraIn | None = None

    _check_goal = field_validator("goal")(classmethod(lambda cls, v: _finite_cloud(v)))


class SessionPatch(Strict):
    name: str | None = Field(None, max_length=200)
    notes: str | None = Field(None, max_length=10000)
    camera: CameraIn | None = None


class SessionFork(Strict):
    name: str | None = Field(None, max_length=200)


class GoalPut(Strict):
    points: list[Vec3] = Field(..., max_length=goal_edit.MAX_POINTS, json_schema_extra=_CLOUD, **_LIST)
    name: str = Field("custom", max_length=64)

    _check_points = field_validator("points")(classmethod(lambda cls, v: _finite_cloud(v)))


class Steering(Strict):
    """Inference-time steering of a rollout or a preview (paper Sec. III-B), shared by REST, UI and service.

    Maps 1:1 onto ``defwam.policy.SteeringConfig``: every field but ``enabled`` has the config field's name and
    default (``enabled`` is ``PolicyConfig.steer``; the config's ``seed`` is the rollout's seed), so
    ``SteeringConfig(**steering.config_kwargs(), seed=seed)`` is the whole mapping. The app's bounds are
    tighter than the config's (K <= 64, D <= 16: bounded work per request). ``num_samples`` is accepted for
    ``samples`` (the name REST clients and stored records used before); records are written with ``samples``.
    """

    enabled: Bool = False
    """Steer: sample K perturbed histories, imagine D steps ahead, keep the first collision-free one."""
    samples: Int = Field(8, ge=1, le=64, validation_alias=AliasChoices("samples", "num_samples"),
                         description="K, perturbed histories (sample 0 unperturbed); `num_samples` is accepted too")
    sigma: Num = Field(0.01, ge=0.0, le=0.2, description="std of the global offset of the previous robot frame, m")
    depth: Int = Field(2, ge=1, le=16, description="D, autoregressive imagination steps")
    advance: Annotated[int, Field(ge=1, le=64), BeforeValidator(_no_bool)] | None = Field(
        None, description="predicted step that becomes the next frame (None: H)")
    robot_margin: Num = Field(0.01, ge=0.0, le=0.1, description="imagined robot points closer than this collide, m")
    scene_margin: Num = Field(0.006, ge=0.0, le=0.1, description="imagined scene points closer than this collide, m")
    check_robot: Bool = True
    check_scene: Bool = True
    ignore_current_contacts: Bool = False

    @model_validator(mode="after")
    def _one_check(self):
        if not (self.check_robot or self.check_scene):
            raise ValueError("at least one of check_robot / check_scene must be true")
        return self

    def config_kwargs(self) -> dict:
        """The ``SteeringConfig`` keyword arguments (all but ``seed``)."""
        return self.model_dump(exclude={"enabled"})

    @classmethod
    def parse(cls, value, **defaults) -> "Steering":
        """``value`` (a :class:`Steering`, a dict or None) as a :class:`Steering` over ``defaults``; a ValueError
        naming the field when it is invalid (the service turns it into a 422)."""
        if isinstance(value, cls):
            return value.model_copy(update=defaults) if defaults else value
        if value is not None and not isinstance(value, dict):
            raise ValueError(f"steering must be an object, got {type(value).__name__}")
        try:
            return cls.model_validate({**defaults, **(value or {})})
        except ValidationError as exc:
            e = exc.errors(include_url=False)[0]
            loc = ".".join(str(x) for x in e.get("loc", ()))
            raise ValueError(f"steering{'.' + loc if loc else ''}: {e['msg']}") from None


class RolloutRequest(Strict):
    """A batch of rollouts: every goal x every seed becomes one job. Omit ``goals`` for the session's goal and
    ``seeds`` for the session's seed; an empty list is refused for both."""

    session_id: SessionId
    goals: list[GoalIn] | None = Field(None, max_length=64, json_schema_extra={"minItems": 1}, **_LIST)
    seeds: list[Seed] | None = Field(None, max_length=64, json_schema_extra={"minItems": 1}, **_LIST)
    max_steps: Int = Field(40, ge=1, le=2000)
    steering: Steering = Field(default_factory=Steering)
    checkpoint: str | None = Field(None, max_length=128)
    label: str = Field("", max_length=200)

    @field_validator("seeds")
    @classmethod
    def _seeds(cls, v):
        if v is not None:
            if len(v) == 0:
                raise ValueError("seeds must not be empty (omit it for the session's seed)")
            if any(s < 0 or s >= 2**31 for s in v):
                raise ValueError("seeds must be in [0, 2^31)")
        return v

    @field_validator("goals")
    @classmethod
    def _goals(cls, v):
        if v is not None and len(v) == 0:
            raise ValueError("goals must not be empty (omit it for the session's goal)")
        return v


class SketchGoal(Strict):
    """A goal drawn on the table (the UI's Sketch mode, :meth:`app.service.Service.goal_from_sketch`): rope tasks
    take ``points`` as a stroke (M >= 2) along which the rope is laid at its own spacing; granular takes them as
    a footprint polygon (M >= 3) filled with sand up to ``height``. Points are [x, y] or [x, y, z] (z ignored),
    metres, inside the workspace in x / y."""

    points: list[Annotated[list[Num], Field(min_length=2, max_length=3, **_LIST)]] = Field(
        ..., min_length=2, max_length=4096, **_LIST)
    height: Num = Field(0.02, gt=0.0, le=0.2, description="granular: sand height over the footprint, m")
    seed: Seed = 0
    save: Bool = Field(False, description="also make it the session's goal (goal name `sketch`)")

    @field_validator("points")
    @classmethod
    def _same_width(cls, v):
        if len({len(p) for p in v}) > 1:
            raise ValueError("points must all be [x, y] or all be [x, y, z]")
        if not all(math.isfinite(x) for p in v for x in p):
            raise ValueError("points contain NaN/inf")
        return v


class TextGoalRequest(Strict):
    """A goal from typed text (the UI's "Goal from text", :meth:`app.service.Service.goal_from_text`): a preset
    name (``circle``, ``U``, ``letter-W``; a known preset name wins) or a word of letters A-Z, digits 0-9 and
    spaces (case-insensitive, at most 12 characters) that the rope writes with its whole length (one continuous
    stroke at its rest spacing; refused when the letters would be too low, saying how many characters fit) or
    that sand raises as ridges along the strokes."""

    text: str = Field(..., min_length=1, max_length=64, description="a word (A-Z, 0-9, spaces) or a preset name")
    center: list[Num] | None = Field(None, min_length=2, max_length=2, description="where the goal's centroid goes, "
                                     "[x, y] m inside the workspace (default: the preset's / word's own place)")
    yaw_deg: Num = Field(0.0, ge=-360.0, le=360.0, description="rotation about z, degrees")
    scale: Num = Field(1.0, ge=0.1, le=3.0, description="size factor (presets, sand text; a rope word must keep 1: "
                                                        "the rope's length fixes its letters)")
    seed: Seed = 0
    save: Bool = Field(False, description="also make it the session's goal (goal name `text <word>`)")

    @field_validator("center")
    @classmethod
    def _finite_center(cls, v):
        if v is not None and not all(math.isfinite(x) for x in v):
            raise ValueError("center contains NaN/inf")
        return v


class ScreenshotRequest(Strict):
    session_id: SessionId
    rollout_id: str | None = Field(None, max_length=64, json_schema_extra=_ID_DOC)
    step: Int = Field(0, ge=0)
    depth: Int = Field(0, ge=0, le=64)
    camera: CameraIn | None = None
    width: Int = Field(1280, ge=64, le=1920)
    height: Int = Field(720, ge=64, le=1080)
    save: Bool = True


# ---------------------------------------------------------------------------------------------- responses
class TrialRow(BaseModel):
    """One trial (a stored rollout) of a trial summary; distances in metres (the task's goal distance: per-particle
    L2 for rope tasks, Chamfer for granular), ``final_l2_cm`` the final per-particle L2 (rope tasks only)."""

    rollout_id: str
    seed: int | None
    checkpoint: str | None
    goal_name: str | None
    batch: str | None
    job_id: str | None
    initial_distance: float | None
    final_distance: float | None
    final_over_initial: float | None = Field(..., description="final / initial goal distance (None when initial is 0)")
    final_l2_cm: float | None
    grasped: bool | None = Field(..., description="the gripper held a particle at some step (None: no gripper)")
    success: bool | None = Field(..., description="the task's success check (None where the task defines none)")
    steps: int | None


class TrialStats(BaseModel):
    n: int
    mean: float
    median: float
    q1: float
    q3: float
    min: float
    max: float


class TrialHistogram(BaseModel):
    edges: list[float] = Field(..., description="bin edges over [0, 1.5] (the last bin closed)")
    counts: list[int]
    above: int = Field(..., description="trials whose final / initial is above the last edge")


class TrialAggregate(BaseModel):
    n: int
    successes: int | None
    success_rate: float | None = Field(..., description="over the trials whose task defines success; None if none")
    success_n: int
    grasp_rate: float | None
    final_over_initial: TrialStats | None
    final_l2_cm: TrialStats | None
    histogram: TrialHistogram


class TrialJobError(BaseModel):
    job_id: str
    seed: int
    error: str


class TrialJobs(BaseModel):
    queued: int
    running: int
    done: int
    failed: int
    cancelled: int
    total: int
    errors: list[TrialJobError]


class TrialsOut(BaseModel):
    """``GET /api/sessions/{sid}/trials``: the trials of one batch or one checkpoint, as a ``defwam eval`` run."""

    session_id: str
    task: str
    batch: str | None
    checkpoint: str | None
    rows: list[TrialRow]
    summary: TrialAggregate
    jobs: TrialJobs = Field(..., description="the jobs still known to the server, by status (queued / running ones "
                                             "are not rows yet)")
    complete: bool = Field(..., description="no job of the query is queued or running")


BODY_MODELS = (SessionCreate, SessionPatch, SessionFork, GoalPut, SketchGoal, TextGoalRequest, RolloutRequest,
               ScreenshotRequest)


MAX_JSON_ITEMS = 1_000_000
"""Most JSON values (counted as commas + 1) a request body may hold; a 200,000-point goal holds 600,000. The API
counts them while the body arrives and refuses more (413) before anything is parsed."""


def json_items(raw: bytes) -> int:
    """An upper bound on the number of values in the arrays and objects of a JSON text: its commas + 1 (a C
    scan, ~1 ms per MiB; commas inside strings are counted too, which only makes it larger)."""
    return raw.count(b",") + 1


def parse_json_body(model_name: str, raw: bytes, max_items: int = MAX_JSON_ITEMS):
    """JSON bytes -> ``("ok", model instance)`` or ``("err", [{"type", "loc", "msg"}])`` for the body model named
    ``model_name`` (one of :data:`BODY_MODELS`). Pure and picklable both ways, so the API can run it in a
    parser process (big bodies) or a worker thread; error entries carry no input (a refused 16 MB body is not
    sent back). Bounded work: more than ``max_items`` values (:func:`json_items`) are refused before
    ``json.loads``, and every list stops validating at its first bad item (:data:`_LIST`)."""
    import json

    model = {m.__name__: m for m in BODY_MODELS}[model_name]
    if json_items(raw) > max_items:
        return "err", [{"type": "too_long", "loc": ("body",),
                        "msg": f"the body holds more than {max_items} JSON values (the limit per request)"}]
    try:
        obj = json.loads(raw) if raw else None
    except (ValueError, RecursionError) as exc:
        return "err", [{"type": "json_invalid", "loc": ("body",), "msg": f"invalid JSON: {exc}"[:300]}]
    if obj is None:
        return "err", [{"type": "missing", "loc": ("body",), "msg": "a JSON object body is required"}]
    try:
        return "ok", model.model_validate(obj)
    except ValidationError as exc:
        return "err", [_clearer(e) for e in exc.errors(include_url=False, include_input=False, include_context=True)[:50]]


def _clearer(e: dict) -> dict:
    """A pydantic error as the API reports it; a short point (``[x, y]`` for a ``Vec3``: pydantic says "Field
    required" at its index 2) is reported on the point with the count it needs."""
    loc = ("body", *e.get("loc", ()))
    if e["type"] == "missing" and len(loc) > 2 and isinstance(loc[-1], int):  # only Vec3 tuples have int positions
        return {"type": "too_short", "loc": loc[:-1], "msg": f"must have 3 numbers [x, y, z], got {loc[-1]}"}
    ctx = e.get("ctx") or {}
    if e["type"] == "too_long" and ctx.get("field_type") == "List" and loc[-1] in ("points", "goal"):
        return {"type": "too_long", "loc": loc, "msg": f"too many points ({ctx.get('actual_length')} > {ctx.get('max_length')})"}
    return {"type": e["type"], "loc": loc, "msg": e["msg"]}


# ---------------------------------------------------------------------------------------------- PLY header
PLY_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")


def parse_upload(filename: str, data: bytes, max_points: int = goal_edit.MAX_POINTS):
    """An uploaded goal file -> ``("ok", points (N, 3) float64)`` or ``("err", message)``: the PLY header checked
    (:func:`check_ply_header`), then :func:`app.goal_edit.load_points_file` (``.npy`` checked on its header,
    PLY counts and line lengths checked before any vertex is parsed). Pure and picklable, for a parser process."""
    try:
        if filename.lower().endswith(".ply"):
            check_ply_header(filename, data, max_points)
        pts = goal_edit.load_points_file(filename, data, max_points)
        return "ok", np.array(pts, dtype=np.float64)
    except goal_edit.GoalError as exc:
        return "err", str(exc)[:500]
    except Exception as exc:  # any other reader failure is still the file's fault
        return "err", f"{filename}: could not read the file ({type(exc).__name__}: {exc})"[:500]


def check_ply_header(name: str, data: bytes, max_points: int = goal_edit.MAX_POINTS) -> None:
    """Refuse a malformed PLY header with a message saying which line is wrong (:class:`goal_edit.GoalError`).

    Checks: ``ply`` magic, an ``end_header`` line followed by a newline, a ``format`` line with a known format
    and a version, ``element <name> <count>`` with a whole non-negative count (<= ``max_points`` for the
    vertices), ``property <type> <name>`` / ``property list <type> <type> <name>`` with a name, and no unknown
    keywords. Files that do not start with ``ply`` are left to the reader (which reports them).
    """
    if not data.startswith(b"ply"):
        return
    end = data.find(b"end_header")
    if end < 0:
        raise goal_edit.GoalError(f"{name}: PLY header has no 'end_header' line")
    nl = data.find(b"\n", end)
    if nl < 0:
        raise goal_edit.GoalError(f"{name}: PLY header: no newline after 'end_header'")
    if data[end:nl].strip() != b"end_header":
        raise goal_edit.GoalError(f"{name}: PLY header: unexpected text after 'end_header'")
    try:
        lines = data[:end].decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise goal_edit.GoalError(f"{name}: PLY header is not ASCII text") from None
    if not lines or lines[0].strip() != "ply":
        raise goal_edit.GoalError(f"{name}: PLY header must start with a line 'ply'")
    fmt, element = None, None
    for no, line in enumerate(lines[1:], start=2):
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        where = f"{name}: PLY header line {no} ({line.strip()[:60]!r})"
        if tok[0] == "format":
            if len(tok) != 3:
                raise goal_edit.GoalError(f"{where}: expected 'format <{'|'.join(PLY_FORMATS)}> 1.0'")
            if tok[1] not in PLY_FORMATS:
                raise goal_edit.GoalError(f"{where}: unknown format {tok[1]!r}; one of {list(PLY_FORMATS)}")
            fmt = tok[1]
        elif tok[0] == "element":
            if len(tok) != 3:
                raise goal_edit.GoalError(f"{where}: expected 'element <name> <count>'")
            if not tok[2].isdigit():
                raise goal_edit.GoalError(f"{where}: element count must be a whole number >= 0, got {tok[2]!r}")
            count = int(tok[2])
            element = tok[1]
            if element == "vertex" and count > max_points:
                raise goal_edit.GoalError(f"{where}: too many vertices ({count} > {max_points})")
        elif tok[0] == "property":
            if element is None:
                raise goal_edit.GoalError(f"{where}: property before any element")
            want = 5 if len(tok) > 1 and tok[1] == "list" else 3
            if len(tok) != want:
                raise goal_edit.GoalError(f"{where}: expected 'property <type> <name>'" if want == 3 else
                                          f"{where}: expected 'property list <count type> <item type> <name>'")
        else:
            raise goal_edit.GoalError(f"{where}: unknown keyword {tok[0]!r}")
    if fmt is None:
        raise goal_edit.GoalError(f"{name}: PLY header has no 'format' line")


__all__ = ["ErrorOut", "ValidationErrorOut", "FieldError", "ERROR_RESPONSES", "CameraIn", "GoalIn", "SessionCreate",
           "SessionPatch", "GoalPut", "Steering", "SketchGoal", "TextGoalRequest", "RolloutRequest", "ScreenshotRequest",
           "BODY_MODELS",
           "check_ply_header", "parse_json_body", "parse_upload", "json_items",
           "MAX_JSON_ITEMS", "Vec3"]
