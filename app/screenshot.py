"""Headless screenshots: a private viser server watched by a headless Chromium (Playwright), read back with
``ClientHandle.get_render``.

:class:`HeadlessRenderer` owns its own small viser server (next free port after ``port``) on which it draws a
session with :class:`app.scene.SceneView` (the same drawing code as the interactive UI), and a headless
Chromium page connected to it. ``render(...)`` draws the requested session / rollout step / imagination frame,
waits briefly for the client to apply the scene update, and asks the browser for a frame from the given
camera. Between renders the page is frozen (CDP ``Page.setWebLifecycleState``), so an idle server does not
spend a CPU core on software WebGL. It is installed into the service with ``service.set_renderer(renderer)`` by ``defwam serve``, so
``POST /api/screenshots`` never disturbs what an interactive user is looking at.

Chromium: Debian's ``/usr/bin/chromium`` through Playwright (``executable_path``; never ``playwright
install``), software WebGL (``--enable-unsafe-swiftshader``), a fresh temporary profile.
"""

from __future__ import annotations

import io
import os
import queue
import shutil
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from app import timeline
from app.scene import SceneView, look_at_wxyz

CHROMIUM = os.environ.get("DEFWAM_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--enable-unsafe-swiftshader",
]
VIEWPORT = (1280, 720)


def launch_chromium(playwright, user_data_dir: str | None = None, viewport=VIEWPORT):
    """A Playwright persistent context of Debian's Chromium with the flags above (fresh profile dir)."""
    if not Path(CHROMIUM).exists():
        raise FileNotFoundError(f"chromium not found at {CHROMIUM} (Debian package 'chromium'; `make chromium`)")
    udd = user_data_dir or tempfile.mkdtemp(prefix="defwam-chromium-")
    ctx = playwright.chromium.launch_persistent_context(
        udd, executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True,
        viewport={"width": viewport[0], "height": viewport[1]})
    return ctx, udd


def png_bytes(img: np.ndarray, background=(255, 255, 255)) -> bytes:
    """PNG bytes of an (H, W, 3|4) uint8 image; RGBA is composited over ``background`` (opaque result)."""
    from PIL import Image

    img = np.asarray(img)
    if img.ndim == 3 and img.shape[2] == 4:
        a = img[..., 3:4].astype(np.float32) / 255.0
        rgb = img[..., :3].astype(np.float32) * a + np.asarray(background, np.float32) * (1 - a)
        img = np.clip(rgb + 0.5, 0, 255).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


