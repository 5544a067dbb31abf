"""The session store: plain files under ``sessions/<id>/``, written atomically.

Layout of one session (a user can open every file with numpy / a text editor)::

    sessions/<id>/session.json           meta: task, seed, scene config, camera, notes, rollouts, screenshots
    sessions/<id>/state.npz              initial observation: scene_points (N_s,3), robot_points (N_r,3),
                                         obstacle_points (N_o,3), joints (dof,)
    sessions/<id>/goal.npz               points (N_s, 3) float32, metres
    sessions/<id>/rollouts/<rid>/        a defwam.policy.RolloutRecord: record.npz (arrays) + record.json
    sessions/<id>/screenshots/<name>.png

Every file is written to a temporary name in the same directory, fsynced and renamed over the target, so
a reader never sees half a file; a new session is assembled in a hidden temporary directory and renamed
into place. Ids are checked against :data:`ID_RE` and resolved paths must stay inside the root, so an id
can never reach outside ``sessions/``.
"""

from __future__ import annotations

import io
import json
import os
import re
import shutil
import tempfile
import threading
import uuid
from pathlib import Path

import numpy as np

#: Valid session / rollout / screenshot ids: lowercase letters, digits, ``-`` and ``_``, 1-64 chars,
#: starting with a letter or digit.
ID_RE = re.compile(r"^[a-z0-9][a-z0-9_-]{0,63}$")
FILE_MODE, DIR_MODE = 0o644, 0o755  # plain files a user can open (mkstemp / mkdtemp default to 0600 / 0700)


def _open_up(d: Path) -> None:
    """Give a temp-built directory tree normal permissions."""
    os.chmod(d, DIR_MODE)
    for p in d.rglob("*"):
        os.chmod(p, DIR_MODE if p.is_dir() else FILE_MODE)


class StoreError(ValueError):
    """Bad id or missing item; the message says which."""


class NotFound(StoreError):
    """The session / rollout / screenshot does not exist."""


def check_id(value: str, what: str = "id") -> str:
    """Return ``value`` if it is a valid id (see :data:`ID_RE`), else raise :class:`StoreError`."""
    if not isinstance(value, str) or not ID_RE.match(value):
        raise StoreError(f"invalid {what} {value!r}: use 1-64 of [a-z0-9_-], starting with a letter or digit")
    return value


def new_id(prefix: str = "") -> str:
    """A fresh random id (12 hex chars, optional prefix)."""
    return f"{prefix}{uuid.uuid4().hex[:12]}"


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file in the same dir, fsync, rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    _fsync_dir(path.parent)


def atomic_write_json(path: Path, obj) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n").encode())


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    return buf.getvalue()


def atomic_write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    atomic_write_bytes(path, npz_bytes(arrays))


def read_npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


