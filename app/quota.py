"""Disk quotas for rollout records and screenshots (issue 29, item 4: records grew ~0.85 MB/s per worker, unbounded).

:class:`DiskQuota` keeps the bytes under every session's ``rollouts/`` and ``screenshots/`` within a quota per
session and a quota in total. Before a record or screenshot is put in place, :meth:`DiskQuota.admit` makes room:

- ``evict=True`` (the default): the oldest finished records (rollout folders and screenshots, by their time on
  disk) of the same session are evicted until the session fits its quota, then the oldest of every non-demo
  session until the total fits. Demo sessions are never touched (they stay as shipped); damaged ones neither.
  Each eviction is dropped from ``session.json`` first (so a listed record always exists), then deleted, and
  noted in the session's ``evicted`` list (the last :data:`EVICTED_LOG` entries).
- ``evict=False``, or when eviction cannot make enough room (a record larger than the per-session quota, demos
  filling the total): :class:`QuotaExceeded` (HTTP 507) with the numbers, and nothing is evicted.

:meth:`DiskQuota.check` refuses work before it starts (POST /api/rollouts, a screenshot before it is rendered)
when a record as large as the smallest of the last :data:`RECENT` of its kind could not be admitted; a record
that turns out larger than that and cannot be admitted fails its job with the same message.

Usage is measured on disk (file sizes, temp entries starting with ``.`` excluded) and cached per session by the
modification times of its two folders, so a check costs two ``stat`` calls per session when nothing changed.
Only what is listed (rollouts and screenshots) is counted: session state, goals and job records are small.
"""

from __future__ import annotations

import collections
import contextlib
import os
import shutil
import threading
import time
import uuid
from dataclasses import dataclass

from app.store import StoreError, tree_bytes

MB = 1 << 20
DEFAULT_SESSION_BYTES = 500 * MB
"""Default quota of one session's rollouts + screenshots."""
DEFAULT_TOTAL_BYTES = 5 * 1024 * MB
"""Default quota of all sessions' rollouts + screenshots together."""
RECENT = 8
"""Sizes of the last records per kind remembered for :meth:`DiskQuota.check`'s estimate."""
EVICTED_LOG = 50
"""Evictions remembered per session in ``session.json`` (``evicted``)."""


class QuotaExceeded(Exception):
    """A record or screenshot that does not fit the disk quota (HTTP 507 Insufficient Storage)."""


@dataclass(frozen=True)
class Entry:
    """One record on disk: a rollout folder or a screenshot."""

    sid: str
    kind: str  # "rollout" | "screenshot"
    name: str  # rollout id / screenshot name
    bytes: int
    mtime: float


def _mb(n: int) -> str:
    return f"{n / MB:.1f} MB" if n >= MB / 10 else f"{n} bytes"


