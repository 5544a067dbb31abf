"""The Inspect tab's "Share" folder: the selected rollout with its imagined futures as a recording file, downloaded
by the browser: a ``.viser`` file for viser's own player and a Rerun ``.rrd`` (optional rerun-sdk;
:mod:`app.recording`, through :meth:`app.service.Service.rollout_recording`, the same file REST serves). The futures
are drawn at the imagination frame shown now."""

from __future__ import annotations

import threading
import time

from app import recording
from app.service import ServiceError


class SharePanel:
    """Recording downloads of :class:`app.ui.ClientUI` (a part of it: every panel shares the client's state)."""

    def _build_share_panel(self, gui) -> None:
        """Two download buttons and a line that says what was made (and the REST path of the same file)."""
        why = recording.rerun_missing()
        self.last_recording: dict | None = None
        with gui.add_folder("Share", expand_by_default=False):
            self.btn_rec_viser = gui.add_button("Download .viser recording", disabled=True,
                                                hint="the rollout and its imagined futures (at the imagination frame shown "
                                                     "now), one frame per step, for viser's own player")
            self.btn_rec_viser.on_click(lambda _e: self._start_export("viser"))
            self.btn_rec_rrd = gui.add_button("Download .rrd (Rerun)", disabled=True,
                                              hint=why or "the same, plus the timeline's signals, for the Rerun viewer")
            self.btn_rec_rrd.on_click(lambda _e: self._start_export("rrd"))
            self.md_share = gui.add_markdown(f"_{why}_" if why else "")
        self._rerun_missing = why

    def _share_enable(self) -> None:
        """Buttons follow the selection: a rollout must be selected; .rrd needs rerun-sdk."""
        on = self.record is not None and self.rollout_id is not None
        self.btn_rec_viser.disabled = not on
        self.btn_rec_rrd.disabled = not on or bool(self._rerun_missing)

    def _start_export(self, fmt: str) -> None:
        """Make the file off viser's callback thread and off the client lock (it takes seconds)."""
        with self.lock:
            sid, rid = self.sid, self.rollout_id
            frame = int(self.sl_imag.value) if self.record is not None and not self.sl_imag.disabled else None
        if not sid or not rid:
            self.error("select a rollout to share first")
            return
        self.md_share.content = f"making `{sid}-{rid}.{fmt}` ..."
        threading.Thread(target=self._export, args=(fmt, sid, rid, frame), daemon=True,
                         name=f"defwam-export-{fmt}").start()

    def _export(self, fmt: str, sid: str, rid: str, frame: int | None) -> None:
        t0 = time.perf_counter()
        try:
            data, name = self.service.rollout_recording(sid, rid, fmt, frame=frame)
            self.client.send_file_download(name, data, save_immediately=True)
        except ServiceError as exc:
            self.error(str(exc))
            return
        except Exception as exc:  # noqa: BLE001 - the client went away, or the writer failed
            if not self.closed:
                self.error(f"{type(exc).__name__}: {exc}")
            return
        dt = time.perf_counter() - t0
        path = f"/api/sessions/{sid}/rollouts/{rid}/recording.{fmt}" + (f"?frame={frame}" if frame is not None else "")
        self.last_recording = {"name": name, "bytes": len(data), "seconds": dt, "frame": frame, "path": path}
        player = ("viser's player: the client page with `?playbackPath=<url of the file>`" if fmt == "viser"
                  else "the Rerun viewer: `rerun " + name + "`")
        self.md_share.content = (f"downloaded **{name}** ({len(data) / 1e6:.2f} MB, {dt:.1f} s; futures at imagination frame "
                                 f"{'none' if frame is None else frame + 1}) · open it in {player} · REST: [`{path}`]({path})")
