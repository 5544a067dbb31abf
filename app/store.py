"""The session store: plain files under ``sessions/<id>/``, written atomically.

Layout of one session (a user can open every file with numpy / a text editor)::

    sessions/<id>/session.json           meta: task, seed, scene config, camera, notes, rollouts, screenshots
    sessions/<id>/state.npz              initial observation: scene_points (N_s,3), robot_points (N_r,3),
                                         obstacle_points (N_o,3), joints (dof,)
    sessions/<id>/goal.npz               points (N_s, 3) float32, metres
    sessions/<id>/rollouts/<rid>/        a defwam.rollout.RolloutRecord: record.npz (arrays) + record.json
    sessions/<id>/screenshots/<name>.png

Every file is written to a temporary name in the same directory, fsynced and renamed over the target, so
a reader never sees half a file; a new session is assembled in a hidden temporary directory and renamed
into place. Ids are checked against :data:`ID_RE` and resolved paths must stay inside the root, so an id
can never reach outside ``sessions/``.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import re
import shutil
import tempfile
import threading
import uuid
from pathlib import Path

import numpy as np

from defwam.io import FILE_MODE, atomic_write_bytes, atomic_write_json, fsync_dir
from defwam.tasks import task_names

#: Valid session / rollout / screenshot ids: lowercase letters, digits, ``-`` and ``_``, 1-64 chars,
#: starting with a letter or digit.
ID_RE = re.compile(r"^[a-z0-9][a-z0-9_-]{0,63}$")
META_CACHE_ENTRIES = 4096
"""Most session metas cached in memory."""
META_CACHE_BYTES = 16 << 20
"""Most bytes of session.json cached (as parsed metas, a few times that in memory): a session with 1,000 rollouts
has a session.json of ~1 MB."""
DIR_MODE = 0o755  # mkdtemp makes 0700; FILE_MODE (0644, defwam.io) for the files in it


def _open_up(d: Path) -> None:
    """Give a temp-built directory tree normal permissions."""
    os.chmod(d, DIR_MODE)
    for p in d.rglob("*"):
        os.chmod(p, DIR_MODE if p.is_dir() else FILE_MODE)


def _tree_bytes(path: str) -> int:
    total = 0
    for root, _dirs, files in os.walk(path):
        for f in files:
            try:
                total += os.lstat(os.path.join(root, f)).st_size
            except OSError:
                pass
    return total


def tree_bytes(path) -> int:
    """Bytes of the files under ``path`` (a folder) or of ``path`` (a file); :mod:`app.quota` counts with it too."""
    p = os.fspath(path)
    if os.path.isdir(p):
        return _tree_bytes(p)
    try:
        return os.lstat(p).st_size
    except OSError:
        return 0


class StoreError(ValueError):
    """Bad id or missing item; the message says which."""


class NotFound(StoreError):
    """The session / rollout / screenshot does not exist."""


class Damaged(StoreError):
    """The item exists but its files cannot be read (truncated JSON, missing arrays or rollout folder): HTTP 409."""


def check_id(value: str, what: str = "id") -> str:
    """Return ``value`` if it is a valid id (see :data:`ID_RE`), else raise :class:`StoreError`."""
    if not isinstance(value, str) or not ID_RE.fullmatch(value):
        raise StoreError(f"invalid {what} {value!r}: use 1-64 of [a-z0-9_-], starting with a letter or digit")
    return value


def new_id(prefix: str = "") -> str:
    """A fresh random id (12 hex chars, optional prefix)."""
    return f"{prefix}{uuid.uuid4().hex[:12]}"


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    return buf.getvalue()


def atomic_write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    atomic_write_bytes(path, npz_bytes(arrays))


def read_npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _no_constant(name: str):
    """json.loads hook: NaN / Infinity / -Infinity are not JSON (Python's json accepts them by default)."""
    raise ValueError(f"{name} is not a JSON number")


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _vec3(v) -> bool:
    return isinstance(v, list) and len(v) == 3 and all(_finite(x) and abs(x) <= 1e3 for x in v)


def meta_problem(meta: dict) -> str | None:
    """What is wrong with a parsed session.json whose fields the service relies on (None: nothing). A hand-edited
    file that parses but holds another type (a string seed, an unknown task, a camera that is a string, ...)
    must give the session's routes a clear 409, never a 500 deep in a handler."""
    if meta["task"] not in task_names():
        return f"names an unknown task {meta['task']!r} (known: {', '.join(task_names())})"
    if "seed" in meta and not (isinstance(meta["seed"], int) and not isinstance(meta["seed"], bool) and 0 <= meta["seed"] < 2**32):
        return f"'seed' must be an integer in [0, 2**32), got {meta['seed']!r}"[:200]
    for k in ("name", "notes", "goal_name"):
        if meta.get(k) is not None and not isinstance(meta[k], str):
            return f"'{k}' must be a string"
    for k in ("created", "updated"):
        if k in meta and not _finite(meta[k]):
            return f"'{k}' must be a finite number"
    for k in ("scene_config", "robot"):
        if meta.get(k) is not None and not isinstance(meta[k], dict):
            return f"'{k}' must be an object"
    obs = meta.get("obstacles", [])
    if not isinstance(obs, list) or not all(isinstance(o, dict) for o in obs):
        return "'obstacles' must be a list of objects"
    cam = meta.get("camera")
    if cam is not None:
        if not isinstance(cam, dict) or not _vec3(cam.get("position")) or not _vec3(cam.get("look_at")) or not (
                _finite(cam.get("fov", 50.0)) and 1.0 <= cam.get("fov", 50.0) <= 170.0):
            return "'camera' must be {position: [x, y, z], look_at: [x, y, z], fov: 1..170} with finite numbers"
    for k, key in (("rollouts", "id"), ("screenshots", None)):
        for i, e in enumerate(meta.get(k, [])):
            if not isinstance(e, dict) or (key and not isinstance(e.get(key), str)):
                return f"'{k}'[{i}] must be an object" + (f" with a string '{key}'" if key else "")
    if "demo" in meta and not isinstance(meta["demo"], bool):
        return "'demo' must be true or false"
    if "demo_order" in meta and not (isinstance(meta["demo_order"], int) and not isinstance(meta["demo_order"], bool)):
        return "'demo_order' must be an integer"
    return None


def copy_meta(meta: dict) -> dict:
    """A private deep copy of a JSON-like meta dict (callers may edit what :meth:`SessionStore.meta` returns)."""
    return json.loads(json.dumps(meta))


class SessionStore:
    """Sessions as directories under ``root``; thread-safe (one lock per store for meta updates)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock = threading.RLock()
        self._meta_cache: dict[str, tuple[tuple, dict]] = {}  # sid -> ((ino, mtime_ns, ctime_ns, size), meta)
        self._meta_cache_bytes = 0  # sum of the cached files' sizes (the bound: META_CACHE_BYTES)
        self._count_cache: tuple[int, int] | None = None  # (root mtime_ns, count)

    # --- paths ---------------------------------------------------------------------------------------
    def session_dir(self, sid: str) -> Path:
        """Directory of session ``sid`` (validated; never outside the root)."""
        check_id(sid, "session id")
        p = (self.root / sid).resolve()
        if p.parent != self.root:
            raise StoreError(f"invalid session id {sid!r}")
        return p

    def _existing(self, sid: str) -> Path:
        d = self.session_dir(sid)
        if not (d / "session.json").is_file():
            raise NotFound(f"session {sid!r} not found")
        return d

    def exists(self, sid: str) -> bool:
        try:
            self._existing(sid)
            return True
        except StoreError:
            return False

    # --- sessions ------------------------------------------------------------------------------------
    def _write_new(self, sid: str | None, fill) -> str:
        """Write a new session atomically: ``fill(tmp, sid)`` writes its files (session.json last) into a temp dir,
        which is then renamed into place. Fails with :class:`StoreError` if ``sid`` exists."""
        sid = check_id(sid, "session id") if sid else new_id("s")
        final = self.session_dir(sid)
        with self._lock:
            if final.exists():
                raise StoreError(f"session {sid!r} already exists")
            tmp = Path(tempfile.mkdtemp(prefix=f".{sid}.", suffix=".tmp", dir=self.root))
            try:
                fill(tmp, sid)
                _open_up(tmp)
                os.rename(tmp, final)
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
            fsync_dir(self.root)
        return sid

    def create(self, meta: dict, state: dict[str, np.ndarray], goal: np.ndarray, sid: str | None = None) -> str:
        """Write a new session atomically (temp dir renamed into place); returns its id.

        ``meta`` is the session.json content (``id`` is filled in), ``state`` the initial observation arrays,
        ``goal`` ``(N, 3)``. Fails with :class:`StoreError` if ``sid`` exists.
        """
        def fill(tmp: Path, new: str) -> None:
            m = dict(meta, id=new)
            m.setdefault("rollouts", [])
            m.setdefault("screenshots", [])
            atomic_write_npz(tmp / "state.npz", state)
            atomic_write_npz(tmp / "goal.npz", {"points": np.asarray(goal, dtype=np.float32)})
            atomic_write_json(tmp / "session.json", m, strict=True)

        return self._write_new(sid, fill)

    def copy(self, sid: str, edit_meta=None, new_sid: str | None = None) -> str:
        """A new session holding everything of ``sid`` (state, goal, rollouts, screenshots), written as
        :meth:`create` does (temp dir renamed into place); ``edit_meta(meta)`` edits the copy's session.json."""
        src = self._existing(sid)
        meta = self._read_meta(src)

        def fill(tmp: Path, new: str) -> None:
            for item in src.iterdir():
                if item.name == "session.json" or item.name.startswith("."):
                    continue
                (shutil.copytree if item.is_dir() else shutil.copy2)(item, tmp / item.name)
            m = dict(meta, id=new)
            if edit_meta is not None:
                edit_meta(m)
            atomic_write_json(tmp / "session.json", m, strict=True)

        return self._write_new(new_sid, fill)

    def _session_dirs(self) -> list[Path]:
        return [d for d in sorted(self.root.iterdir())
                if not d.name.startswith(".") and ID_RE.fullmatch(d.name) and (d / "session.json").is_file()]

    def session_ids(self) -> list[str]:
        """Ids of every session (readable or damaged; sorted; temp dirs left out)."""
        return [d.name for d in self._session_dirs()]

    def list(self) -> list[dict]:
        """Metas of all readable sessions (sorted by id), skipping damaged ones and temp dirs."""
        return [m for m in self.list_entries() if not m.get("broken")]

    def list_entries(self) -> list[dict]:
        """Every session (sorted by id): its meta, or ``{"id", "broken": True, "error"}`` when its session.json
        cannot be read. Metas are cached by the file's mtime and size, so listing rereads only changed files."""
        out = []
        for d in self._session_dirs():
            try:
                out.append(dict(self._read_meta(d, copy=False)))  # shallow: nested values are the cache's, read-only
            except Damaged as exc:
                out.append({"id": d.name, "broken": True, "error": str(exc)})
        return out

    def count(self) -> int:
        """Number of sessions, cached by the root directory's mtime (sessions appear / vanish by rename, which
        updates it): no session.json is read."""
        try:
            mt = self.root.stat().st_mtime_ns
        except OSError:
            return 0
        c = self._count_cache
        if c is None or c[0] != mt:
            c = self._count_cache = (mt, len(self._session_dirs()))
        return c[1]

    def _read_meta(self, d: Path, copy: bool = True) -> dict:
        p = d / "session.json"
        try:
            st = p.stat()
            key = (st.st_ino, st.st_mtime_ns, st.st_ctime_ns, st.st_size)
            hit = self._meta_cache.get(d.name)
            if hit is not None and hit[0] == key:
                return copy_meta(hit[1]) if copy else hit[1]
            meta = json.loads(p.read_bytes(), parse_constant=_no_constant)
        except FileNotFoundError:
            raise NotFound(f"session {d.name!r} not found") from None
        except (OSError, ValueError) as exc:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
            raise Damaged(f"session {d.name!r} is damaged: session.json cannot be read ({type(exc).__name__}: {exc})"[:400]) from None
        if not isinstance(meta, dict) or not isinstance(meta.get("task"), str):
            raise Damaged(f"session {d.name!r} is damaged: session.json holds no session (an object with 'task')")
        if not isinstance(meta.get("rollouts", []), list) or not isinstance(meta.get("screenshots", []), list):
            raise Damaged(f"session {d.name!r} is damaged: 'rollouts' / 'screenshots' in session.json are not lists")
        bad = meta_problem(meta)
        if bad:
            raise Damaged(f"session {d.name!r} is damaged: session.json {bad}"[:400])
        meta["id"] = d.name
        self._cache_meta(d.name, key, meta)
        return copy_meta(meta) if copy else meta

    def _uncache(self, sid: str) -> None:
        old = self._meta_cache.pop(sid, None)
        if old is not None:
            self._meta_cache_bytes -= old[0][3]

    def _cache_meta(self, sid: str, key: tuple, meta: dict) -> None:
        """Cache ``meta`` (read from a file of ``key[3]`` bytes); the oldest entries go first once the cache holds
        more than :data:`META_CACHE_ENTRIES` metas or :data:`META_CACHE_BYTES` of session.json."""
        with self._lock:
            self._uncache(sid)
            self._meta_cache[sid] = (key, meta)
            self._meta_cache_bytes += key[3]
            while self._meta_cache and (len(self._meta_cache) > META_CACHE_ENTRIES
                                        or self._meta_cache_bytes > META_CACHE_BYTES):
                self._uncache(next(iter(self._meta_cache)))

    def meta(self, sid: str) -> dict:
        """session.json of ``sid`` (:class:`NotFound` / :class:`Damaged` when missing / unreadable)."""
        return self._read_meta(self._existing(sid))

    def meta_view(self, sid: str) -> dict:
        """session.json of ``sid`` as cached, not copied: read-only for the caller (no copy of a big rollout list)."""
        return self._read_meta(self._existing(sid), copy=False)

    def update_meta(self, sid: str, fn) -> dict:
        """Read-modify-write session.json under the lock: ``fn(meta) -> None`` edits ``meta`` in place."""
        with self._lock:
            d = self._existing(sid)
            meta = self._read_meta(d)
            fn(meta)
            meta["id"] = sid
            self._uncache(sid)
            atomic_write_json(d / "session.json", meta, strict=True)  # NaN / inf refused, never written
            self._uncache(sid)  # the next read refills it from the new file
            return meta

    def _npz(self, sid: str, name: str) -> dict[str, np.ndarray]:
        p = self._existing(sid) / name
        try:
            return read_npz(p)
        except Exception as exc:  # missing, truncated, not a zip, pickled content ...
            raise Damaged(f"session {sid!r} is damaged: {name} cannot be read ({type(exc).__name__}: {exc})"[:400]) from None

    def state(self, sid: str) -> dict[str, np.ndarray]:
        """Initial-state arrays of ``sid`` (:class:`Damaged` when state.npz is missing / unreadable)."""
        return self._npz(sid, "state.npz")

    def goal(self, sid: str) -> np.ndarray:
        """Goal points ``(N, 3)`` of ``sid`` (:class:`Damaged` when goal.npz is missing / unreadable)."""
        z = self._npz(sid, "goal.npz")
        if "points" not in z or z["points"].ndim != 2 or z["points"].shape[-1] != 3:
            raise Damaged(f"session {sid!r} is damaged: goal.npz holds no (N, 3) 'points'")
        return z["points"]

    def set_goal(self, sid: str, goal: np.ndarray) -> None:
        with self._lock:
            atomic_write_npz(self._existing(sid) / "goal.npz", {"points": np.asarray(goal, dtype=np.float32)})

    def delete(self, sid: str) -> None:
        with self._lock:
            d = self._existing(sid)
            self._uncache(sid)
            trash = self.root / f".{sid}.{uuid.uuid4().hex[:6]}.deleted"
            os.rename(d, trash)  # atomic disappearance, then cleanup
            shutil.rmtree(trash, ignore_errors=True)

    # --- rollouts ------------------------------------------------------------------------------------
    def rollout_dir(self, sid: str, rid: str) -> Path:
        """``sessions/<sid>/rollouts/<rid>/`` (a ``defwam.rollout.RolloutRecord`` directory)."""
        check_id(rid, "rollout id")
        return self._existing(sid) / "rollouts" / rid

    def save_rollout(self, sid: str, rid: str, write_fn, summary: dict, admit=None) -> Path:
        """Write a rollout: ``write_fn(tmp_dir)`` fills a temp directory that is renamed to the rollout dir,
        then the rollout is listed in session.json (so a listed rollout is always complete).

        ``admit(nbytes)``, when given, is a context manager entered with the record's size once it is written
        and before it is put in place (:meth:`app.quota.DiskQuota.admit`); it may refuse (the temp directory is
        removed and its exception raised)."""
        final = self.rollout_dir(sid, rid)
        final.parent.mkdir(parents=True, exist_ok=True)
        if final.exists():
            raise StoreError(f"rollout {rid!r} already exists in session {sid!r}")
        tmp = Path(tempfile.mkdtemp(prefix=f".{rid}.", suffix=".tmp", dir=final.parent))
        summary = dict(summary, id=rid)

        def add(m):
            m["rollouts"] = [r for r in m.get("rollouts", []) if r.get("id") != rid] + [summary]

        try:
            write_fn(tmp)
            _open_up(tmp)
            with (admit(tree_bytes(tmp)) if admit is not None else contextlib.nullcontext()):
                os.rename(tmp, final)
                fsync_dir(final.parent)
                self.update_meta(sid, add)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return final

    def rollout_summary(self, sid: str, rid: str) -> dict:
        """The rollout's entry in session.json (raises :class:`NotFound`)."""
        check_id(rid, "rollout id")
        for r in self.meta(sid).get("rollouts", []):
            if r.get("id") == rid:
                return r
        raise NotFound(f"rollout {rid!r} not found in session {sid!r}")

    def listed_rollout_dir(self, sid: str, rid: str) -> Path:
        """The folder of a rollout listed in session.json; :class:`NotFound` when it is not listed or when its
        folder is missing (deleted by hand)."""
        self.rollout_summary(sid, rid)
        d = self.rollout_dir(sid, rid)
        if not d.is_dir():
            raise NotFound(f"rollout {rid!r} is listed in session {sid!r} but its folder rollouts/{rid}/ is missing")
        return d

    def rollout_files(self, sid: str, rid: str) -> tuple[Path, Path]:
        """(record.npz, record.json) paths of a listed rollout (:class:`NotFound` if its folder is missing)."""
        d = self.listed_rollout_dir(sid, rid)
        return d / "record.npz", d / "record.json"

    # --- screenshots ---------------------------------------------------------------------------------
    def screenshot_path(self, sid: str, name: str) -> Path:
        check_id(name, "screenshot name")
        return self._existing(sid) / "screenshots" / f"{name}.png"

    def save_screenshot(self, sid: str, name: str, png: bytes, info: dict, admit=None) -> Path:
        """Write screenshot ``name`` and list it in session.json; ``admit(nbytes)`` as in :meth:`save_rollout`."""
        p = self.screenshot_path(sid, name)

        def add(m):
            m["screenshots"] = [s for s in m.get("screenshots", []) if s.get("name") != name] + [dict(info, name=name)]

        with (admit(len(png)) if admit is not None else contextlib.nullcontext()):
            atomic_write_bytes(p, png)
            self.update_meta(sid, add)
        return p


class JobStore:
    """Rollout job records on disk, so jobs survive a restart: ``<root>/<job id>.json`` (status, progress,
    outcome, the rollout spec), ``<root>/<job id>.goal.npy`` (the goal points ``(N_s, 3)`` float32, kept
    only while the job may still run) and ``<root>/<job id>.loop.npz`` (the running rollout's loop state,
    saved every few steps, removed when the job finishes). Written atomically; unreadable records are skipped (and reported)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)

    def _path(self, jid: str, suffix: str) -> Path:
        check_id(jid, "job id")
        return self.root / f"{jid}{suffix}"

    def save(self, jid: str, record: dict, goal: np.ndarray | None = None) -> None:
        """Write the job's record (and its goal points when given)."""
        if goal is not None:
            buf = io.BytesIO()
            np.save(buf, np.asarray(goal, dtype=np.float32), allow_pickle=False)
            atomic_write_bytes(self._path(jid, ".goal.npy"), buf.getvalue())
        atomic_write_json(self._path(jid, ".json"), record)

    def goal(self, jid: str) -> np.ndarray | None:
        """The job's goal points, or None when the file is gone / unreadable."""
        try:
            return np.load(self._path(jid, ".goal.npy"), allow_pickle=False)
        except Exception:
            return None

    def drop_goal(self, jid: str) -> None:
        try:
            os.unlink(self._path(jid, ".goal.npy"))
        except OSError:
            pass

    def loop_path(self, jid: str) -> Path:
        """Where the job's rollout loop state is saved while it runs (``<job id>.loop.npz``,
        :mod:`defwam.rollout.resume`), so a restarted server continues it."""
        return self._path(jid, ".loop.npz")

    def drop_loop(self, jid: str) -> None:
        try:
            os.unlink(self._path(jid, ".loop.npz"))
        except OSError:
            pass

    def delete(self, jid: str) -> None:
        for suffix in (".json", ".goal.npy", ".loop.npz"):
            try:
                os.unlink(self._path(jid, suffix))
            except OSError:
                pass

    def load_all(self) -> tuple[list[dict], list[str]]:
        """(records sorted by creation time, names of unreadable record files)."""
        out, bad = [], []
        for p in sorted(self.root.glob("*.json")):
            if p.name.startswith(".") or not ID_RE.fullmatch(p.stem):
                continue
            try:
                rec = json.loads(p.read_bytes())
                if not isinstance(rec, dict) or rec.get("id") != p.stem or not isinstance(rec.get("spec"), dict):
                    raise ValueError("not a job record")
                out.append(rec)
            except (OSError, ValueError):
                bad.append(p.name)
        out.sort(key=lambda r: (float(r.get("created") or 0.0), r["id"]))
        return out, bad