class DiskQuota:
    """Quotas over a :class:`app.store.SessionStore` (see the module docstring); thread-safe."""

    def __init__(self, store, session_bytes: int = DEFAULT_SESSION_BYTES, total_bytes: int = DEFAULT_TOTAL_BYTES,
                 evict: bool = True) -> None:
        if int(session_bytes) < 1 or int(total_bytes) < 1:
            raise ValueError(f"quotas must be >= 1 byte, got session {session_bytes}, total {total_bytes}")
        self.store = store
        self.session_bytes, self.total_bytes, self.evict = int(session_bytes), int(total_bytes), bool(evict)
        self._lock = threading.RLock()
        self._cache: dict[str, tuple[tuple, list[Entry]]] = {}
        self.last_total: int | None = None
        """Total bytes at the last check (None before the first); for /api/health, which must not scan."""
        self.evicted = {"records": 0, "bytes": 0}
        self._recent: dict[str, collections.deque] = {}

    # ------------------------------------------------------------------ measuring
    def entries(self, sid: str) -> list[Entry]:
        """The records of session ``sid`` on disk (cached by its folders' modification times)."""
        d = self.store.session_dir(sid)
        rdir, sdir = d / "rollouts", d / "screenshots"

        def mt(p):
            try:
                return p.stat().st_mtime_ns
            except OSError:
                return None

        key = (mt(rdir), mt(sdir))
        hit = self._cache.get(sid)
        if hit is not None and hit[0] == key:
            return hit[1]
        out: list[Entry] = []
        for folder, kind in ((rdir, "rollout"), (sdir, "screenshot")):
            try:
                it = list(os.scandir(folder))
            except OSError:
                continue
            for e in it:
                if e.name.startswith("."):  # temp files / folders being written, trash being deleted
                    continue
                try:
                    st = e.stat(follow_symlinks=False)
                except OSError:
                    continue
                if kind == "rollout" and e.is_dir(follow_symlinks=False):
                    out.append(Entry(sid, kind, e.name, tree_bytes(e.path), st.st_mtime))
                elif kind == "screenshot" and e.name.endswith(".png"):
                    out.append(Entry(sid, kind, e.name[:-4], st.st_size, st.st_mtime))
        self._cache[sid] = (key, out)
        return out

    def usage(self, sid: str) -> int:
        """Bytes of session ``sid``'s rollouts and screenshots."""
        return sum(e.bytes for e in self.entries(sid))

    def total(self) -> tuple[int, dict[str, list[Entry]]]:
        """(total bytes, entries per session) over every session."""
        with self._lock:
            ids = self.store.session_ids()
            per = {sid: self.entries(sid) for sid in ids}
            for gone in set(self._cache) - set(ids):
                self._cache.pop(gone, None)
            t = sum(e.bytes for es in per.values() for e in es)
            self.last_total = t
            return t, per

    # ------------------------------------------------------------------ deciding
    def _evictable(self, sid: str) -> bool:
        try:
            return not self.store.meta_view(sid).get("demo")
        except StoreError:  # damaged or gone: never touched
            return False

    def _oldest_first(self, entries: list[Entry]) -> list[Entry]:
        """``entries`` oldest first: by the ``created`` time session.json lists for them, else their mtime (a
        folder left unlisted by a crash goes by its mtime too)."""
        created: dict[tuple, float] = {}
        for sid in {e.sid for e in entries}:
            try:
                meta = self.store.meta_view(sid)
            except StoreError:
                continue
            for kind, key, field in (("rollout", "rollouts", "id"), ("screenshot", "screenshots", "name")):
                for r in meta.get(key, []):
                    c = r.get("created")
                    if isinstance(c, (int, float)) and not isinstance(c, bool):
                        created[(sid, kind, r.get(field))] = float(c)
        return sorted(entries, key=lambda e: (created.get((e.sid, e.kind, e.name), e.mtime), e.sid, e.name))

    def plan(self, sid: str | None, nbytes: int, what: str = "a record") -> list[Entry]:
        """The records to evict so that ``nbytes`` more fit in session ``sid`` (None: a new session) and in
        total; :class:`QuotaExceeded` when they cannot (or when eviction is off and they do not fit)."""
        nbytes = int(nbytes)
        with self._lock:
            total, per = self.total()
            plan: list[Entry] = []
            if sid is not None:
                used = sum(e.bytes for e in per.get(sid, []))
                need = used + nbytes - self.session_bytes
                if need > 0:
                    own = self._oldest_first(per.get(sid, [])) if self.evict and self._evictable(sid) else []
                    for e in own:
                        if need <= 0:
                            break
                        plan.append(e)
                        need -= e.bytes
                    if need > 0:
                        raise QuotaExceeded(
                            f"disk quota of session {sid!r} exceeded: {what} of {_mb(nbytes)} does not fit; the session "
                            f"holds {_mb(used)} of rollouts and screenshots, its quota is {_mb(self.session_bytes)}"
                            + ("" if self.evict else " (eviction is off: delete rollouts / screenshots or the session)")
                            + (f" and {what} alone is larger" if nbytes > self.session_bytes else ""))
            elif nbytes > self.session_bytes:
                raise QuotaExceeded(f"disk quota exceeded: {what} of {_mb(nbytes)} is larger than the per-session quota "
                                    f"of {_mb(self.session_bytes)}")
            freed = sum(e.bytes for e in plan)
            need = total - freed + nbytes - self.total_bytes
            if need > 0:
                chosen = {(e.sid, e.kind, e.name) for e in plan}
                cands = []
                if self.evict:
                    for s, es in per.items():
                        if es and self._evictable(s):
                            cands += [e for e in es if (e.sid, e.kind, e.name) not in chosen]
                    cands = self._oldest_first(cands)
                for e in cands:
                    if need <= 0:
                        break
                    plan.append(e)
                    need -= e.bytes
                if need > 0:
                    locked = sum(e.bytes for s, es in per.items() if not self._evictable(s) for e in es)
                    raise QuotaExceeded(
                        f"total disk quota exceeded: {what} of {_mb(nbytes)} does not fit; all sessions hold "
                        f"{_mb(total)} of rollouts and screenshots ({_mb(locked)} of it in demo or damaged sessions, "
                        f"never evicted), the total quota is {_mb(self.total_bytes)}"
                        + ("" if self.evict else " (eviction is off: delete rollouts, screenshots or sessions)"))
            return plan

    def expected(self, kind: str) -> int:
        """The size a new record of ``kind`` is expected to have at least: the smallest of the last
        :data:`RECENT` admitted (1 byte before any)."""
        r = self._recent.get(kind)
        return min(r) if r else 1

    def check(self, sid: str | None, kind: str = "rollout", what: str = "a new rollout record") -> None:
        """:class:`QuotaExceeded` now (evicting nothing) when a record of :meth:`expected` size could not be
        admitted to ``sid``: work whose result could not be kept is refused before it is queued."""
        n = self.expected(kind)
        self.plan(sid, n, f"{what} (expected {_mb(n)}, as the smallest recent one)" if n > 1 else what)

    @contextlib.contextmanager
    def admit(self, sid: str | None, nbytes: int, kind: str = "rollout", what: str = "a record"):
        """Make room for ``nbytes`` in ``sid`` (evicting as planned), then run the block (which puts the record
        in place) under the quota lock, so concurrent writers cannot overshoot together."""
        with self._lock:
            for e in self.plan(sid, nbytes, what):
                self._evict(e)
            yield
            if sid is not None:
                self._cache.pop(sid, None)
            self._recent.setdefault(kind, collections.deque(maxlen=RECENT)).append(int(nbytes))

    # ------------------------------------------------------------------ evicting
    def _evict(self, e: Entry) -> None:
        note = {"kind": e.kind, "id": e.name, "bytes": e.bytes, "at": time.time(), "reason": "disk quota"}
        key = "rollouts" if e.kind == "rollout" else "screenshots"
        field = "id" if e.kind == "rollout" else "name"

        def drop(m):
            m[key] = [r for r in m.get(key, []) if r.get(field) != e.name]
            m["evicted"] = (list(m.get("evicted", [])) + [note])[-EVICTED_LOG:]

        self.store.update_meta(e.sid, drop)  # unlisted first: a listed record always exists
        d = self.store.session_dir(e.sid)
        if e.kind == "rollout":
            src = d / "rollouts" / e.name
            trash = d / "rollouts" / f".{e.name}.{uuid.uuid4().hex[:6]}.evicted"
            try:
                os.rename(src, trash)
            except OSError:
                trash = src
            shutil.rmtree(trash, ignore_errors=True)
        else:
            try:
                os.unlink(d / "screenshots" / f"{e.name}.png")
            except OSError:
                pass
        self._cache.pop(e.sid, None)
        self.evicted["records"] += 1
        self.evicted["bytes"] += e.bytes

    def info(self) -> dict:
        """Quotas and the last measured usage (no scan: cheap enough for /api/health)."""
        return {"session_quota_bytes": self.session_bytes, "total_quota_bytes": self.total_bytes,
                "evict": self.evict, "used_bytes": self.last_total, "evicted": dict(self.evicted)}


__all__ = ["DiskQuota", "QuotaExceeded", "Entry", "DEFAULT_SESSION_BYTES", "DEFAULT_TOTAL_BYTES", "MB"]
