"""Recordings of a stored rollout to share (:mod:`app.recording`): a ``.viser`` file for viser's own player and a
Rerun ``.rrd`` (optional ``rerun-sdk``). A part of :class:`app.service.Service` (uses its ``store`` through
:meth:`rollout` / :meth:`get_session`, and the catalog's ``workspace`` / ``task_info``)."""

from __future__ import annotations

import threading

from app import recording
from app.service.errors import NotInstalled, ServiceError


class Recordings:
    """Rollout recordings (mixed into :class:`app.service.Service`)."""

    _recording_cache: dict
    _recording_lock: threading.Lock

    def rollout_recording(self, sid: str, rid: str, fmt: str, *, frame: int | None = None,
                          futures: bool = True) -> tuple[bytes, str]:
        """(file bytes, file name ``<sid>-<rid>.<fmt>``) of rollout ``rid`` of session ``sid`` as a recording:
        ``fmt`` "viser" or "rrd" (:data:`app.recording.FORMATS`); the imagined futures at imagination frame
        ``frame`` (None: the last; a frame the rollout does not have is :class:`ServiceError`) unless ``futures``
        is False. :class:`NotInstalled` for "rrd" without rerun-sdk; :class:`~app.store.NotFound` for an unknown
        session or rollout. Demo sessions are read, never written. The last few files are cached."""
        if fmt not in recording.FORMATS:
            raise ServiceError(f"recording format must be one of {list(recording.FORMATS)}, got {fmt!r}")
        meta = self.get_session(sid)
        summary, rec = self.rollout(sid, rid)
        try:
            f = recording.check_frame(rec.arrays, frame) if futures else None
        except ValueError as exc:
            raise ServiceError(str(exc)) from None
        if fmt == "rrd":  # after the lookups: an unknown session / bad frame is the client's 4xx either way
            why = recording.rerun_missing()
            if why:
                raise NotInstalled(why)
        key = (sid, rid, summary.get("created"), fmt, f, bool(futures))
        with self._recording_lock:
            hit = self._recording_cache.get(key)
        if hit is None:
            task = meta["task"]
            info = self.task_info(task)
            scene = recording.RecordingScene(task, (meta.get("robot") or {}).get("kind") or info["robot"],
                                             meta.get("obstacles") or [], self.workspace(),
                                             float(info.get("particle_radius", 0.005)))
            write = recording.write_viser if fmt == "viser" else recording.write_rrd
            hit = write(rec.arrays, scene, frame=f, futures=futures)
            with self._recording_lock:
                if len(self._recording_cache) >= 4:
                    self._recording_cache.pop(next(iter(self._recording_cache)))
                self._recording_cache[key] = hit
        return hit, f"{sid}-{rid}.{fmt}"
