"""Sessions: create (simulator reset, scene and goal validated before anything is written), list, read, fork,
edit, delete; their rollout records and goals from sketches and from text. A part of
:class:`app.service.Service` (uses its ``store``, ``quota``, ``backend`` and the
:class:`~app.service.catalog.Catalog` checks)."""

from __future__ import annotations

import time

import numpy as np

from app import goal_edit
from app.service.camera import validate_camera
from app.service.catalog import _task
from app.service.errors import Conflict, ReadOnly, ServiceError
from app.store import Damaged, NotFound, StoreError, check_id
from defwam.tasks import get_task


class Sessions:
    """Session CRUD, rollout records and goals from sketches and text (mixed into :class:`app.service.Service`)."""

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

        try:
            scene_config = t.validate_scene_config(scene_config)
        except ValueError as exc:  # defwam.sim.scene_spec.SceneConfigError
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
        except SceneRejected as exc:  # refused by the simulator, or the start does not fit (Task.check_start)
            raise ServiceError(str(exc)) from None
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

    def goal_from_text(self, sid: str, text: str, *, center=None, yaw_deg: float = 0.0, scale: float = 1.0,
                       seed: int = 0) -> dict:
        """A goal for session ``sid`` from typed text (the UI's "Goal from text" and ``POST .../goal/text``).

        A preset name (``"circle"``, ``"U"``, ``"letter-W"``; :func:`app.sketch.preset_or_text`) wins: that preset
        for the session (its obstacles), scaled by ``scale`` and rotated by ``yaw_deg`` about its centroid.
        Anything else is a word written by the task (``Task.make_text_goal``, ``defwam.tasks.text_goal``): rope
        tasks lay the whole rope along one continuous stroke of the word at its rest spacing (``scale`` must be
        1: the rope's length fixes the letters), sand raises ridges along the strokes with the sand's volume,
        ``seed`` for its jitter. ``center`` (x, y), inside the workspace: where the goal's centroid goes (default:
        the preset's / the word's own placement). Nothing is stored (the caller saves it, see ``set_goal``).

        Returns ``{"points": (N, 3) float32 validated, "name": the goal's label ("text DEF", "text circle"),
        "kind": "preset" | "text", "text": the preset name or the normalised word, "info": measured facts
        (``TextGoal.info()``: letter height, bead spacing or ridge width ...; {} for a preset)}``.
        :class:`ServiceError` (422) names what is wrong: bad characters, a word too long for the rope / tray
        (with how many characters fit), one larger than the workspace, a bad center / yaw / scale."""
        from app import sketch

        meta = self.store.meta(sid)
        task = meta["task"]
        t = _task(task)
        if not isinstance(text, str):
            raise ServiceError(f"text must be a string, got {type(text).__name__}")
        try:
            yaw_deg, scale = float(yaw_deg), float(scale)
        except (TypeError, ValueError):
            raise ServiceError("yaw_deg and scale must be numbers") from None
        if not (np.isfinite(yaw_deg) and abs(yaw_deg) <= 720):
            raise ServiceError(f"yaw_deg must be a finite angle in [-720, 720] degrees, got {yaw_deg}")
        if not (np.isfinite(scale) and 0.1 <= scale <= 3):
            raise ServiceError(f"scale must be in [0.1, 3], got {scale}")
        lo, hi = np.asarray(self.workspace()[0]), np.asarray(self.workspace()[1])
        if center is not None:
            try:
                center = np.asarray(center, dtype=np.float64).reshape(2)
            except (TypeError, ValueError):
                raise ServiceError("center must be [x, y] in metres") from None
            if not np.isfinite(center).all() or (center < lo[:2] - 1e-9).any() or (center > hi[:2] + 1e-9).any():
                raise ServiceError(f"center must lie inside the workspace x/y {lo[:2].tolist()}..{hi[:2].tolist()}, "
                                   f"got {center.tolist()}")
        try:
            kind, what = sketch.preset_or_text(text, t.preset_names())
        except ValueError as exc:
            raise ServiceError(str(exc)) from None
        info = self.backend.task_info(task)
        r = float(info.get("particle_radius", 0.005))
        if kind == "preset":
            pts = self.preset(task, what, obstacles=meta.get("obstacles"))
            pts = goal_edit.transform(pts, scale=scale, yaw=np.radians(yaw_deg))
            if center is not None:
                pts = goal_edit.transform(pts, translation=np.r_[center - pts[:, :2].mean(0), 0.0])
            facts: dict = {}
        else:
            kw = dict(info.get("preset_kwargs", {}))
            own = kw.pop("center", None)  # sand: the tray centre
            try:
                tg = t.make_text_goal(what, int(info["num_particles"]),
                                      center=own if center is None else center.tolist(), yaw=np.radians(yaw_deg),
                                      scale=scale, seed=int(seed), **kw)
            except ValueError as exc:
                raise ServiceError(str(exc)) from None
            pts, what, facts = tg.points, tg.text, tg.info()
        goal = goal_edit.keep_sensible(pts, self.workspace(), z_floor=0.5 * r)
        return {"points": self.validate_goal(task, goal), "name": f"text {what}", "kind": kind, "text": what,
                "info": facts}