class HeadlessRenderer:
    """Render sessions to PNG through a headless Chromium client of a private viser server.

    Args:
        service: the :class:`app.service.Service` whose sessions are rendered.
        host: bind address of the private viser server (loopback by default).
        port: first port to try (a busy port moves to the next; see ``self.port``).
        start_timeout: seconds to wait for the browser to connect.
        token: access token of the private server (its guard's, see ``defwam serve``): the browser opens the
            page with ``?token=``, which sets the guard's cookie for the page's websocket. Never in ``self.url``.
    """

    def __init__(self, service, host: str = "127.0.0.1", port: int = 8090, start_timeout: float = 60.0,
                 token: str | None = None) -> None:
        import viser

        self.service = service
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.scene.set_up_direction("+z")
        self.server.gui.configure_theme(control_layout="collapsible", show_logo=False)
        self.port = self.server.get_port()
        self.url = f"http://{host}:{self.port}/"
        self._token = token
        self.view = SceneView(self.server.scene, root="/render")
        self.start_timeout = start_timeout
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self._udd: str | None = None
        self._cache: dict = {}
        self._lock = threading.Lock()
        self._jobs: queue.Queue = queue.Queue()
        self._viewport = VIEWPORT

    # ------------------------------------------------------------------ browser lifecycle
    def start(self, wait: bool = True) -> "HeadlessRenderer":
        """Launch Chromium (in its own thread: Playwright's sync API is thread-bound) and connect it."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._browser_main, daemon=True, name="defwam-chromium")
            self._thread.start()
        if wait:
            self.wait_ready()
        return self

    def wait_ready(self) -> None:
        if not self._ready.wait(self.start_timeout):
            raise TimeoutError(f"headless chromium did not connect to {self.url} within {self.start_timeout} s")
        if self._error is not None:
            raise RuntimeError(f"headless chromium failed: {self._error}") from self._error

    def _browser_main(self) -> None:
        try:
            from playwright.sync_api import sync_playwright

            with sync_playwright() as pw:
                ctx, self._udd = launch_chromium(pw)
                try:
                    page = ctx.pages[0] if ctx.pages else ctx.new_page()
                    page.goto(self.url + (f"?token={self._token}" if self._token else ""))
                    t0 = time.time()
                    while not self.server.get_clients():
                        if time.time() - t0 > self.start_timeout:
                            raise TimeoutError("viser client did not connect")
                        page.wait_for_timeout(100)
                    cdp = ctx.new_cdp_session(page)
                    self._viewport = VIEWPORT
                    self._freeze(cdp, True)
                    self._ready.set()
                    while not self._stop.is_set():
                        try:
                            cmd, arg, done = self._jobs.get(timeout=0.2)
                        except queue.Empty:
                            page.wait_for_timeout(1)  # keep Playwright's connection serviced
                            continue
                        try:
                            if cmd == "active":
                                self._freeze(cdp, not arg)
                            elif cmd == "viewport":
                                page.set_viewport_size({"width": arg[0], "height": arg[1]})
                                self._viewport = arg
                            done.put(None)
                        except BaseException as exc:  # noqa: BLE001
                            done.put(exc)
                finally:
                    ctx.close()
        except BaseException as exc:  # noqa: BLE001
            self._error = exc
            self._ready.set()
        finally:
            if self._udd:
                shutil.rmtree(self._udd, ignore_errors=True)

    @staticmethod
    def _freeze(cdp, frozen: bool) -> None:
        """Freeze the idle page (no rendering / timers: software WebGL at 60 fps would eat a core) or wake it."""
        cdp.send("Page.setWebLifecycleState", {"state": "frozen" if frozen else "active"})

    def _browser(self, cmd: str, arg=None, timeout: float = 30.0) -> None:
        """Run a command in the browser thread (Playwright's sync API is bound to it) and wait for it."""
        done: queue.Queue = queue.Queue()
        self._jobs.put((cmd, arg, done))
        err = done.get(timeout=timeout)
        if err is not None:
            raise err

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
        try:
            self.server.stop()
        except Exception:
            pass

    def _client(self):
        self.wait_ready()
        clients = self.server.get_clients()
        if not clients:
            raise RuntimeError("the headless chromium client is not connected")
        return clients[max(clients)]

    # ------------------------------------------------------------------ rendering
    def _session(self, sid: str, rid: str | None):
        key = (sid, rid, self.service.get_session(sid).get("updated"))
        if key not in self._cache:
            meta = self.service.get_session(sid)
            arrays = self.service.session_arrays(sid)
            rec = self.service.rollout(sid, rid)[1].arrays if rid else None
            if len(self._cache) > 4:
                self._cache.clear()
            self._cache[key] = (meta, arrays, rec)
        return self._cache[key]

    def draw(self, sid: str, rid: str | None, step: int, depth: int) -> None:
        """Draw session ``sid`` (rollout ``rid`` frame ``step``, imagination frame ``depth``) on the private server."""
        meta, arrays, rec = self._session(sid, rid)
        task = meta["task"]
        info = self.service.task_info(task)
        v = self.view
        if v.task != task or getattr(v, "_sid", None) != sid:
            v.clear()
            v.setup(task, meta.get("obstacles", []), self.service.workspace(), info.get("particle_radius", 0.005))
            v._sid = sid
        from defwam.tasks import get_task

        kind = meta.get("robot", {}).get("kind", get_task(task).robot_kind)
        if rec is not None:
            fr = timeline.frame(rec, step)
            v.show_particles(fr["scene"])
            v.show_robot(kind, fr["joints"], fr["robot"])
            goal = rec.get("goal", arrays["goal"])
            fut = timeline.futures(rec, step, depth)
        else:
            v.show_particles(arrays["scene_points"])
            v.show_robot(kind, arrays["joints"], arrays["robot_points"])
            goal = arrays["goal"]
            fut = None
        v.show_goal(goal)
        if fut is not None:
            # the same picture as the inspector's default: colliding points red (robot and scene), the imagined
            # robot as translucent IK meshes (app.ghost)
            v.show_futures(fut.scene, fut.collide, fut.chosen, fut.robot, robot_collide=fut.robot_collide, robot_points="colliding")
            try:
                from app import ghost

                q0 = rec["joints"][int(np.clip(fut.made_at, 0, timeline.num_frames(rec) - 1))]
                poses, cols, _ = ghost.ghost_instances(kind, fut, q0, key=("render", sid, rid, fut.plan, fut.frame))
                v.show_ghost(kind, poses, cols)
            except Exception:  # noqa: BLE001 - a ghost that cannot be solved leaves the points
                v.show_futures(fut.scene, fut.collide, fut.chosen, fut.robot, robot_collide=fut.robot_collide, robot_points="all")
                v.show_ghost(kind, None)
        else:
            v.show_futures(None)
            v.show_ghost(kind, None)

    def render(self, sid: str, rid: str | None, step: int, depth: int, camera: dict, width: int, height: int) -> bytes:
        """PNG bytes of the drawn scene seen from ``camera`` ({position, look_at, fov (deg)})."""
        with self._lock:
            client = self._client()
            if width > self._viewport[0] or height > self._viewport[1]:
                self._browser("viewport", (max(width, self._viewport[0]), max(height, self._viewport[1])))
            self.draw(sid, rid, step, depth)
            self.server.flush()
            self._browser("active", True)
            try:
                time.sleep(0.1)  # let the browser apply the scene update before the frame is taken
                img = client.get_render(
                    int(height), int(width), wxyz=look_at_wxyz(camera["position"], camera["look_at"]),
                    position=tuple(camera["position"]), fov=float(np.radians(camera["fov"])),
                    transport_format="png", timeout=30.0)
            finally:
                self._browser("active", False)
            return png_bytes(img)
