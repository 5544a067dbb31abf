"""The inspector's one key map (issue 26): space or K play / pause, J / L step, U / I imagination frame (viser's
command palette hotkeys, ignored while typing in an input), and the arrow keys (with W A S D Q E) turn and move the
camera, as viser's camera controls do. The legend lists it.

A slider the user clicked keeps keyboard focus, and its thumb (a ``div``, not a form element, so viser's camera
controls do not ignore it) takes the arrow keys too: one arrow press stepped the timeline *and* orbited the camera.
The focused control keeps the key, as everywhere else on a page: a run of one-notch moves of the step, imagination
or FPS slider from the browser that comes with a camera orbit (the camera turning about an unchanged look-at point)
puts the camera back where it was before the run (:meth:`KeyMap._guard_arrows`). With the view focused (a click on
it) the arrows turn the camera only. Dragging a slider never orbits the camera (one mouse), so drags and track
clicks leave it alone."""

from __future__ import annotations

import threading
import time

import numpy as np

ARROW_WINDOW_S = (-0.2, 5.0)
"""A camera orbit reported within this window (s) around one-notch slider moves marks them as an arrow key's (a
browser that renders in software, on a busy machine, reports its camera seconds late). The price: a mouse orbit of
the camera started within the window after a one-notch drag of a slider is undone too."""
SETTLE_S = 0.4
"""The camera is put back once its reports have stopped turning for this long (the key's smooth turn is over)."""


class KeyMap:
    """Hotkeys and the arrow-key guard of :class:`app.ui.ClientUI` (a part of it: every panel shares the client's
    state). ``arrow_reverts`` counts the camera turns undone."""

    arrow_reverts = 0
    _orbit_t: float | None = None
    _orbit_from: tuple | None = None
    _cam_prev: tuple | None = None

    def _build_hotkeys(self, gui) -> None:
        """Playback keys (the video players' J K L, and U / I for the imagination frame); the arrows are the camera's."""
        self.commands = {}
        for label, key, fn in (("Play / pause", "space", self._toggle_play), ("Play / pause (K)", "K", self._toggle_play),
                               ("Next step", "L", lambda: self._step_by(1)),
                               ("Previous step", "J", lambda: self._step_by(-1)),
                               ("Next imagination frame", "I", lambda: self._imag_by(1)),
                               ("Previous imagination frame", "U", lambda: self._imag_by(-1))):
            cmd = gui.add_command(label, hotkey=key)
            cmd.on_trigger(lambda _e, fn=fn: self._safe(fn))
            self.commands[key] = cmd
        seen = self.__dict__.setdefault("_slider_prev", {})
        for sl in (self.sl_step, self.sl_imag, self.sl_fps):  # the guarded sliders' values as built
            seen[id(sl)] = int(sl.value)

    def _note_orbit(self, cam) -> None:
        """Called with every camera report: remember when the camera last turned about a fixed look-at point (what
        the arrow keys do; a Follow or preset move changes the look-at) and the pose before that turn began."""
        try:
            pos, look = np.asarray(cam.position, np.float64), np.asarray(cam.look_at, np.float64)
            up = np.asarray(cam.up_direction, np.float64)
        except Exception:  # noqa: BLE001 - the client went away
            return
        prev, self._cam_prev = self._cam_prev, (pos.copy(), look.copy(), up.copy())
        if prev is None:
            return
        p0, l0, u0 = prev
        r0, r1 = np.linalg.norm(p0 - l0), np.linalg.norm(pos - look)
        if np.linalg.norm(look - l0) < 1e-5 and np.linalg.norm(pos - p0) > 1e-4 and abs(r1 - r0) < 1e-3 * max(r0, 1e-3):
            now = time.monotonic()
            if self._orbit_t is None or now - self._orbit_t > SETTLE_S:  # a new turn: the pose it started from
                self._orbit_from = (now, p0, l0, u0)
            self._orbit_t = now

    def _guard_arrows(self, event) -> None:
        """A slider moved. One-notch moves from the browser in a row (each from where the last left it) are an arrow
        run: camera reports are watched for :data:`ARROW_WINDOW_S` after the run's last move, and a turn of the camera
        seen there is undone once it settles (the focused slider took the keys; the camera goes back)."""
        slider = event.target
        new = int(slider.value)
        seen = self.__dict__.setdefault("_slider_prev", {})  # slider id -> its last value
        runs = self.__dict__.setdefault("_arrow_runs", {})  # slider id -> the arrow run being watched
        prev = seen.get(id(slider))
        seen[id(slider)] = new
        run = runs.get(id(slider))
        if getattr(event, "client", None) is None or prev is None or abs(new - prev) != 1:
            if run is not None and new != run["last"]:
                run["dead"] = True  # moved by something else
            return
        now = time.monotonic()
        if run is not None and not run["dead"] and run["last"] == prev:
            run["last"], run["t_last"] = new, now  # the run goes on; its watcher is running
            return
        run = {"t0": now, "last": new, "t_last": now, "dead": False}
        runs[id(slider)] = run

        def watch():
            start = None
            while not self.closed and not run["dead"]:
                time.sleep(0.05)
                o, t = self._orbit_t, time.monotonic()
                if start is None:
                    if o is not None and run["t0"] + ARROW_WINDOW_S[0] <= o <= run["t_last"] + ARROW_WINDOW_S[1]:
                        start = self._orbit_from
                    elif t > run["t_last"] + ARROW_WINDOW_S[1]:
                        return
                elif t - o > SETTLE_S:
                    break
            else:
                return
            run["dead"] = True
            _, p0, l0, u0 = start
            self.arrow_reverts += 1
            cam = self.client.camera
            with self.client.atomic():  # position first: viser moves look_at along with a new position
                cam.up_direction = tuple(u0)
                cam.position = tuple(p0)
                cam.look_at = tuple(l0)
            self.status("the focused slider took the arrow keys (the camera stays); click the view to turn it with them")

        threading.Thread(target=watch, daemon=True, name="defwam-arrow-guard").start()