class SessionStore:
    """Sessions as directories under ``root``; thread-safe (one lock per store for meta updates)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock = threading.RLock()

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
    def create(self, meta: dict, state: dict[str, np.ndarray], goal: np.ndarray, sid: str | None = None) -> str:
        """Write a new session atomically (temp dir renamed into place); returns its id.

        ``meta`` is the session.json content (``id`` is filled in), ``state`` the initial observation arrays,
        ``goal`` ``(N, 3)``. Fails with :class:`StoreError` if ``sid`` exists.
        """
        sid = check_id(sid, "session id") if sid else new_id("s")
        final = self.session_dir(sid)
        with self._lock:
            if final.exists():
                raise StoreError(f"session {sid!r} already exists")
            tmp = Path(tempfile.mkdtemp(prefix=f".{sid}.", suffix=".tmp", dir=self.root))
            try:
                meta = dict(meta, id=sid)
                meta.setdefault("rollouts", [])
                meta.setdefault("screenshots", [])
                atomic_write_npz(tmp / "state.npz", state)
                atomic_write_npz(tmp / "goal.npz", {"points": np.asarray(goal, dtype=np.float32)})
                atomic_write_json(tmp / "session.json", meta)
                _open_up(tmp)
                os.rename(tmp, final)
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
            _fsync_dir(self.root)
        return sid

    def list(self) -> list[dict]:
        """Metas of all sessions (sorted by id), skipping unreadable ones and temp dirs."""
        out = []
        for d in sorted(self.root.iterdir()):
            if d.name.startswith(".") or not ID_RE.match(d.name) or not (d / "session.json").is_file():
                continue
            try:
                out.append(json.loads((d / "session.json").read_text()))
            except (OSError, json.JSONDecodeError):
                continue
        return out

    def meta(self, sid: str) -> dict:
        d = self._existing(sid)
        return json.loads((d / "session.json").read_text())

    def update_meta(self, sid: str, fn) -> dict:
        """Read-modify-write session.json under the lock: ``fn(meta) -> None`` edits ``meta`` in place."""
        with self._lock:
            d = self._existing(sid)
            meta = json.loads((d / "session.json").read_text())
            fn(meta)
            meta["id"] = sid
            atomic_write_json(d / "session.json", meta)
            return meta

    def state(self, sid: str) -> dict[str, np.ndarray]:
        return read_npz(self._existing(sid) / "state.npz")

    def goal(self, sid: str) -> np.ndarray:
        return read_npz(self._existing(sid) / "goal.npz")["points"]

    def set_goal(self, sid: str, goal: np.ndarray) -> None:
        with self._lock:
            atomic_write_npz(self._existing(sid) / "goal.npz", {"points": np.asarray(goal, dtype=np.float32)})

    def delete(self, sid: str) -> None:
        with self._lock:
            d = self._existing(sid)
            trash = self.root / f".{sid}.{uuid.uuid4().hex[:6]}.deleted"
            os.rename(d, trash)  # atomic disappearance, then cleanup
            shutil.rmtree(trash, ignore_errors=True)

    # --- rollouts ------------------------------------------------------------------------------------
    def rollout_dir(self, sid: str, rid: str) -> Path:
        """``sessions/<sid>/rollouts/<rid>/`` (a ``defwam.policy.RolloutRecord`` directory)."""
        check_id(rid, "rollout id")
        return self._existing(sid) / "rollouts" / rid

    def save_rollout(self, sid: str, rid: str, write_fn, summary: dict) -> Path:
        """Write a rollout: ``write_fn(tmp_dir)`` fills a temp directory that is renamed to the rollout dir,
        then the rollout is listed in session.json (so a listed rollout is always complete)."""
        final = self.rollout_dir(sid, rid)
        final.parent.mkdir(parents=True, exist_ok=True)
        if final.exists():
            raise StoreError(f"rollout {rid!r} already exists in session {sid!r}")
        tmp = Path(tempfile.mkdtemp(prefix=f".{rid}.", suffix=".tmp", dir=final.parent))
        try:
            write_fn(tmp)
            _open_up(tmp)
            os.rename(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        _fsync_dir(final.parent)
        summary = dict(summary, id=rid)

        def add(m):
            m["rollouts"] = [r for r in m.get("rollouts", []) if r.get("id") != rid] + [summary]

        self.update_meta(sid, add)
        return final

    def rollout_summary(self, sid: str, rid: str) -> dict:
        """The rollout's entry in session.json (raises :class:`NotFound`)."""
        check_id(rid, "rollout id")
        for r in self.meta(sid).get("rollouts", []):
            if r.get("id") == rid:
                return r
        raise NotFound(f"rollout {rid!r} not found in session {sid!r}")

    def rollout_files(self, sid: str, rid: str) -> tuple[Path, Path]:
        """(record.npz, record.json) of a listed rollout."""
        self.rollout_summary(sid, rid)
        d = self.rollout_dir(sid, rid)
        return d / "record.npz", d / "record.json"

    # --- screenshots ---------------------------------------------------------------------------------
    def screenshot_path(self, sid: str, name: str) -> Path:
        check_id(name, "screenshot name")
        return self._existing(sid) / "screenshots" / f"{name}.png"

    def save_screenshot(self, sid: str, name: str, png: bytes, info: dict) -> Path:
        p = self.screenshot_path(sid, name)
        atomic_write_bytes(p, png)

        def add(m):
            m["screenshots"] = [s for s in m.get("screenshots", []) if s.get("name") != name] + [dict(info, name=name)]

        self.update_meta(sid, add)
        return p
